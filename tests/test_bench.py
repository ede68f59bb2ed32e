"""The benchmarks run end to end and write their figures (they are measured, never asserted on)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _bench(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "nsb_swarm.deploy.cli", "bench", *args], check=True, timeout=170)


@pytest.mark.timeout(180)
def test_bench_controller_writes_its_figures(tmp_path):
    out = tmp_path / "controller.json"
    _bench(
        "controller",
        "--sizes",
        "5",
        "12",
        "--batch-seconds",
        "0.2",
        "--loop-seconds",
        "0.2",
        "--out",
        str(out),
    )
    data = json.loads(out.read_text())
    assert data["machine"]["cores"] >= 1
    assert [r["robots"] for r in data["results"]] == [5, 12]
    assert all(r["identical"] for r in data["results"])


@pytest.mark.network
@pytest.mark.timeout(180)
def test_bench_swarm_writes_its_figures(tmp_path):
    out = tmp_path / "swarm.json"
    _bench("swarm", "--robots", "3", "--ticks", "30", "--warmup", "5", "--out", str(out))
    row = json.loads(out.read_text())["sizes"]["3"]
    for run in ("raw", "swarm", "compact", "raw_after"):
        assert row[run]["ticks_per_s"] > 0
        assert row[run]["agents"]["rss_mb_mean"] > 0
    assert row["swarm"]["deadline_misses"] == 0
    assert row["swarm"]["messages_per_tick"]["poses_heard"] == pytest.approx(3 * 2, abs=0.5)
    baseline = (row["raw"]["ticks_per_s"] + row["raw_after"]["ticks_per_s"]) / 2  # before and after
    assert row["raw_ticks_per_s"] == pytest.approx(baseline)
    assert row["ratio"] == pytest.approx(row["swarm"]["ticks_per_s"] / baseline) and row["topology"] == "peer"


@pytest.mark.network
@pytest.mark.timeout(180)
def test_bench_swarm_runs_baseline_and_swarm_through_a_router(tmp_path):
    out = tmp_path / "swarm.json"
    _bench(
        "swarm",
        "--robots",
        "3",
        "--ticks",
        "20",
        "--warmup",
        "5",
        "--topology",
        "router",
        "--no-compact",
        "--out",
        str(out),
    )
    row = json.loads(out.read_text())["sizes"]["3"]
    assert row["topology"] == "router"
    assert row["raw"]["ticks_per_s"] > 0 and row["swarm"]["ticks_per_s"] > 0
    assert row["swarm"]["deadline_misses"] == 0


@pytest.mark.network
@pytest.mark.timeout(180)
def test_a_run_that_cannot_be_measured_is_reported_and_the_others_still_are(tmp_path, monkeypatch):
    import argparse

    from nsb_swarm.deploy import bench_swarm

    def no_mesh(*args):
        raise RuntimeError("raw baseline: 1 of 3 robots had heard every other robot within 60 s")

    monkeypatch.setattr(bench_swarm, "bench_raw", no_mesh)
    parser = argparse.ArgumentParser()
    bench_swarm.add_arguments(parser)
    out = tmp_path / "swarm.json"
    args = parser.parse_args(
        ["--robots", "3", "--ticks", "20", "--warmup", "5", "--no-compact", "--out", str(out)]
    )
    assert bench_swarm.run(args) == 0
    row = json.loads(out.read_text())["sizes"]["3"]
    assert row["raw"]["error"].startswith("RuntimeError: raw baseline: 1 of 3 robots")
    assert row["swarm"]["ticks_per_s"] > 0 and "ratio" not in row
