"""Runs to recordings and back: exactness, run directories derivable from run.mcap, killed writers."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nsb_swarm.world.recording import RunRecorder, read_recording
from nsb_swarm.world.reference import simulate
from nsb_swarm.world.replay import record_run, run_from_recording
from nsb_swarm.world.run import MONITOR_FIELDS, Run, RunBuilder
from nsb_swarm.world.rundir import write_run
from nsb_swarm.world.scenario import Scenario, load_case

SEED = 20150104
# A finite sensing range leaves robots far from every obstacle blind: their sigma_o is nan.
OVERRIDES = {"run.horizon": 6.0, "robots.sensing_range": 20.0}

# Records a run directory's run to run.mcap and SIGKILLs itself right after tick argv[3] is on disk.
KILLED_WRITER = """
import os, signal, sys
from nsb_swarm.world import recording
from nsb_swarm.world.replay import record_run
from nsb_swarm.world.rundir import read_run

last = int(sys.argv[3])
write_tick = recording.RunRecorder.write_tick

def write_then_die(self, tick, *args, **kwargs):
    write_tick(self, tick, *args, **kwargs)
    if tick == last:
        self.flush()
        os.kill(os.getpid(), signal.SIGKILL)

recording.RunRecorder.write_tick = write_then_die
record_run(read_run(sys.argv[1]), sys.argv[2])
"""


@pytest.fixture(scope="module")
def reference_run() -> Run:
    return simulate(load_case("a", seed=5, overrides=OVERRIDES))


def distributed_like_run(scenario: Scenario, steps: int) -> Run:
    """A run with the world node's extras, a robot that leaves and misses, and random commands."""
    rng = np.random.default_rng(SEED)
    builder = RunBuilder(scenario)
    n, t = scenario.n_robots, len(scenario.params.stack)
    for k in range(steps):
        live = np.ones(n, dtype=bool)
        live[k % n] = k < steps // 2
        monitor = {name: rng.normal(size=n) for name in MONITOR_FIELDS}
        for flag in ("singular", "stalled", "saturated"):
            monitor[flag] = rng.uniform(size=n) < 0.3
        monitor["V"][~live] = np.nan
        age = np.where(live, rng.integers(0, 3, n).astype(float), np.nan)
        extras = {
            "live": live,
            "deadline_miss": ~live,
            "data_age": age,
            "neighbours_heard": rng.integers(0, n, n),
        }
        u = np.where(live[:, None], rng.normal(size=(n, 2)), 0.0)
        builder.add_step(u, rng.uniform(size=(n, t)) < 0.5, monitor, extras)
    return builder.build()


def assert_runs_equal(back: Run, run: Run) -> None:
    assert back.scenario == run.scenario
    for name in ("positions", "velocities", "active", *MONITOR_FIELDS):
        expected, got = getattr(run, name), getattr(back, name)
        assert got.dtype == expected.dtype, name
        assert np.array_equal(got, expected, equal_nan=expected.dtype.kind == "f"), name
    assert set(back.extras) == set(run.extras)
    for name, expected in run.extras.items():
        assert back.extras[name].dtype == expected.dtype, name
        assert np.array_equal(back.extras[name], expected, equal_nan=expected.dtype.kind == "f"), name


def test_a_reference_run_reads_back_exactly(tmp_path: Path, reference_run: Run) -> None:
    assert np.isnan(reference_run.sigma_o).any() and not np.isnan(reference_run.sigma_o).all()
    record_run(reference_run, tmp_path / "run.mcap")
    recording = read_recording(tmp_path / "run.mcap")
    assert recording.complete and recording.live.all() and recording.extras == {}
    assert_runs_equal(run_from_recording(recording), reference_run)


def test_a_distributed_run_keeps_its_extras_and_live_mask(tmp_path: Path) -> None:
    run = distributed_like_run(load_case("c", seed=2), steps=30)
    record_run(run, tmp_path / "run.mcap")
    recording = read_recording(tmp_path / "run.mcap")
    assert np.array_equal(recording.live, run.extras["live"])
    assert_runs_equal(run_from_recording(recording), run)


@pytest.mark.parametrize("kind", ["reference", "distributed"])
def test_the_run_directory_is_derivable_from_run_mcap(tmp_path: Path, reference_run: Run, kind: str) -> None:
    run = reference_run if kind == "reference" else distributed_like_run(load_case("b", seed=1), steps=25)
    write_run(run, tmp_path / "original", plot=False)
    record_run(run, tmp_path / "run.mcap")
    write_run(run_from_recording(read_recording(tmp_path / "run.mcap")), tmp_path / "derived", plot=False)
    for name in ("metrics.json", "scenario.json"):
        assert (tmp_path / "derived" / name).read_text() == (tmp_path / "original" / name).read_text()
    with (
        np.load(tmp_path / "original" / "trajectory.npz") as original,
        np.load(tmp_path / "derived" / "trajectory.npz") as derived,
    ):
        assert sorted(derived.files) == sorted(original.files)
        for key in original.files:
            expected = original[key]
            assert derived[key].dtype == expected.dtype, key
            assert np.array_equal(derived[key], expected, equal_nan=expected.dtype.kind == "f"), key


def test_a_killed_writer_leaves_the_run_up_to_its_last_tick(tmp_path: Path, reference_run: Run) -> None:
    write_run(reference_run, tmp_path / "run", plot=False)
    path, last = tmp_path / "run.mcap", 23
    writer = subprocess.run(
        [sys.executable, "-c", KILLED_WRITER, str(tmp_path / "run"), str(path), str(last)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert writer.returncode == -9, writer.stderr
    recording = read_recording(path)
    assert not recording.complete and len(recording.ticks) == last + 1
    back = run_from_recording(recording)
    assert back.steps == last + 1
    assert np.array_equal(back.positions, reference_run.positions[: last + 2])
    assert np.array_equal(back.velocities, reference_run.velocities[: last + 1])
    assert np.array_equal(back.V, reference_run.V[: last + 1])


def test_a_recording_without_ticks_is_the_start_of_the_run(tmp_path: Path) -> None:
    scenario = load_case("d", seed=3)
    with RunRecorder(tmp_path / "run.mcap", scenario.to_dict(), scenario.params.stack):
        pass
    back = run_from_recording(read_recording(tmp_path / "run.mcap"))
    assert back.steps == 0 and back.V.shape == (0, scenario.n_robots)
    assert np.array_equal(back.positions, scenario.initial_positions[None])


def test_inconsistent_recordings_are_refused(tmp_path: Path, reference_run: Run) -> None:
    record_run(reference_run, tmp_path / "run.mcap")
    recording = read_recording(tmp_path / "run.mcap")
    skipped = dataclasses.replace(recording, ticks=np.delete(np.arange(len(recording.ticks) + 1), 7))
    with pytest.raises(ValueError, match="tick 7 expected, 8 found"):
        run_from_recording(skipped)
    with pytest.raises(ValueError, match="not the scenario's stack"):
        run_from_recording(dataclasses.replace(recording, task_names=("goal", "obstacle", "swarm")))
    monitor = {name: v for name, v in recording.monitor.items() if name != "stalled"}
    with pytest.raises(ValueError, match="lacks the monitor field"):
        run_from_recording(dataclasses.replace(recording, monitor=monitor))
