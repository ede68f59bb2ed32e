"""Faults applied by real processes over Zenoh on loopback: every fault type the processes apply
(``--faults``), a robot restarted and a world SIGKILLed and resumed. Case (a) with 9 robots, short
horizons; the assertions check the same numbers the pure core produces (the reference simulator, the
controller recomputed from the recorded positions)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from swarmutil import (
    FAST_RECONNECT,
    finish,
    launch_argv,
    launched,
    reference_positions,
    scripted_argv,
    trajectory,
    world_json,
    write_faults,
)

from nsb_swarm.world.metrics import age_summary, step_series
from nsb_swarm.world.recording import read_recording
from nsb_swarm.world.reference import per_robot_output, simulate
from nsb_swarm.world.rundir import read_metrics, read_run
from nsb_swarm.world.scenario import load_case

pytestmark = pytest.mark.network

N = 9
DT = 0.1
RETRANSMIT = ["--retransmit", "0.03"]
FAST_RETRIES = ["--retransmit", "0.01"]
"""For runs where most ticks lose something: such a tick needs a few rounds of retries, each at least the
retransmit interval, so a short one keeps the test quick (the 20 % loss run: about 35 s at 10 ms)."""


def settings(horizon: float) -> list[str]:
    return [f"robots.count={N}", f"run.horizon={horizon}"]


def overrides(horizon: float) -> dict:
    return {"robots.count": N, "run.horizon": horizon}


def launch_with_faults(out, horizon: float, schedule: str, extra=()) -> tuple[int, str]:
    """``launch`` case (a) with the schedule given to every process; returns the exit code and stderr."""
    out.mkdir(parents=True, exist_ok=True)
    faults = write_faults(out / "faults.json", schedule, N, DT)
    argv = launch_argv(out, "a", settings(horizon), ["--faults", str(faults), *RETRANSMIT, *extra])
    with launched(argv) as proc:
        return finish(proc, 200)


def robots(out) -> dict[int, dict[str, float]]:
    """Every robot's end-of-run counters, as the world wrote them."""
    return {int(i): counters for i, counters in world_json(out)["robots"].items()}


def no_child_failed(code: int, err: str) -> None:
    assert code == 0, err
    assert "exited with" not in err, err  # the launcher names every child that did not exit cleanly


# --- loss ---------------------------------------------------------------------------------------------

LOSS = """
[[fault]]
at = 2.0
fault = "drop"
targets = "all"
params = { p = 0.2, streams = ["state", "pose"], direction = "in" }

[[fault]]
at = 2.0
fault = "drop"
targets = "world"
params = { p = 0.2, streams = ["command", "telemetry"], direction = "in" }

[heal]
at = 20.0
"""
"""The loss of loss-20.toml, while most of the robots that enter a safety zone do so (2 s to 20 s)."""


@pytest.mark.timeout(240)
def test_under_20_percent_loss_case_a_converges_without_collision(tmp_path):
    horizon = 85.0
    no_child_failed(*launch_with_faults(tmp_path, horizon, LOSS, FAST_RETRIES))
    metrics = read_metrics(tmp_path)
    assert metrics["collisions"]["obstacle"]["robots"] == 0
    assert metrics["goal"]["converged"], metrics["goal"]["final_distances"]
    assert metrics["safety_zone"]["robots_entered"] > 0  # the avoidance was exercised
    world = world_json(tmp_path)
    run = read_run(tmp_path)
    misses = int(run.extras["deadline_miss"].sum())
    assert world["deadline_misses"] == misses  # counted where they happen, not hidden
    assert world["deadline_miss_ticks"] == int(run.extras["deadline_miss"].any(axis=1).sum()) <= misses
    assert world["fault_counters"]["fault.1-drop.command.dropped"] > 0
    assert world["states_resent"] > 0
    for counters in robots(tmp_path).values():
        assert counters["fault.0-drop.pose.dropped"] > 0 and counters["fault.0-drop.state.dropped"] > 0
    if misses == 0:  # every loss recovered in time: the run is the fault-free one, bit for bit
        assert np.array_equal(run.positions, reference_positions("a", overrides(horizon)))


# --- delay, duplication, reordering -------------------------------------------------------------------

