"""Recording to MCAP: exact read-back, metadata, logs, protocol channels, and files cut short.

Run as a script (``python test_recording.py <path>``) this module is the writer that the SIGKILL test
kills: it records synthetic ticks forever and prints each tick known to be on disk.
"""

from __future__ import annotations

import functools
import json
import operator
import signal
import subprocess
import sys
import time
from itertools import count
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from nsb_swarm.world.recording import (
    DEFAULT_ROBOT_RADIUS_M,
    PROTOCOL_TOPIC_PREFIX,
    TOPIC_LOG,
    TOPIC_OBSTACLES,
    TOPIC_ROBOTS,
    TOPIC_SCENE,
    TOPIC_SWARM,
    RunRecorder,
    array_from_json,
    json_values,
    nanoseconds,
    read_recording,
    robot_states,
    swarm_summary_message,
)

SEED = 20150097
N = 7
DT = 0.05
TASKS = ("obstacle", "goal", "swarm")
MONITOR = ("V", "independence", "singular", "stalled", "saturated", "sigma_o")
FLAGS = ("singular", "stalled", "saturated")
SCENARIO = {
    "obstacles": {"centres": [[120.0, 140.0], [310.5, 260.25]], "radii": [12.0, 20.0], "d_o": [18.0, 27.5]},
    "goal": {"position": [450.0, 430.0], "radius": 6.0},
    "arena": {"size": [500.0, 500.0]},
    "robots": {"count": N},
    "params": {"lambda_o": -1.5, "lambda_g": 0.05, "stack": list(TASKS)},
}
LAYOUT = Path(__file__).resolve().parents[1] / "deploy" / "layouts" / "nsb-swarm.json"


def synthetic_tick(tick: int, n: int = N) -> dict:
    """A reproducible tick with awkward floats: full-precision positions, nan sigma_o, a dead robot."""
    rng = np.random.default_rng([SEED, tick])
    monitor = {name: rng.uniform(size=n) < 0.3 if name in FLAGS else rng.normal(size=n) for name in MONITOR}
    monitor["sigma_o"][rng.uniform(size=n) < 0.5] = np.nan
    monitor["V"][0] = np.inf
    live = np.ones(n, dtype=bool)
    live[tick % n] = tick < 5
    return {
        "tick": tick,
        "t": tick * DT,
        "positions": rng.uniform(0.0, 500.0, (n, 2)) / 3.0,
        "velocities": rng.normal(size=(n, 2)),
        "active": rng.uniform(size=(n, len(TASKS))) < 0.5,
        "monitor": monitor,
        "live": live,
    }


def record(path: Path, ticks: int, **recorder_options: float) -> list[dict]:
    written = [synthetic_tick(k) for k in range(ticks)]
    with RunRecorder(path, SCENARIO, TASKS, **recorder_options) as recorder:
        for tick in written:
            recorder.write_tick(**tick)
    return written


def assert_ticks_equal(recording, written: list[dict]) -> None:
    assert recording.ticks.tolist() == [w["tick"] for w in written]
    assert np.array_equal(recording.times, [w["t"] for w in written])
    assert np.array_equal(recording.positions, np.stack([w["positions"] for w in written]))
    assert np.array_equal(recording.velocities, np.stack([w["velocities"] for w in written]))
    assert np.array_equal(recording.active, np.stack([w["active"] for w in written]))
    assert np.array_equal(recording.live, np.stack([w["live"] for w in written]))
    assert set(recording.monitor) == set(MONITOR)
    for name in MONITOR:
        expected = np.stack([w["monitor"][name] for w in written])
        assert recording.monitor[name].dtype == expected.dtype
        assert np.array_equal(recording.monitor[name], expected, equal_nan=name not in FLAGS)


def test_synthetic_run_reads_back_exactly(tmp_path: Path) -> None:
    written = record(tmp_path / "run.mcap", ticks=60)
    recording = read_recording(tmp_path / "run.mcap")
    assert recording.complete
    assert recording.positions.shape == (60, N, 2)
    assert_ticks_equal(recording, written)


