"""Parameter sweeps: reading --param, the grid, the ``sweep`` command end to end, the heatmap."""

from __future__ import annotations

import csv
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nsb_swarm.deploy.sweep import (
    MAX_POINTS,
    MAX_VALUES,
    Param,
    ScenarioSource,
    SweepError,
    check_grid,
    grid,
    parse_param,
    save_heatmap,
)

CLI = [sys.executable, "-m", "nsb_swarm.deploy.cli"]

# Four robots start left of one obstacle with the goal straight behind it: a positive lambda_o drives
# them into it, and lambda_g decides whether they arrive within the horizon.
TINY = """
name = "tiny"
[run]
seed = 7
dt = 0.1
horizon = 12.0
[robots]
count = 4
region = [130.0, 200.0, 170.0, 300.0]
[obstacles]
centres = [[250.0, 250.0]]
radius = 30.0
safety_margin = 15.0
[goal]
position = [400.0, 250.0]
radius = 10.0
"""
GRID = ["--param", "lambda_o=-1.5,0.5", "--param", "lambda_g=0.1:0.4:0.15"]
SEEDS = 4


def _nsb(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=100)


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sweep") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def swept(tiny: Path) -> tuple[Path, subprocess.CompletedProcess]:
    out = tiny.parent / "out"
    return out, _nsb("sweep", str(tiny), *GRID, "--seeds", str(SEEDS), "--jobs", "2", "--out", str(out))


# --- reading --param -----------------------------------------------------------------------------------


def test_a_range_includes_its_stop_and_is_exact_in_decimal() -> None:
    param = parse_param("lambda_o=-2:0.5:0.25")
    assert param.key == "controller.lambda_o"
    assert param.values == (-2.0, -1.75, -1.5, -1.25, -1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5)
    assert parse_param("lambda_g=0.1:-0.1:-0.1").values == (0.1, 0.0, -0.1)
    assert parse_param("lambda_g=-0.05:0.1:0.05").values == (-0.05, 0.0, 0.05, 0.1)
    assert parse_param("x=0:1:0.3").values == (0.0, 0.3, 0.6, 0.9)


def test_integer_ranges_give_ints_and_dotted_names_are_kept() -> None:
    param = parse_param("robots.count=10:30:10")
    assert param == Param("robots.count", (10, 20, 30))
    assert all(type(v) is int for v in param.values)
    assert parse_param("run.horizon=10.0:20:10").values == (10.0, 20.0)


def test_lists_hold_toml_values() -> None:
    assert parse_param("lambda_o=-1.5,-0.5").values == (-1.5, -0.5)
    assert parse_param('preset="paper","safe"') == Param("controller.preset", ("paper", "safe"))
    assert parse_param("robots.count=3") == Param("robots.count", (3,))


@pytest.mark.parametrize(
    "text, message",
    [
        ("lambda_o", "expected NAME=START:STOP:STEP or NAME=v1,v2,..."),
        ("=1,2", "expected NAME=START:STOP:STEP"),
        ("lambda_o=", "expected NAME=START:STOP:STEP"),
        ("lambda_o=a:b:c", "must be three numbers"),
        ("lambda_o=0:1:0", "STEP non-zero"),
        ("lambda_o=0:inf:1", "must be finite"),
        ("lambda_o=0:1:-0.5", "never goes from 0 towards 1"),
        ("lambda_o=0:1:0.0001", f"10001 values, more than {MAX_VALUES}"),
        ("lambda_o=1,,2", "is not a TOML value"),
        ("preset=paper", "is not a TOML value"),
        ("run.seed=1,2", "the seeds are the sweep's own: use --seed S --seeds K"),
    ],
)
def test_bad_params_are_refused_with_the_reason(text: str, message: str) -> None:
    with pytest.raises(SweepError, match=re.escape(message)):
        parse_param(text)


def test_the_grid_is_the_product_with_the_first_parameter_slowest() -> None:
    points = grid([Param("a", (1, 2)), Param("b", ("x", "y", "z"))])
    assert [(p["a"], p["b"]) for p in points] == [
        (1, "x"),
        (1, "y"),
        (1, "z"),
        (2, "x"),
        (2, "y"),
        (2, "z"),
    ]
    with pytest.raises(SweepError, match="names controller.lambda_o more than once"):
        grid([parse_param("lambda_o=1"), parse_param("controller.lambda_o=2")])
    with pytest.raises(SweepError, match=f"the grid has 1000000 points, more than {MAX_POINTS}"):
        grid([parse_param("lambda_o=1:1000:1"), parse_param("lambda_g=1:1000:1")])


def test_the_first_seed_is_the_scenario_s_unless_given(tiny: Path) -> None:
    source = ScenarioSource(case=None, path=str(tiny))
    points = grid([parse_param("lambda_o=-1,-2")])
    assert check_grid(source, points, None) == 7
    assert check_grid(source, points, 3) == 3
    with pytest.raises(SweepError, match=r"grid point controller\.lambda_o=-30: .*Euler step unstable"):
        check_grid(source, grid([parse_param("lambda_o=-1,-30")]), None)


# --- the command end to end ----------------------------------------------------------------------------