RETIMING = """
[[fault]]
at = 1.0
duration = 6.0
fault = "delay"
targets = [0, 1, 2]
params = { mean_s = 0.01, jitter_s = 0.005, streams = ["pose", "state"] }

[[fault]]
at = 1.0
duration = 6.0
fault = "duplicate"
targets = [3, 4, 5]
params = { p = 0.3, streams = ["pose", "state"] }

[[fault]]
at = 1.0
duration = 6.0
fault = "reorder"
targets = [6, 7, 8]
params = { p = 0.3, max_hold_s = 0.02, streams = "pose" }

[[fault]]
at = 1.0
duration = 6.0
fault = "duplicate"
targets = "world"
params = { p = 0.3, streams = "command" }
"""


@pytest.fixture(scope="module")
def retimed(tmp_path_factory):
    """One run with delay, duplication and reordering on three groups of robots, 1 s to 7 s."""
    out = tmp_path_factory.mktemp("retimed")
    return out, launch_with_faults(out, 10.0, RETIMING)


@pytest.mark.timeout(240)
@pytest.mark.parametrize(
    "fault, robot_ids, counter",
    [
        ("delay", [0, 1, 2], "delayed"),
        ("duplicate", [3, 4, 5], "duplicated"),
        ("reorder", [6, 7, 8], "reordered"),
    ],
)
def test_delayed_duplicated_and_reordered_runs_complete_count_and_stay_exact(
    retimed, fault, robot_ids, counter
):
    out, result = retimed
    no_child_failed(*result)
    entry = {"delay": 0, "duplicate": 1, "reorder": 2}[fault]
    counters = robots(out)
    for i in robot_ids:
        assert counters[i][f"fault.{entry}-{fault}.pose.{counter}"] > 0
        assert not any(f"-{fault}." in name for name in counters[(i + 3) % N])  # another group's robot
    if fault == "duplicate":
        assert world_json(out)["streams"]["command"]["dropped"] > 0  # the world's copies, refused
    assert np.array_equal(trajectory(out)["positions"], reference_positions("a", overrides(10.0)))


# --- corruption ---------------------------------------------------------------------------------------

CORRUPTION = """
[[fault]]
at = 1.0
duration = 4.0
fault = "corrupt"
targets = "all"
params = { p = 0.2, mode = "truncate", streams = "state" }

[[fault]]
at = 1.0
duration = 8.0
fault = "corrupt"
targets = "all"
params = { p = 0.2, bytes = 3, streams = "pose" }

[[fault]]
at = 5.0
duration = 4.0
fault = "corrupt"
targets = "world"
params = { p = 0.2, bytes = 3, streams = "command" }
"""


@pytest.mark.timeout(240)
def test_corrupted_bytes_are_counted_invalid_and_never_crash_a_process(tmp_path):
    no_child_failed(*launch_with_faults(tmp_path, 10.0, CORRUPTION, FAST_RETRIES))
    for counters in robots(tmp_path).values():
        # a truncated payload never decodes: one invalid state per truncation
        assert counters["state.invalid"] == counters["fault.0-corrupt.state.corrupted"] > 0
        # three flipped bytes may still decode (a silent value error), but mostly they do not
        flipped = counters["fault.1-corrupt.pose.corrupted"]
        assert 0.5 * flipped <= counters["pose.invalid"] <= flipped
    world = world_json(tmp_path)
    flipped = world["fault_counters"]["fault.2-corrupt.command.corrupted"]
    assert flipped > 0 and 0.5 * flipped <= world["streams"]["command"]["invalid"] <= flipped
    assert world["ticks"] == 100


# --- partition ----------------------------------------------------------------------------------------

PARTITION = """
[[fault]]
at = 5.0
duration = 10.0
fault = "partition"
targets = "all"
params = { groups = 2 }
"""