def test_scenario_and_task_names_round_trip(tmp_path: Path) -> None:
    scenario = {**SCENARIO, "robots": {"count": N, "initial": np.arange(2 * N, dtype=float).reshape(N, 2)}}
    with RunRecorder(tmp_path / "run.mcap", scenario, TASKS):
        pass
    recording = read_recording(tmp_path / "run.mcap")
    assert recording.scenario == {
        **SCENARIO,
        "robots": {"count": N, "initial": scenario["robots"]["initial"].tolist()},
    }
    assert recording.task_names == TASKS
    assert recording.positions.shape == (0, N, 2)
    assert recording.active.shape == (0, N, len(TASKS))


def test_logs_are_recorded_as_foxglove_logs(tmp_path: Path) -> None:
    with RunRecorder(tmp_path / "run.mcap", SCENARIO, TASKS) as recorder:
        recorder.log(0.0, "run started")
        recorder.write_tick(**synthetic_tick(0))
        recorder.log(1.25, "robot 3 killed", level="warning", name="launcher")
        recorder.log(2.5, "robot 3 left the swarm", level="error")
        with pytest.raises(ValueError, match="log level"):
            recorder.log(3.0, "nonsense", level="loud")
    logs = read_recording(tmp_path / "run.mcap").logs
    assert [(e.t, e.level, e.name, e.text) for e in logs] == [
        (0.0, "info", "world", "run started"),
        (1.25, "warning", "launcher", "robot 3 killed"),
        (2.5, "error", "world", "robot 3 left the swarm"),
    ]
    with open(tmp_path / "run.mcap", "rb") as file:
        channels = {c.topic: c for c in make_reader(file).get_summary().channels.values()}
        file.seek(0)
        schemas = make_reader(file).get_summary().schemas
    assert schemas[channels[TOPIC_LOG].schema_id].name == "foxglove.Log"


def test_protocol_messages_get_one_schemaless_msgpack_channel_per_topic(tmp_path: Path) -> None:
    with RunRecorder(tmp_path / "run.mcap", SCENARIO, TASKS) as recorder:
        for k in range(5):
            recorder.write_protocol("nsb/run1/robot/0/pose", b"\x92\x01\x02", t=k * DT)
        recorder.write_protocol("nsb/run1/robot/0/cmd", b"\xc0", t=0.0)
    assert read_recording(tmp_path / "run.mcap").protocol_counts == {
        "nsb/run1/robot/0/pose": 5,
        "nsb/run1/robot/0/cmd": 1,
    }
    with open(tmp_path / "run.mcap", "rb") as file:
        messages = list(
            make_reader(file).iter_messages(topics=[PROTOCOL_TOPIC_PREFIX + "nsb/run1/robot/0/pose"])
        )
    schema, channel, message = messages[-1]
    assert channel.message_encoding == "msgpack"
    assert schema is None or schema.encoding == ""
    assert message.data == b"\x92\x01\x02"
    assert message.log_time == nanoseconds(4 * DT)


def test_messages_are_stamped_with_simulation_time_and_scene_uses_foxglove_schema(tmp_path: Path) -> None:
    record(tmp_path / "run.mcap", ticks=4)
    with open(tmp_path / "run.mcap", "rb") as file:
        reader = make_reader(file)
        stamps = {topic: [] for topic in (TOPIC_SCENE, TOPIC_ROBOTS, TOPIC_SWARM)}
        for schema, channel, message in reader.iter_messages(topics=list(stamps)):
            assert message.publish_time == message.log_time
            stamps[channel.topic].append(message.log_time)
            if channel.topic == TOPIC_SCENE:
                assert (schema.name, schema.encoding) == ("foxglove.SceneUpdate", "protobuf")
    expected = [nanoseconds(k * DT) for k in range(4)]
    assert stamps == {topic: expected for topic in stamps}


def test_obstacle_changes_are_recorded_with_their_tick(tmp_path: Path) -> None:
    centres = np.array(SCENARIO["obstacles"]["centres"])
    d_o = np.array(SCENARIO["obstacles"]["d_o"])
    departed = np.array([[200.0, 220.0]])
    with RunRecorder(tmp_path / "run.mcap", SCENARIO, TASKS) as recorder:
        for k in range(6):
            grown = k >= 3
            recorder.write_tick(
                **synthetic_tick(k),
                obstacles=np.vstack([centres, departed]) if grown else centres,
                d_o=np.append(d_o, 9.0) if grown else d_o,
            )
    first, second = read_recording(tmp_path / "run.mcap").obstacles
    assert first.tick == 0 and np.array_equal(first.centres, centres)
    assert np.array_equal(first.radii, SCENARIO["obstacles"]["radii"])
    assert second.tick == 3 and np.array_equal(second.centres, np.vstack([centres, departed]))
    assert np.array_equal(second.radii, [*SCENARIO["obstacles"]["radii"], DEFAULT_ROBOT_RADIUS_M])
    assert np.array_equal(second.d_o, [*d_o, 9.0])