def test_sweep_writes_one_row_per_grid_point_and_seed(
    swept: tuple[Path, subprocess.CompletedProcess],
) -> None:
    out, result = swept
    assert result.returncode == 0, result.stderr
    assert f"sweep (runs): {6 * SEEDS}/{6 * SEEDS} (100 %)" in result.stderr
    rows = _rows(out / "sweep.csv")
    assert len(rows) == 2 * 3 * SEEDS
    assert list(rows[0]) == [
        "point",
        "controller.lambda_o",
        "controller.lambda_g",
        "seed",
        "converged",
        "collided",
        "robots_in_obstacles",
        "robot_contact_pairs",
        "min_clearance",
        "final_distance_max",
        "time_100",
    ]
    points = [(r["controller.lambda_o"], r["controller.lambda_g"]) for r in rows[::SEEDS]]
    assert points == [(o, g) for o in ("-1.5", "0.5") for g in ("0.1", "0.25", "0.4")]
    assert [int(r["seed"]) for r in rows] == [7, 8, 9, 10] * 6
    for r in rows:
        assert r["collided"] == str(int(int(r["robots_in_obstacles"]) > 0))
        assert (r["time_100"] != "") >= (r["converged"] == "1")  # converged at the end: it got there once
        assert (float(r["min_clearance"]) < 0) == (r["collided"] == "1")


def test_the_summary_rates_are_the_shares_of_the_point_s_seeds(
    swept: tuple[Path, subprocess.CompletedProcess],
) -> None:
    out, result = swept
    assert result.returncode == 0, result.stderr
    rows, summary = _rows(out / "sweep.csv"), _rows(out / "summary.csv")
    assert len(summary) == 6
    for point in summary:
        runs = [r for r in rows if r["point"] == point["point"]]
        assert int(point["runs"]) == len(runs) == SEEDS
        for rate, column in (("convergence_rate", "converged"), ("collision_rate", "collided")):
            assert 0.0 <= float(point[rate]) <= 1.0
            assert float(point[rate]) == np.mean([int(r[column]) for r in runs])
        assert float(point["min_clearance"]) == min(float(r["min_clearance"]) for r in runs)
    # The physics shows through: a positive lambda_o drives robots into the obstacle, a negative one never.
    by_gain = {p["controller.lambda_o"]: [] for p in summary}
    for p in summary:
        by_gain[p["controller.lambda_o"]].append(float(p["collision_rate"]))
    assert by_gain == {"-1.5": [0.0, 0.0, 0.0], "0.5": [1.0, 1.0, 1.0]}
    assert any(float(p["convergence_rate"]) > 0 for p in summary)


def test_the_heatmap_is_a_png(swept: tuple[Path, subprocess.CompletedProcess]) -> None:
    out, result = swept
    assert result.returncode == 0, result.stderr
    with Image.open(out / "heatmap.png") as image:
        assert image.format == "PNG" and image.size[0] > image.size[1] > 300


def test_same_arguments_give_the_same_csv_with_any_number_of_jobs(
    tiny: Path, swept: tuple[Path, subprocess.CompletedProcess], tmp_path: Path
) -> None:
    out, _ = swept
    again = _nsb("sweep", str(tiny), *GRID, "--seeds", str(SEEDS), "--jobs", "1", "--out", str(tmp_path))
    assert again.returncode == 0, again.stderr
    for name in ("sweep.csv", "summary.csv"):
        assert (tmp_path / name).read_bytes() == (out / name).read_bytes()


def test_a_refused_grid_point_stops_the_sweep_before_any_run(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = _nsb("sweep", str(tiny), "--param", "lambda_o=-1.5,-30", "--seeds", "2", "--out", str(out))
    assert result.returncode == 2
    assert "nsb-swarm sweep: grid point controller.lambda_o=-30: " in result.stderr
    assert "controller.lambda_o: Euler step unstable: |lambda_o| dt = 3 >= 2" in result.stderr
    assert "sweep (runs)" not in result.stderr and not out.exists()


def test_an_unknown_key_is_refused_on_the_command_line(tiny: Path, tmp_path: Path) -> None:
    result = _nsb("sweep", str(tiny), "--param", "lamda_o=1", "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert "controller.lamda_o: unknown key; did you mean 'controller.lambda_o'?" in result.stderr
    assert not (tmp_path / "out").exists()


def test_a_case_sweep_with_a_shortened_horizon(tmp_path: Path) -> None:
    args = ["--case", "c", "--param", "lambda_o=0.5", "--seeds", "2", "--set", "run.horizon=1", "--jobs", "1"]
    result = _nsb("sweep", *args, "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    rows = _rows(tmp_path / "sweep.csv")
    assert [(r["controller.lambda_o"], r["seed"]) for r in rows] == [("0.5", "0"), ("0.5", "1")]


# --- the heatmap ---------------------------------------------------------------------------------------


def _summary(params: list[Param]) -> list[dict]:
    rng = np.random.default_rng(2015)
    return [
        {**point, "convergence_rate": rng.uniform(), "collision_rate": rng.uniform()}
        for point in grid(params)
    ]


@pytest.mark.parametrize(
    "params",
    [
        [Param("controller.lambda_o", (-1.5, -0.5, 0.5))],
        [Param("controller.preset", ("paper", "safe"))],
        [Param("controller.lambda_o", (-1.5, 0.5)), Param("controller.preset", ("paper", "safe"))],
    ],
)
def test_heatmaps_of_one_and_two_parameters(tmp_path: Path, params: list[Param]) -> None:
    assert save_heatmap(params, _summary(params), tmp_path / "heatmap.png")
    with Image.open(tmp_path / "heatmap.png") as image:
        assert image.format == "PNG"


def test_no_heatmap_for_three_parameters(tmp_path: Path) -> None:
    params = [Param("a", (1, 2)), Param("b", (1, 2)), Param("c", (1, 2))]
    assert not save_heatmap(params, _summary(params), tmp_path / "heatmap.png")
    assert not (tmp_path / "heatmap.png").exists()