@pytest.mark.timeout(240)
def test_a_partition_keeps_the_halves_apart_for_ten_seconds_then_the_swarm_reunites(tmp_path):
    horizon = 40.0
    no_child_failed(*launch_with_faults(tmp_path, horizon, PARTITION))
    run = read_run(tmp_path)
    age = run.extras["data_age"]
    assert not run.extras["deadline_miss"].any()  # nobody waits for the other half
    assert np.all(age[:50] == 0) and np.all(age[150:] == 0)
    assert np.array_equal(age[149], np.full(N, 100.0))  # the other half's poses, last heard at tick 49
    for counters in robots(tmp_path).values():
        assert counters["fault.0-partition.pose.dropped"] > 0
    control = load_case("a", overrides=overrides(horizon))
    radius = step_series(run)["swarm_radius"]
    control_radius = step_series(simulate(control))["swarm_radius"]
    assert not np.array_equal(radius[50:150], control_radius[50:150])
    assert abs(radius[-1] - control_radius[-1]) <= 0.05 * control_radius[-1], (radius[-1], control_radius[-1])


# --- sensing and actuation ----------------------------------------------------------------------------

SENSING = """
[[fault]]
at = 0.5
duration = 1.0
fault = "pose_noise"
targets = [1]
params = { sigma_m = 2.0 }

[[fault]]
at = 2.0
duration = 0.5
fault = "stuck_velocity"
targets = [2]
params = { velocity = [0.5, -0.25] }

[[fault]]
at = 3.0
duration = 0.5
fault = "bias_velocity"
targets = [3]
params = { bias = [0.3, 0.1] }

[[fault]]
at = 4.0
fault = "lie"
targets = [0]
params = { offset = [40.0, 0.0] }
"""


@pytest.fixture(scope="module")
def sensed(tmp_path_factory):
    """One 6 s run: noise on robot 1, a stuck robot 2, a biased robot 3, then robot 0 lies to the end."""
    out = tmp_path_factory.mktemp("sensed")
    result = launch_with_faults(out, 6.0, SENSING)
    return out, result


def _commands(out):
    """The recorded run, and every robot's command recomputed from the recorded (true) positions."""
    run = read_run(out)
    plain = np.stack([per_robot_output(run.scenario, p).u for p in run.positions[:-1]])
    return run, plain


@pytest.mark.timeout(240)
def test_pose_noise_changes_the_noisy_robots_command_only_in_its_window(sensed):
    out, result = sensed
    no_child_failed(*result)
    run, plain = _commands(out)
    assert all(not np.array_equal(run.velocities[k, 1], plain[k, 1]) for k in range(5, 15))
    assert np.array_equal(run.velocities[15:20], plain[15:20])
    assert robots(out)[1]["fault.0-pose_noise.altered"] == 10


@pytest.mark.timeout(240)
def test_a_stuck_robot_sends_the_stuck_velocity(sensed):
    out, result = sensed
    no_child_failed(*result)
    run, plain = _commands(out)
    expected = plain[20:25].copy()
    expected[:, 2] = [0.5, -0.25]
    assert np.array_equal(run.velocities[20:25], expected)
    assert robots(out)[2]["fault.1-stuck_velocity.altered"] == 5


@pytest.mark.timeout(240)
def test_a_biased_robot_sends_its_command_plus_the_bias(sensed):
    out, result = sensed
    no_child_failed(*result)
    run, plain = _commands(out)
    expected = plain[30:35].copy()
    expected[:, 3] += [0.3, 0.1]
    assert np.array_equal(run.velocities[30:35], expected)
    assert robots(out)[3]["fault.2-bias_velocity.altered"] == 5


@pytest.mark.timeout(240)
def test_a_liar_misleads_its_neighbours_and_still_controls_itself_on_the_truth(sensed):
    out, result = sensed
    no_child_failed(*result)
    run, plain = _commands(out)
    for k in range(40, run.steps):
        told = run.positions[k].copy()
        told[0] += [40.0, 0.0]
        assert np.array_equal(run.velocities[k, 1:], per_robot_output(run.scenario, told).u[1:])
        assert np.array_equal(run.velocities[k, 0], plain[k, 0])
    assert not np.array_equal(run.velocities[40:, 1:], plain[40:, 1:])
    control = reference_positions("a", overrides(6.0))
    assert not np.array_equal(run.positions[-1, 1:], control[-1, 1:])  # the others went elsewhere
    assert robots(out)[0]["fault.3-lie.altered"] == 20


# --- realtime -----------------------------------------------------------------------------------------

REALTIME_LOSS = """
[[fault]]
at = 1.0
fault = "drop"
targets = "all"
params = { p = 0.2, streams = ["state", "pose"] }
"""