def test_obstacles_without_safety_distances_are_refused(tmp_path: Path) -> None:
    with (
        RunRecorder(tmp_path / "run.mcap", SCENARIO, TASKS) as recorder,
        pytest.raises(ValueError, match="d_o"),
    ):
        recorder.write_tick(**synthetic_tick(0), obstacles=np.zeros((1, 2)))


def test_flush_interval_decides_what_is_on_disk(tmp_path: Path) -> None:
    with RunRecorder(tmp_path / "often.mcap", SCENARIO, TASKS, flush_interval_s=0.0) as recorder:
        recorder.write_tick(**synthetic_tick(0))
        recorder.write_tick(**synthetic_tick(1))
        assert recorder.last_flushed_tick == 1
        assert read_recording(tmp_path / "often.mcap").ticks.tolist() == [0, 1]
    with RunRecorder(tmp_path / "rarely.mcap", SCENARIO, TASKS, flush_interval_s=3600.0) as recorder:
        recorder.write_tick(**synthetic_tick(0))
        assert recorder.last_flushed_tick is None
        recorder.flush()
        assert recorder.last_flushed_tick == 0
        assert read_recording(tmp_path / "rarely.mcap").ticks.tolist() == [0]


def test_close_is_idempotent(tmp_path: Path) -> None:
    recorder = RunRecorder(tmp_path / "run.mcap", SCENARIO, TASKS)
    recorder.write_tick(**synthetic_tick(0))
    recorder.close()
    size = (tmp_path / "run.mcap").stat().st_size
    recorder.close()
    with recorder:
        pass
    assert (tmp_path / "run.mcap").stat().st_size == size
    assert read_recording(tmp_path / "run.mcap").complete


