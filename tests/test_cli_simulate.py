"""The ``simulate`` and ``reproduce`` commands end to end, as subprocesses."""

from __future__ import annotations

import io
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nsb_swarm.deploy.cmd_simulate import ProgressLine, simulate_summary
from nsb_swarm.world.rundir import read_run

CLI = [sys.executable, "-m", "nsb_swarm.deploy.cli"]
PNG = b"\x89PNG\r\n\x1a\n"


def _nsb(*args: str, timeout: float = 100.0) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout)


def _strict_json(path: Path) -> dict:
    def refuse(constant: str):
        raise ValueError(f"{constant} is not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_simulate_a_case_writes_a_valid_run_directory(tmp_path):
    out = tmp_path / "run"
    result = _nsb("simulate", "--case", "a", "--seed", "3", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "fig2a seed 3: 21 robots, 2000 steps" in result.stdout and "converged: yes" in result.stdout
    assert "simulate fig2a: 2000/2000 (100 %)" in result.stderr
    metrics = _strict_json(out / "metrics.json")
    assert metrics["seed"] == 3 and metrics["goal"]["converged"]
    assert _strict_json(out / "scenario.json")["robots"]["count"] == 21
    assert (out / "trajectories.png").read_bytes()[:8] == PNG
    with np.load(out / "trajectory.npz") as data:
        assert data["positions"].shape == (2001, 21, 2) and data["active"].shape == (2000, 21, 3)
    assert read_run(out).scenario.seed == 3


def test_simulate_a_scenario_file(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text("[run]\ndt = 0.1\nhorizon = 2.0\n[robots]\ncount = 3\n[obstacles]\ncount = 2\n")
    result = _nsb(
        "simulate", str(path), "--seed", "9", "--out", str(tmp_path / "run"), "--engine", "per-robot"
    )
    assert result.returncode == 0, result.stderr
    assert "tiny seed 9: 3 robots, 20 steps" in result.stdout
    assert _strict_json(tmp_path / "run" / "metrics.json")["steps"] == 20


def test_simulate_takes_the_per_robot_engine_where_the_batch_cannot_run(tmp_path):
    path = tmp_path / "short-sight.toml"
    path.write_text("[run]\ndt = 0.1\nhorizon = 1.0\n[robots]\ncount = 3\nsensing_range = 0.0\n")
    assert _nsb("simulate", str(path), "--out", str(tmp_path / "run")).returncode == 0
    refused = _nsb("simulate", str(path), "--out", str(tmp_path / "run"), "--engine", "batch")
    assert refused.returncode == 2 and "use the per-robot engine" in refused.stderr


def test_a_bad_scenario_exits_non_zero_with_the_message(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[run]\ndt = 0.1\n[robots]\ncuont = 3\n")
    result = _nsb("simulate", str(path), "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    assert f"{path}:4: robots.cuont: unknown key; did you mean 'robots.count'?" in result.stderr
    assert not (tmp_path / "run").exists()


def test_unstable_dt_needs_the_flag(tmp_path):
    path = tmp_path / "coarse.toml"
    path.write_text("[run]\ndt = 1.5\nhorizon = 3.0\n[robots]\ncount = 2\n")
    refused = _nsb("simulate", str(path), "--out", str(tmp_path / "refused"))
    assert (
        refused.returncode == 2 and "run.dt: Euler step unstable: |lambda_o| dt = 2.25 >= 2" in refused.stderr
    )
    allowed = _nsb("simulate", str(path), "--out", str(tmp_path / "allowed"), "--allow-unstable-dt")
    assert allowed.returncode == 0, allowed.stderr
    # A gain made unstable by --set is blamed on the --set, not on the file's dt.
    gain = _nsb("simulate", "--case", "a", "--set", "controller.lambda_o=-25", "--out", str(tmp_path / "g"))
    assert gain.returncode == 2 and "<overrides>: controller.lambda_o: Euler step unstable" in gain.stderr
    assert "|lambda_o| dt = 2.5 >= 2 (use a smaller run.dt or gain, or --allow-unstable-dt)" in gain.stderr


def test_simulate_needs_a_scenario_source(tmp_path):
    result = _nsb("simulate", "--out", str(tmp_path))
    assert result.returncode == 2 and "one of the arguments SCENARIO.toml --case is required" in result.stderr


@pytest.mark.parametrize(
    ("command", "flags"),
    [
        ("simulate", ["--case", "--seed", "--allow-unstable-dt", "--out", "--engine", "SCENARIO.toml"]),
        ("reproduce", ["--out", "--seeds", "--jobs"]),
    ],
)
def test_help_explains_every_flag(command, flags):
    result = _nsb(command, "--help")
    assert result.returncode == 0
    # argparse prints each argument as "  FLAG [METAVAR]  help", the help possibly on the next lines.
    entries = re.split(r"\n  (?=\S)", result.stdout)
    for flag in flags:
        entry = next(e for e in entries if e.startswith(flag))
        assert len(entry.split()) >= 5, f"{flag} has no explanation: {entry!r}"


def test_reproduce_writes_summary_and_figure(tmp_path):
    result = _nsb("reproduce", "--seeds", "1", "--jobs", "2", "--out", str(tmp_path), timeout=110.0)
    assert result.returncode == 0, result.stderr
    summary = _strict_json(tmp_path / "summary.json")
    cases = {c["case"]: c for c in summary["cases"]}
    assert list(cases) == ["a", "b", "c", "d"]
    keys = {
        "N",
        "lambda_o",
        "lambda_g",
        "seeds",
        "collision_rate",
        "convergence_rate",
        "min_clearance",
        "expected",
        "verdict",
        "details",
    }
    assert all(keys <= set(c) for c in cases.values())
    assert all(c["seeds"] == [0] and c["verdict"] in ("reproduced", "not reproduced") for c in cases.values())
    assert (cases["b"]["N"], cases["b"]["lambda_o"]) == (41, -0.5)
    assert (tmp_path / "fig2.png").read_bytes()[:8] == PNG
    assert "(d) N = 13, lambda_o = -1.5, lambda_g = -0.05:" in result.stdout
    assert "reproduce (runs): 4/4 (100 %)" in result.stderr


def test_reproduce_refuses_zero_seeds(tmp_path):
    result = _nsb("reproduce", "--seeds", "0", "--out", str(tmp_path))
    assert result.returncode == 2 and "--seeds and --jobs must be at least 1" in result.stderr


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_line_is_throttled_and_ends_the_line_on_a_terminal():
    stream = Terminal()
    progress = ProgressLine("work", stream, interval=3600.0)
    for done in range(1, 6):
        progress(done, 5)
    text = stream.getvalue()
    assert text.count("\r") == 2 and "work: 1/5 (20 %)" in text and "work: 5/5 (100 %)" in text
    assert "2/5" not in text and text.endswith(" s\n") and text.count("\n") == 1


def test_progress_written_to_a_file_or_pipe_is_whole_lines():
    stream = io.StringIO()  # not a terminal: a log gets one line per report, never a carriage return
    progress = ProgressLine("work", stream, interval=0.0)
    for done in range(1, 6):
        progress(done, 5)
    lines = stream.getvalue().splitlines()
    assert "\r" not in stream.getvalue() and len(lines) == 2  # the first, then the final: 5 s apart
    assert lines[0].startswith("work: 1/5 (20 %)") and lines[1].startswith("work: 5/5 (100 %)")


@pytest.mark.parametrize("converged", [True, False])
def test_the_summary_says_when_the_swarm_was_first_all_in_and_whether_it_stayed(converged):
    goal = {"converged": converged, "radius": 10.0, "time_100": 77.8}
    goal.update(final_distance_mean=3.0 if converged else 11.7, final_distance_max=6.0 if converged else 13.8)
    metrics = {
        "scenario": "fig2a",
        "seed": 0,
        "robots": 8,
        "steps": 2000,
        "collisions": {"obstacle": {"robots": 0}, "robot": {"pairs": 0}},
        "min_clearance": 1.0,
        "safety_zone": {"max_penetration": 0.0},
        "goal": goal,
    }
    line = simulate_summary(metrics, "runs/x").splitlines()[3]
    assert ("converged: yes" if converged else "converged: no") in line
    tail = "all within 10 m first at t = 77.8 s" + ("" if converged else ", not at the end")
    assert line.endswith(tail + ")"), line