@pytest.mark.timeout(240)
def test_realtime_under_loss_holds_the_last_command_and_records_the_ages(tmp_path):
    no_child_failed(
        *launch_with_faults(tmp_path, 8.0, REALTIME_LOSS, ["--mode", "realtime", "--realtime-factor", "2"])
    )
    run = read_run(tmp_path)
    assert run.steps == 80
    extras = run.extras
    assert np.nanmax(extras["command_age"][10:]) >= 1  # a lost state: the previous command held
    assert np.nanmax(extras["data_age"][10:]) > 0
    assert not extras["deadline_miss"][0].any()  # the clock started once every robot had answered
    staleness = world_json(tmp_path)["staleness"]
    assert staleness["command_age_ticks"] == pytest.approx(age_summary(extras["command_age"]))
    assert staleness["data_age_ticks"]["max"] == np.nanmax(extras["data_age"])
    assert not np.array_equal(run.positions, reference_positions("a", overrides(8.0)))


# --- process faults: a robot restarted, the world SIGKILLed and resumed --------------------------------


def scripted(out, horizon: float, actions: list[dict]) -> tuple[int, str]:
    spec = {
        "out": str(out),
        "scenario": ["--case", "a", *sum((["--set", s] for s in settings(horizon)), [])],
        "robots": N,
        "world_args": ["--deadline", "2.0", *RETRANSMIT],
        "agent_args": RETRANSMIT,
        "extra": ["--lease", "1.0", "--cfg", FAST_RECONNECT],
        "actions": actions,
    }
    with launched(scripted_argv(spec)) as proc:
        return finish(proc, 200)


@pytest.mark.timeout(240)
def test_a_restarted_robot_rejoins_and_converges(tmp_path):
    """Killed at tick 100 and started again at tick 110 (not after a second of wall time, which a fast
    machine played as 100 ticks and more, and the robot did not catch up by the horizon), with time to
    catch up."""
    victim, horizon = 4, 100.0
    actions = [
        {"tick": 100, "do": "kill_robot", "robot": victim},
        {"tick": 110, "do": "start_robot", "robot": victim},
    ]
    code, err = scripted(tmp_path, horizon, actions)
    assert code == 0, err
    events = [e for e in world_json(tmp_path)["membership"] if e["robot"] == victim]
    assert [e["event"] for e in events][:3] == ["joined", "left", "joined"]
    run = read_run(tmp_path)
    live = run.extras["live"][:, victim]
    gone = np.flatnonzero(~live)
    assert gone.size and gone[0] >= 100 and live[gone[-1] + 1 :].all()
    assert np.all(run.positions[gone[0] : gone[-1] + 2, victim] == run.positions[gone[0], victim])
    metrics = read_metrics(tmp_path)
    assert metrics["collisions"]["obstacle"]["robots"] == 0
    assert metrics["goal"]["converged"], metrics["goal"]["final_distances"]
    assert robots(tmp_path)[victim]["state.received"] < robots(tmp_path)[0]["state.received"]  # a new process


@pytest.mark.timeout(240)
def test_a_world_killed_and_resumed_finishes_with_every_tick_recorded_once(tmp_path):
    horizon = 15.0
    actions = [{"tick": 80, "do": "kill_world"}, {"tick": 80, "sleep_s": 0.5, "do": "resume_world"}]
    code, err = scripted(tmp_path, horizon, actions)
    assert code == 0, err
    script = json.loads((tmp_path / "script.json").read_text())
    assert [a["do"] for a in script] == ["kill_world", "resume_world"]
    assert (tmp_path / "run.1.mcap").exists()
    steps = int(horizon / DT)
    recording = read_recording(tmp_path / "run.mcap")
    assert recording.complete and recording.ticks.tolist() == list(range(steps))
    positions = trajectory(tmp_path)["positions"]
    assert positions.shape == (steps + 1, N, 2)
    assert np.array_equal(positions, reference_positions("a", overrides(horizon)))  # lockstep: the same run
    world = world_json(tmp_path)
    assert 0 < world["resumed_from"] <= script[0]["seen_tick"] + 1
    assert all(counters["node.world_returns"] == 1 for counters in robots(tmp_path).values())