def test_a_file_cut_anywhere_reads_back_a_prefix(tmp_path: Path) -> None:
    written = record(tmp_path / "run.mcap", ticks=40, flush_interval_s=0.0)
    data = (tmp_path / "run.mcap").read_bytes()
    cuts = np.random.default_rng(SEED).integers(len(data) // 20, len(data), size=25)
    for cut in sorted(cuts):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        recording = read_recording(tmp_path / "cut.mcap")
        assert not recording.complete
        assert_ticks_equal(recording, written[: len(recording.ticks)])


def test_a_file_without_metadata_is_refused(tmp_path: Path) -> None:
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(ValueError, match="not a readable recording"):
        read_recording(tmp_path / "empty.mcap")


def test_sigkilled_writer_leaves_every_flushed_tick(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    writer = subprocess.Popen([sys.executable, __file__, str(path)], stdout=subprocess.PIPE, text=True)
    flushed: list[int] = []
    try:
        while len(flushed) < 3 or flushed[-1] < 20:
            flushed.append(int(writer.stdout.readline()))
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait(timeout=10)
    assert writer.returncode == -signal.SIGKILL
    assert flushed == sorted(flushed)
    recording = read_recording(path)
    assert not recording.complete
    assert recording.scenario == SCENARIO
    assert len(recording.ticks) > flushed[-1]
    assert_ticks_equal(recording, [synthetic_tick(k) for k in range(len(recording.ticks))])


def test_json_values_round_trip_non_finite_floats_exactly() -> None:
    values = np.array([0.1 + 0.2, -0.0, np.nan, np.inf, -np.inf, 1e-310, 2.0**60])
    decoded = array_from_json(json.loads(json.dumps(json_values(values), allow_nan=False)))
    assert decoded.dtype == np.float64
    assert np.array_equal(decoded, values, equal_nan=True)
    assert np.array_equal(np.signbit(decoded), np.signbit(values))
    assert array_from_json(json_values(np.array([True, False]))).dtype == bool


def test_robot_states_take_the_first_condition_that_applies() -> None:
    active = np.array([[True, True, False]] * 5)
    monitor = {
        "stalled": np.array([True, True, False, False, False]),
        "singular": np.array([True, True, True, False, False]),
    }
    live = np.array([False, True, True, True, True])
    active[4, 0] = False
    assert robot_states(active, TASKS, monitor, live) == ["dead", "stalled", "singular", "avoiding", "moving"]


def test_swarm_summary_counts_live_robots_only() -> None:
    live = np.array([True, True, False])
    monitor = {"V": np.array([1.0, np.inf, 50.0]), "stalled": np.array([True, False, True])}
    active = np.array([[True, False, True], [True, True, True], [True, True, True]])
    summary = swarm_summary_message(3, 0.15, active, TASKS, monitor, live)
    assert summary["live"] == 2
    assert summary["active"] == {"obstacle": 2, "goal": 1, "swarm": 2}
    assert summary["monitor"] == {"V": {"min": 1.0, "max": 1.0}, "stalled": 1}


def _resolve(message: dict, fields: str) -> object:
    return functools.reduce(operator.getitem, fields.split("."), message)


def test_layout_shows_recorded_topics_and_fields(tmp_path: Path) -> None:
    record(tmp_path / "run.mcap", ticks=2)
    with open(tmp_path / "run.mcap", "rb") as file:
        last = {
            c.topic: json.loads(m.data) for _, c, m in make_reader(file).iter_messages(topics=[TOPIC_SWARM])
        }
    panels = json.loads(LAYOUT.read_text())["configById"]
    kinds = {panel_id.split("!")[0] for panel_id in panels}
    assert {"3D", "Plot", "RosOut"} <= kinds
    assert [p["topicToRender"] for i, p in panels.items() if i.startswith("RosOut!")] == [TOPIC_LOG]
    assert all(TOPIC_SCENE in p["topics"] for i, p in panels.items() if i.startswith("3D!"))
    paths = [path["value"] for i, p in panels.items() if i.startswith("Plot!") for path in p["paths"]]
    assert paths
    for path in paths:
        topic, fields = path.split(".", 1)
        assert topic == TOPIC_SWARM
        assert isinstance(_resolve(last[topic], fields), int | float), path


def test_obstacles_topic_is_announced_once_per_change(tmp_path: Path) -> None:
    record(tmp_path / "run.mcap", ticks=5)
    with open(tmp_path / "run.mcap", "rb") as file:
        announced = list(make_reader(file).iter_messages(topics=[TOPIC_OBSTACLES]))
    assert len(announced) == 1


def _write_until_killed(path: str, give_up_s: float = 30.0) -> None:
    """The SIGKILL test's writer: ticks until killed, printing each tick once it is on disk.

    It gives up after ``give_up_s`` so that a writer that never flushes fails the test quickly.
    """
    deadline = time.monotonic() + give_up_s
    with RunRecorder(path, SCENARIO, TASKS, flush_interval_s=0.02) as recorder:
        reported = None
        for k in count():
            if time.monotonic() > deadline:
                return
            recorder.write_tick(**synthetic_tick(k))
            if recorder.last_flushed_tick != reported:
                reported = recorder.last_flushed_tick
                print(reported, flush=True)
            time.sleep(0.002)


if __name__ == "__main__":
    _write_until_killed(sys.argv[1])


def test_a_world_that_starts_recording_clears_an_earlier_runs_results_and_not_before(tmp_path: Path) -> None:
    """The first tick recorded replaces the earlier run's run.mcap: its metrics, trajectory, scenario,
    plot and world.json go with it (kept, a launch killed before the world wrote its own left two runs
    mixed in one directory); a world that records nothing leaves them as they were."""
    import contextlib

    from nsb_swarm.deploy.processes import WORLD_FILE, _sinks
    from nsb_swarm.world.rundir import RUN_FILES
    from nsb_swarm.world.scenario import load_case

    earlier = [tmp_path / name for name in (*RUN_FILES, WORLD_FILE, "launch.json")]
    for path in earlier:
        path.write_text("an earlier run")
    scenario = load_case("a", overrides={"robots.count": N})
    with contextlib.ExitStack() as stack:
        (recorder,) = _sinks(stack, scenario, tmp_path, None, keep_crashed=False)
        assert all(path.exists() for path in earlier)  # nothing recorded yet
        recorder.write_tick(**synthetic_tick(0))
    assert [path.name for path in earlier if path.exists()] == ["launch.json"]  # the launcher's own
    assert len(read_recording(tmp_path / "run.mcap").ticks) == 1
