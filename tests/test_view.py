"""The ``plot``, ``animate`` and ``replay`` commands end to end, and the figures' content as data."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nsb_swarm.world.figures import DEFAULT_MAX_FRAMES, frame_samples, save_animation, timeline_panels
from nsb_swarm.world.recording import read_recording
from nsb_swarm.world.reference import simulate
from nsb_swarm.world.replay import record_run
from nsb_swarm.world.run import Run, RunBuilder
from nsb_swarm.world.rundir import read_run
from nsb_swarm.world.scenario import load_case, parse_scenario

CLI = [sys.executable, "-m", "nsb_swarm.deploy.cli"]
STEPS = 50


def _nsb(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=100)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated run directory of case (a), seed 4, over STEPS steps, with its run.mcap."""
    out = tmp_path_factory.mktemp("view") / "run"
    result = _nsb("simulate", "--case", "a", "--seed", "4", "--set", "run.horizon=5", "--out", str(out))
    assert result.returncode == 0, result.stderr
    record_run(read_run(out), out / "run.mcap")
    return out


def _png(path: Path) -> tuple[int, int]:
    with Image.open(path) as image:
        assert image.format == "PNG"
        image.load()
        return image.size


def test_plot_draws_trajectories_and_timelines(run_dir: Path) -> None:
    result = _nsb("plot", str(run_dir))
    assert result.returncode == 0, result.stderr
    for name in ("trajectories.png", "timelines.png"):
        assert f"wrote {run_dir / 'plots' / name}" in result.stdout
        width, height = _png(run_dir / "plots" / name)
        assert width > 500 and height > 500


def test_plot_of_a_directory_without_a_run_fails_clearly(tmp_path: Path) -> None:
    result = _nsb("plot", str(tmp_path))
    assert result.returncode == 2
    assert f"{tmp_path}: no trajectory.npz (not a run directory)" in result.stderr


def test_animate_writes_one_gif_frame_per_shown_tick(run_dir: Path, tmp_path: Path) -> None:
    gif = tmp_path / "run.gif"
    result = _nsb("animate", str(run_dir), "--out", str(gif), "--every", "7", "--fps", "5", "--trail", "2")
    assert result.returncode == 0, result.stderr
    frames = math.ceil(STEPS / 7) + 1
    assert f"wrote {gif}: {frames} frames" in result.stdout
    with Image.open(gif) as image:
        assert image.format == "GIF" and image.n_frames == frames
        assert image.info["duration"] == 200 and image.size == (400, 400)
        first = np.asarray(image.convert("RGB"))
        image.seek(frames - 1)
        last = np.asarray(image.convert("RGB"))
    assert (first != last).any(axis=-1).sum() > 100  # the robots moved and the clock changed


def test_animate_refuses_a_zero_stride(run_dir: Path, tmp_path: Path) -> None:
    result = _nsb("animate", str(run_dir), "--out", str(tmp_path / "x.gif"), "--every", "0")
    assert result.returncode == 2 and "--every: 0 is below 1" in result.stderr


def test_replay_rebuilds_the_run_directory_from_the_recording(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "replayed"
    result = _nsb("replay", str(run_dir / "run.mcap"), "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert f"complete recording, {STEPS} of {STEPS} ticks" in result.stdout
    assert f"fig2a seed 4: 21 robots, {STEPS} steps" in result.stdout
    assert (out / "metrics.json").read_text() == (run_dir / "metrics.json").read_text()
    for name in ("trajectories.png", "timelines.png"):
        assert _png(out / name)
    assert np.array_equal(read_run(out).positions, read_run(run_dir).positions)


def test_replay_defaults_to_a_replay_directory_next_to_the_recording(tmp_path: Path) -> None:
    run = simulate(load_case("d", seed=1, overrides={"run.horizon": 1.0}))
    record_run(run, tmp_path / "run.mcap")
    result = _nsb("replay", str(tmp_path / "run.mcap"))
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "replay" / "metrics.json").read_text())["steps"] == 10


