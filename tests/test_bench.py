"""The benchmarks run end to end and write their figures (they are measured, never asserted on)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

ONE_SHORT_ROUND = ["--robots", "3", "--ticks", "20", "--warmup", "5", "--no-compact", "--rounds", "1"]
"""bench swarm flags for one round of a 3-robot baseline and swarm, 20 ticks each."""


def _bench(*args: str) -> str:
    """Run ``nsb-swarm bench ARGS``; its output."""
    command = [sys.executable, "-m", "nsb_swarm.deploy.cli", "bench", *args]
    return subprocess.run(command, check=True, timeout=170, capture_output=True, text=True).stdout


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


def _not_json(constant: str):
    raise ValueError(f"{constant} is not JSON")


@pytest.mark.network
@pytest.mark.timeout(180)
def test_bench_swarm_writes_its_figures(tmp_path):
    out = tmp_path / "swarm.json"
    printed = _bench(
        "swarm", "--robots", "3", "--ticks", "30", "--warmup", "5", "--rounds", "2", "--out", str(out)
    )
    figures, notes = [], []
    for line in printed.splitlines():
        (notes if line.startswith("N=   3  n/a*: not sampled") else figures).append(line)
    assert bool(notes) == any("n/a*" in line for line in figures), (
        printed
    )  # a figure not sampled is explained
    row = json.loads(out.read_text(), parse_constant=_not_json)["sizes"]["3"]  # strict JSON: no NaN
    assert [len(row[run]) for run in ("raw", "swarm", "compact")] == [3, 2, 2]  # baseline around each round
    for run in (*row["raw"], *row["swarm"], *row["compact"]):
        assert run["ticks_per_s"] > 0
        assert run["agents"]["rss_mb_mean"] > 0
    assert all(run["deadline_misses"] == 0 for run in row["swarm"])
    assert row["swarm"][0]["messages_per_tick"]["poses_heard"] == pytest.approx(3 * 2, abs=0.5)
    raw = [run["ticks_per_s"] for run in row["raw"]]
    for name, ratio in (("swarm", "ratio"), ("compact", "compact_ratio")):
        # each round against the baseline runs just before and after it; the size's figure their median
        ratios = [run["ticks_per_s"] / ((raw[k] + raw[k + 1]) / 2) for k, run in enumerate(row[name])]
        assert row[f"{ratio}s"] == pytest.approx(ratios)
        assert row[ratio] == pytest.approx(float(np.median(ratios)))
    assert row["raw_ticks_per_s"] == pytest.approx(float(np.median(raw))) and row["topology"] == "peer"


@pytest.mark.network
@pytest.mark.timeout(180)
def test_bench_swarm_runs_baseline_and_swarm_through_a_router(tmp_path):
    out = tmp_path / "swarm.json"
    # the swarm long enough (~1.5 s) for several CPU samples after the warm-up: its steady CPU per tick
    _bench("swarm", *ONE_SHORT_ROUND, "--ticks", "400", "--topology", "router", "--out", str(out))
    row = json.loads(out.read_text())["sizes"]["3"]
    assert row["topology"] == "router"
    assert row["raw"][0]["ticks_per_s"] > 0 and row["swarm"][0]["ticks_per_s"] > 0
    assert row["swarm"][0]["deadline_misses"] == 0
    swarm = row["swarm"][0]
    agents = swarm["agents"]  # steady: without start-up, so not above the whole run's (noise aside)
    assert 0 < agents["cpu_ms_per_tick_steady_mean"] < 1.5 * agents["cpu_ms_per_tick_mean"]
    assert 0 < swarm["world_cpu_ms_per_tick_steady"] < 1e3
    assert 0 < swarm["router_cpu_ms_per_tick_steady"] < 1e3


def _by_group(times: dict[tuple[str, int], float]) -> dict[str, float]:
    groups: dict[str, float] = {}
    for (group, _), cpu in times.items():
        groups[group] = groups.get(group, 0.0) + cpu
    return groups


def test_a_thread_started_within_the_window_counts_from_zero_and_one_that_ended_is_left_out():
    from nsb_swarm.deploy.bench_swarm import steady_cpu

    series = [
        (0.0, {("robot 0", "main", 1): 1.0, ("robot 0", "callbacks", 7): 0.5}),
        (1.0, {("robot 0", "main", 1): 1.1, ("robot 0", "callbacks", 8): 0.02}),  # 7 ended, 8 started
    ]
    got = steady_cpu(series, 0.0, 1.0, rate=10.0, started_within=True)
    # summed by group before, 7's 0.5 s gone from the second sample made the callbacks' figure negative
    assert got == pytest.approx({("robot 0", "main", 1): 0.1 / 10 * 1e3, ("robot 0", "callbacks", 8): 2.0})
    assert ("robot 0", "callbacks", 8) not in steady_cpu(series, 0.0, 1.0, rate=10.0)


def test_steady_cpu_is_taken_between_the_samples_inside_the_window():
    from nsb_swarm.deploy.bench_swarm import steady_cpu

    series = [
        (0.0, {"world": 0.0, "robot 0": 0.0}),
        (1.0, {"world": 0.5, "robot 0": 2.0}),  # start-up: a lot of CPU, no ticks yet
        (2.0, {"world": 0.6, "robot 0": 2.1}),
        (3.0, {"world": 0.7, "robot 0": 2.2, "robot 1": 0.1}),  # robot 1 first sampled here
        (4.0, {"world": 0.8, "robot 0": 2.3, "robot 1": 0.2}),
    ]
    got = steady_cpu(series, 1.5, 4.0, rate=10.0)  # samples at 2, 3, 4 s: 20 ticks
    assert got == pytest.approx({"world": 0.2 / 20 * 1e3, "robot 0": 0.2 / 20 * 1e3})
    assert steady_cpu(series, 3.5, 4.0, rate=10.0) == {}  # one sample: no interval to measure
    assert steady_cpu(series, 0.0, 4.0, rate=0.0) == {}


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
    args = parser.parse_args([*ONE_SHORT_ROUND, "--out", str(out)])
    assert bench_swarm.run(args) == 0
    row = json.loads(out.read_text())["sizes"]["3"]
    assert all(run["error"].startswith("RuntimeError: raw baseline: 1 of 3 robots") for run in row["raw"])
    assert row["swarm"][0]["ticks_per_s"] > 0 and row["ratios"] == [None] and "ratio" not in row


@pytest.mark.timeout(120)
def test_a_launch_that_fails_is_reported_with_its_error_and_leaves_nothing_behind(tmp_path):
    from nsb_swarm.deploy.bench_swarm import _launched

    argv = [sys.executable, "-m", "nsb_swarm.deploy.cli", "launch", "--case", "a", "--set", "robots.count=0"]
    failed = pytest.raises(RuntimeError, match=r"launch exited with code 2: .*robots\.count")
    with failed, _launched([*argv, "--out", str(tmp_path), "--quiet"], tmp_path):
        pytest.fail("a launch that failed must not be measured")
    assert not (tmp_path / "launch.json").exists()


def test_a_robot_process_cpu_is_split_by_thread_group():
    """The main thread, Python threads (named like the process) and threads with names of their own
    (as Zenoh's rx-0, tx-0 ...) are told apart; each spins here for a known share of CPU."""
    import threading
    import time
    from pathlib import Path

    import psutil

    from nsb_swarm.deploy.bench_swarm import thread_times

    spun = threading.Barrier(3)
    release = threading.Event()

    def spin(seconds: float) -> None:
        end = time.thread_time() + seconds
        while time.thread_time() < end:
            pass

    def worker(seconds: float, name: str | None) -> None:
        if name is not None:  # what a native thread that names itself looks like
            Path(f"/proc/self/task/{threading.get_native_id()}/comm").write_text(name)
        spin(seconds)
        spun.wait()
        release.wait(10.0)  # alive while sampled: a thread that has ended is no longer listed

    before = _by_group(thread_times(psutil.Process()))
    workers = [threading.Thread(target=worker, args=args) for args in ((0.2, None), (0.4, "rx-0"))]
    for thread in workers:
        thread.start()
    spin(0.3)
    spun.wait(10.0)
    after = _by_group(thread_times(psutil.Process()))
    release.set()
    for thread in workers:
        thread.join()
    used = {group: after[group] - before.get(group, 0.0) for group in after}
    assert used["main"] == pytest.approx(0.3, abs=0.05)  # threads new since ``before`` count from zero
    assert used["callbacks"] == pytest.approx(0.2, abs=0.05)
    assert used["zenoh"] == pytest.approx(0.4, abs=0.05)


def test_without_thread_names_every_other_thread_counts_as_zenoh(monkeypatch):
    import psutil

    from nsb_swarm.deploy import bench_swarm

    monkeypatch.setattr(bench_swarm, "_thread_name", lambda pid, tid: None)  # no /proc here
    groups = _by_group(bench_swarm.thread_times(psutil.Process()))
    assert groups["main"] > 0 and "callbacks" not in groups


@pytest.mark.timeout(60)
def test_a_baseline_world_that_fails_says_why_instead_of_exiting_0_with_nothing():
    import multiprocessing
    import socket

    from nsb_swarm.deploy.bench_swarm import _raw_world, message_sizes

    context = multiprocessing.get_context("fork")
    results = context.Queue()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        world = context.Process(
            target=_raw_world, args=(endpoint, "peer", 1.0, "taken", 3, 5, message_sizes(3), results)
        )
        world.start()
        world.join(timeout=30)
    assert world.exitcode == 1
    assert results.get(timeout=5)["error"].startswith("its world failed: "), "no reason given"