@pytest.mark.parametrize("kept", [0.5, 0.99])
def test_replay_of_a_cut_recording_says_so_and_renders_what_is_there(
    run_dir: Path, tmp_path: Path, kept: float
) -> None:
    data = (run_dir / "run.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(kept * len(data))])  # at least the footer is gone
    recovered = len(read_recording(cut).ticks)
    result = _nsb("replay", str(cut), "--out", str(tmp_path / "out"))
    assert result.returncode == 0, result.stderr
    assert "incomplete recording (its writer stopped without closing it)" in result.stdout
    assert f"{recovered} of {STEPS} ticks recovered" in result.stdout
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["steps"] == recovered
    assert _png(tmp_path / "out" / "timelines.png")


def test_replay_of_a_file_that_is_no_recording_fails_clearly(tmp_path: Path) -> None:
    (tmp_path / "junk.mcap").write_bytes(b"not mcap at all")
    result = _nsb("replay", str(tmp_path / "junk.mcap"))
    assert result.returncode == 2 and "not a readable recording (not an MCAP file)" in result.stderr
    assert not (tmp_path / "replay").exists()


@pytest.mark.parametrize("steps, every", [(0, 3), (1, 1), (50, 7), (49, 7), (2000, 1), (2000, 13)])
def test_frame_samples_stride_from_zero_and_end_on_the_last_sample(steps: int, every: int) -> None:
    samples = frame_samples(steps, every)
    assert samples[0] == 0 and samples[-1] == steps
    assert len(samples) == (math.ceil(steps / every) + 1 if steps else 1)
    assert np.all(np.diff(samples)[:-1] == every) and np.all(np.diff(samples) <= every)


@pytest.mark.parametrize("steps", [10, 199, 200, 398, 399, 2000, 100_000])
def test_the_default_stride_is_the_smallest_within_the_frame_bound(steps: int) -> None:
    samples = frame_samples(steps)
    every = samples[1] - samples[0]
    assert len(samples) <= DEFAULT_MAX_FRAMES
    assert every == 1 or len(frame_samples(steps, every - 1)) > DEFAULT_MAX_FRAMES


def test_frame_samples_refuse_bad_bounds() -> None:
    with pytest.raises(ValueError, match="every must be at least 1"):
        frame_samples(10, 0)
    with pytest.raises(ValueError, match="max_frames must be at least 2"):
        frame_samples(10, max_frames=1)


def test_timelines_of_a_reference_run_hold_the_metric_and_monitor_panels() -> None:
    run = simulate(load_case("a", seed=4, overrides={"run.horizon": 2.0}))
    panels = {panel.title: panel for panel in timeline_panels(run)}
    assert list(panels) == [
        "distance to goal",
        "min obstacle clearance",
        "min inter-robot distance",
        "swarm radius (around the centroid)",
        "Lyapunov V",
        "independence margin J_g N_o J_g^T",
        "stalled and singular robots",
    ]
    goal = panels["distance to goal"]
    distances = np.linalg.norm(run.positions - run.scenario.goal, axis=-1)
    assert [c.label for c in goal.curves] == ["mean", "max"]
    assert np.array_equal(goal.curves[1].values, distances.max(axis=1))
    assert np.array_equal(goal.curves[0].times, run.times)
    assert goal.levels == (("goal radius", run.scenario.goal_radius),)
    v = panels["Lyapunov V"]
    assert v.log and np.array_equal(v.curves[1].values, run.V.max(axis=1))
    assert np.array_equal(v.curves[1].times, run.times[:-1])


def _three_robots_one_leaving() -> Run:
    """Three steps of three robots with no obstacles; robot 1 leaves after the first step."""
    scenario = parse_scenario("[robots]\npositions = [[10.0, 10.0], [30.0, 10.0], [50.0, 40.0]]\n")
    builder = RunBuilder(scenario)
    ages = [[0.0, np.nan, 2.0], [np.nan, np.nan, np.nan], [1.0, 0.0, np.nan]]
    for k, age in enumerate(ages):
        monitor = {"V": np.ones(3), "independence": np.ones(3), "sigma_o": np.full(3, np.nan)}
        monitor |= {flag: np.zeros(3, dtype=bool) for flag in ("singular", "stalled", "saturated")}
        extras = {"live": np.array([True, k == 0, True]), "data_age": np.array(age)}
        builder.add_step(np.full((3, 2), 5.0), np.zeros((3, 3), dtype=bool), monitor, extras)
    return builder.build()


def test_timelines_of_a_distributed_run_add_live_robots_and_data_age() -> None:
    panels = {panel.title: panel for panel in timeline_panels(_three_robots_one_leaving())}
    assert "min obstacle clearance" not in panels  # the scenario has no obstacles
    assert panels["live robots"].curves[0].values.tolist() == [3, 2, 2]
    oldest = panels["neighbour-data age"].curves[0].values
    assert oldest[0] == 2.0 and np.isnan(oldest[1]) and oldest[2] == 1.0


def test_an_animation_of_a_distributed_run_greys_robots_that_left(tmp_path: Path) -> None:
    run = _three_robots_one_leaving()
    assert save_animation(run, tmp_path / "run.gif", every=1, trail_s=0.0) == 4
    orange = np.array([255, 127, 14])  # robot 1's colour, C1
    with Image.open(tmp_path / "run.gif") as image:
        counts = []
        for k in range(image.n_frames):
            image.seek(k)
            pixels = np.asarray(image.convert("RGB")).reshape(-1, 3).astype(int)
            counts.append(int((np.abs(pixels - orange).max(axis=1) < 30).sum()))
    assert counts[0] > 3 and counts[1:] == [0, 0, 0]  # live at tick 0 only
