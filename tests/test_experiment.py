"""The experiment runner: the nemesis's plan and its timing against a tick file, the runner's flags and
scenario, and real experiments on loopback (a crash of 30 % of a 9-robot swarm and its control run, a
kernel packet drop in a network namespace, a kernel fault the machine cannot apply, a stalled run)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from nsb_swarm.deploy.cli import main as cli_main
from nsb_swarm.deploy.experiment import (
    RunOptions,
    check_runs_of,
    plan_runs,
    run_one,
    scenario_argv,
    seeds_in,
    toml_value,
)
from nsb_swarm.deploy.nemesis import (
    CONT,
    CRASH_WORLD,
    DROP,
    HEAL,
    KILL,
    START,
    STOP,
    TERM,
    Nemesis,
    TickReading,
    local_ports,
    plan,
    read_tick_file,
    tcp_ports,
)
from nsb_swarm.deploy.netfaults import Capabilities, probe
from nsb_swarm.deploy.scenario_args import parse_setting
from nsb_swarm.deploy.schedule import (
    DownParams,
    FaultEvent,
    NetDropParams,
    NoParams,
    load_experiment,
    parse_experiment,
)
from nsb_swarm.protocol.faults import DropSpec, first_tick
from nsb_swarm.world.scenario import load_case

DT = 0.1


def event(fault: str, start: float, end: float | None = None, robots=(1,), params=None, world=False, entry=0):
    return FaultEvent(start, end, fault, tuple(robots), params or NoParams(), world, entry)


# --- the plan ----------------------------------------------------------------------------------------


def test_an_action_is_due_at_the_first_tick_at_or_after_its_time():
    assert first_tick(2.0, DT) == 20  # 2.0 / 0.1 is 20.000000000000004 in floating point
    assert first_tick(2.05, DT) == 21
    assert first_tick(0.0, DT) == 0


def test_every_runner_fault_becomes_its_actions_and_process_faults_only():
    events = [
        event("crash", 1.0, robots=(2, 5), entry=0),
        event("pause", 2.0, 3.0, entry=1),
        event("leave", 2.0, entry=2),
        event("restart", 4.0, 6.5, params=DownParams(2.5), entry=3),
        event("world_crash", 5.0, 8.0, robots=(), params=DownParams(3.0), world=True, entry=4),
        event("net_drop", 7.0, 9.0, robots=(), params=NetDropParams(0.1), world=True, entry=5),
        event("drop", 1.0, 2.0, params=DropSpec(p=0.5), entry=6),
        event("pause", 8.0, None, entry=7),
    ]
    actions = plan(events, DT)
    assert [(a.tick, a.verb, a.event.entry) for a in actions] == [
        (10, KILL, 0),
        (20, STOP, 1),
        (20, TERM, 2),
        (30, CONT, 1),
        (40, KILL, 3),
        (50, CRASH_WORLD, 4),
        (65, START, 3),
        (70, DROP, 5),
        (80, STOP, 7),
        (90, HEAL, 5),
        (None, CONT, 7),  # a pause with no end is continued when the run ends
    ]
    assert all(a.event is events[a.index] for a in actions)


def test_a_restart_with_no_downtime_is_killed_before_it_is_started():
    actions = plan([event("restart", 1.0, 1.0, params=DownParams(0.0))], DT)
    assert [a.verb for a in actions] == [KILL, START]


def test_overlapping_kernel_drops_are_refused():
    drops = [
        event("net_drop", 1.0, 5.0, params=NetDropParams(0.1), entry=0),
        event("net_drop", 4.0, 6.0, params=NetDropParams(0.2), entry=1),
    ]
    with pytest.raises(ValueError, match="net_drop entries 0 and 1 overlap"):
        plan(drops, DT)
    endless = [event("net_drop", 1.0, None, params=NetDropParams(0.1)), event("net_drop", 9.0, 10.0, entry=1)]
    with pytest.raises(ValueError, match="overlap"):
        plan(endless, DT)


def test_overlapping_pauses_of_one_robot_are_refused_and_of_two_robots_taken():
    pauses = [event("pause", 2.0, 7.0, robots=[1, 2], entry=0), event("pause", 3.0, 8.0, robots=[2], entry=1)]
    with pytest.raises(ValueError, match=r"pause entries 0 and 1 overlap: .* resume robot\(s\) \[2\]"):
        plan(pauses, DT)
    apart = [event("pause", 2.0, 7.0, robots=[1], entry=0), event("pause", 3.0, 8.0, robots=[2], entry=1)]
    after = [event("pause", 2.0, 3.0, robots=[1], entry=0), event("pause", 3.0, 8.0, robots=[1], entry=1)]
    assert plan(apart, DT) and plan(after, DT)


# --- the nemesis against a tick file -----------------------------------------------------------------


class FakeTarget:
    """Records what the nemesis asks; robot i's pid is 1000 + i."""

    def __init__(self, fail_on: str = "", exited: tuple[int, ...] = ()) -> None:
        self.calls: list[tuple] = []
        self.fail_on = fail_on
        self.exited = exited

    def signal_robots(self, robot_ids, sig):
        self.calls.append(("signal", tuple(robot_ids), sig))
        if self.fail_on == "signal":
            raise ProcessLookupError(3, "No such process")
        return {i: 1000 + i for i in robot_ids if i not in self.exited}

    def start_robot(self, robot_id):
        self.calls.append(("start", robot_id))
        return 2000 + robot_id

    def crash_world(self, down_s):
        self.calls.append(("crash_world", down_s))
        return {"restarted_pid": 3000}

    def drop(self, robot_ids, world, p):
        self.calls.append(("drop", tuple(robot_ids), world, p))
        return {"ports": [7447]}

    def heal(self):
        self.calls.append(("heal",))
        return {"packets_matched": 10, "packets_dropped": 1}


def write_tick(path, tick: int, wall: float) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"tick": tick, "t": tick * DT, "wall": wall}))
    os.replace(tmp, path)


def test_the_nemesis_follows_the_tick_file_and_acts_once_per_action(tmp_path):
    tick_file = tmp_path / "tick.json"
    events = [
        event("pause", 1.0, 2.0, robots=(3,)),
        event("restart", 1.5, 2.5, robots=(4, 6), params=DownParams(1.0), entry=1),
    ]
    target = FakeTarget()
    nemesis = Nemesis(plan(events, DT), target, clock=lambda: 123.0)
    assert read_tick_file(tick_file) is None and nemesis.poll(None) == []
    seen = []
    for tick in (0, 5, 9, 10, 10, 12, 16, 30):  # the runner may read the same tick twice, or skip ticks
        write_tick(tick_file, tick, 100.0 + tick)
        reading = read_tick_file(tick_file)
        assert reading == TickReading(tick, tick * DT, 100.0 + tick)
        seen += [(tick, r["fault"], r["verb"]) for r in nemesis.poll(reading)]
    assert seen == [
        (10, "pause", STOP),
        (16, "restart", KILL),
        (30, "pause", CONT),
        (30, "restart", START),
    ]
    assert target.calls == [
        ("signal", (3,), signal.SIGSTOP),
        ("signal", (4, 6), signal.SIGKILL),
        ("signal", (3,), signal.SIGCONT),
        ("start", 4),
        ("start", 6),
    ]
    kill = nemesis.applied[1]
    assert kill["scheduled_tick"] == 15 and kill["tick"] == 16 and kill["t"] == pytest.approx(1.6)
    assert kill["signal"] == "SIGKILL" and kill["pids"] == {"4": 1004, "6": 1006}
    assert kill["wall"] == 123.0 and kill["robot_ids"] == [4, 6] and kill["entry"] == 1
    assert nemesis.applied[3]["pids"] == {"4": 2004, "6": 2006}
    assert nemesis.pending == []


def test_world_and_kernel_actions_reach_the_target_and_failures_are_recorded():
    events = [
        event("world_crash", 1.0, 4.0, robots=(), params=DownParams(3.0), world=True),
        event("net_drop", 2.0, 3.0, robots=(1, 2), params=NetDropParams(0.25), entry=1),
    ]
    target = FakeTarget()
    nemesis = Nemesis(plan(events, DT), target)
    records = nemesis.poll(TickReading(40, 4.0, 0.0))
    assert [r["verb"] for r in records] == [CRASH_WORLD, DROP, HEAL]
    assert target.calls == [("crash_world", 3.0), ("drop", (1, 2), False, 0.25), ("heal",)]
    assert records[0]["restarted_pid"] == 3000 and records[2]["packets_dropped"] == 1
    failing = Nemesis(plan([event("crash", 0.0)], DT), FakeTarget(fail_on="signal"))
    (record,) = failing.poll(TickReading(0, 0.0, 0.0))
    assert record["error"].startswith("ProcessLookupError") and "pids" not in record


def test_a_signal_for_a_robot_that_has_exited_is_recorded_as_not_sent():
    nemesis = Nemesis(plan([event("pause", 0.0, 1.0, robots=(1, 2))], DT), FakeTarget(exited=(1,)))
    (stop,) = nemesis.poll(TickReading(0, 0.0, 0.0))
    assert stop["pids"] == {"2": 1002} and stop["error"] == "robot(s) [1] had already exited: not signalled"


def test_the_swarm_target_signals_only_processes_still_running():
    """A crashed robot's process may be an unreaped zombie, whose pid still takes signals silently: the
    runner recorded a pause of it as done and detected."""
    import multiprocessing
    from types import SimpleNamespace

    from nsb_swarm.deploy.experiment import SwarmTarget
    from nsb_swarm.deploy.launch import Child

    context = multiprocessing.get_context("fork")
    ended, running = (
        context.Process(target=os._exit, args=(0,)),
        context.Process(target=time.sleep, args=(30,)),
    )
    ended.start()
    running.start()
    try:
        os.waitid(os.P_PID, ended.pid, os.WEXITED | os.WNOWAIT)  # exited, not reaped: a zombie
        children = {f"robot {i}": Child(f"robot {i}", [], p) for i, p in ((1, ended), (2, running))}
        target = SwarmTarget.__new__(SwarmTarget)
        target.swarm = SimpleNamespace(children=children)
        assert target.signal_robots([1, 2], signal.SIGTERM) == {2: running.pid}
        running.join(timeout=10)
        assert running.exitcode == -signal.SIGTERM
    finally:
        for process in (ended, running):
            process.kill()
            process.join(timeout=10)


# --- ports of a process ------------------------------------------------------------------------------

TCP_TABLE = """\
  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode
   0: 0100007F:1D17 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 4242 1
   1: 0100007F:A1B2 0100007F:1D17 01 00000000:00000000 00:00000000 00000000     0        0 4343 1
   2: 0100007F:0050 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 9999 1
"""


def test_local_ports_are_read_for_the_inodes_asked_only():
    assert local_ports(TCP_TABLE, {4242, 4343}) == {0x1D17, 0xA1B2}
    assert local_ports(TCP_TABLE, set()) == set()


def test_tcp_ports_finds_a_listening_socket_of_this_process():
    with socket.create_server(("127.0.0.1", 0)) as server:
        port = server.getsockname()[1]
        assert port in tcp_ports(os.getpid())
    assert port not in tcp_ports(os.getpid())


# --- flags and scenario ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "value", [True, 3, -0.5, 1e-3, 120.0, "safe", [1.0, 2.0], [[1, 2], [3]], float("inf")]
)
def test_toml_values_read_back_as_written(value):
    assert parse_setting(f"key={toml_value(value)}") == ("key", value)


def test_toml_value_refuses_a_table():
    with pytest.raises(TypeError):
        toml_value({"a": 1})


EXPERIMENT = """\
seed = 3

[experiment]
name = "small-crash"
scenario = "case:a"
overrides = {{ "robots.count" = 9, "run.horizon" = {horizon} }}
stack = "{stack}"
seeds = 2

[expect]
safety = true
liveliness = true
data = true

[[fault]]
at = {at}
fault = "crash"
targets = "30%"
"""


def experiment_text(horizon: float = 20.0, at: float = 3.0, stack: str = "paper") -> str:
    return EXPERIMENT.format(horizon=horizon, at=at, stack=stack)


def test_the_world_is_given_the_experiments_scenario_for_each_seed(tmp_path):
    from nsb_swarm.deploy.cmd_swarm import add_parsers
    from nsb_swarm.deploy.scenario_args import scenario_from_args

    experiment = parse_experiment(experiment_text(stack="safe"), "x.toml")
    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers(dest="command"))
    for seed in (0, 5):
        argv = ["world", *scenario_argv(experiment, seed), "--run", "r"]
        got = scenario_from_args(parser.parse_args(argv))
        assert got == experiment.load_scenario(seed)
    assert load_case("a", 5) != experiment.load_scenario(5)


def test_every_seed_has_a_faulty_and_a_control_run_with_the_same_targets(tmp_path):
    experiment = parse_experiment(experiment_text(), "x.toml")
    specs = plan_runs(experiment, tmp_path, (0, 1))
    assert [(s.seed, s.kind) for s in specs] == [(0, "faulty"), (0, "control"), (1, "faulty"), (1, "control")]
    assert specs[0].out == tmp_path / "seed-0" / "faulty" and specs[3].out == tmp_path / "seed-1" / "control"
    assert specs[0].events == specs[2].events and len(specs[0].events[0].robot_ids) == 3
    assert specs[1].events == () and not any(s.kernel for s in specs)
    assert np.isclose(specs[0].dt, 0.1) and specs[0].n_robots == 9


# --- real experiments on loopback --------------------------------------------------------------------

FAST = {"robots.count": 9, "controller.lambda_g": 0.2}
"""Case (a) with 9 robots and four times the paper's goal gain: the swarm converges within about 25 s."""


ALL_EXPECTED = "safety = true\nliveliness = true\ndata = true\n"


def write_experiment(
    folder, name: str, faults: str, horizon: float = 30.0, expect: str = ALL_EXPECTED
) -> str:
    """An experiment file on the FAST scenario, one seed, with these [expect] lines and fault entries."""
    overrides = ", ".join(f'"{k}" = {toml_value(v)}' for k, v in {**FAST, "run.horizon": horizon}.items())
    head = f'seed = 3\n\n[experiment]\nname = "{name}"\nscenario = "case:a"\noverrides = {{ {overrides} }}\n'
    path = folder / f"{name}.toml"
    path.write_text(f"{head}seeds = 1\n\n[expect]\n{expect}\n{textwrap.dedent(faults)}")
    return str(path)


def run_cli(path: str, out, *flags: str, timeout_s: float = 150.0) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "nsb_swarm.deploy.cli", "experiment", path, "--out", str(out), *flags]
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s)


def applied(report: dict, seed: int = 0) -> list[dict]:
    return report["seeds"][seed]["faults"]["runner"]


def on_first_sight(record: dict, out: Path, seed: int = 0) -> bool:
    """Whether the runner took ``record``'s action at the first tick it saw at or after the scheduled one.

    The runner reads the world's tick file every few milliseconds; how many ticks go by between two of its
    readings depends on how much of the machine it gets and how fast the swarm ticks, not on the runner,
    so the count of ticks late is not a property to assert."""
    clock = json.loads((out / f"seed-{seed}" / "faulty" / "runner.json").read_text())["clock"]
    seen = next(tick for tick, _, _ in clock if tick >= record["scheduled_tick"])
    return record["tick"] == seen


@pytest.mark.network
@pytest.mark.timeout(180)
def test_a_crash_of_30_percent_is_applied_on_time_detected_at_once_and_the_survivors_converge(tmp_path):
    path = write_experiment(tmp_path, "crash", '[[fault]]\nat = 3.0\nfault = "crash"\ntargets = "30%"\n')
    done = run_cli(path, tmp_path / "out")
    assert done.returncode == 0, done.stderr
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["status"] == "completed"
    (crash,) = applied(report)
    assert crash["fault"] == "crash" and crash["signal"] == "SIGKILL" and len(crash["robot_ids"]) == 3
    assert crash["scheduled_tick"] == 30 and on_first_sight(crash, tmp_path / "out"), crash
    (detected,) = report["seeds"][0]["detection"]
    assert [r["robot"] for r in detected["robots"]] == crash["robot_ids"]
    for robot in detected["robots"]:
        assert 0 <= robot["world_s"] < 1.0, robot
        assert robot["peers_tick"] is not None and robot["peers_ticks"] <= 3, robot
    verdicts = report["seeds"][0]["invariants"]
    survivors = sorted(set(range(9)) - set(crash["robot_ids"]))
    assert verdicts["liveness"]["survivors"] == survivors and verdicts["liveness"]["verdict"] == "pass"
    assert verdicts["safety"]["verdict"] == "pass" and verdicts["data"]["verdict"] == "pass"
    assert verdicts["data"]["ticks_in_recording"] == 300
    assert report["seeds"][0]["recovery"]["recovery_s"] is not None
    # The control run: same scenario, no fault anywhere.
    control = tmp_path / "out" / "seed-0" / "control"
    assert not (control / "faults.json").exists()
    assert json.loads((control / "runner.json").read_text())["nemesis"] == {"applied": [], "pending": []}
    assert report["seeds"][0]["faults"]["control_world"] == []
    with np.load(control / "trajectory.npz") as got:
        assert got["extra_live"].all()
    assert report["seeds"][0]["control_invariants"]["liveness"]["survivors"] == list(range(9))
    # Provenance and the aggregate agree with the runs.
    prov = report["provenance"]
    assert prov["experiment"]["text"] == Path(path).read_text() and prov["seeds"] == [0]
    assert prov["scenario"]["robots"]["count"] == 9 and prov["schedule"]["events"][0]["fault"] == "crash"
    assert prov["versions"]["nsb-swarm"] and prov["machine"]["cpus"] >= 1 and "git" in prov
    total = report["aggregate"]
    assert total["seeds"] == 1 and total["runs_completed"] == {"faulty": 1, "control": 1}
    assert total["invariants"]["liveness"]["passed"] == 1 and total["all_expected_hold"]
    assert total["detection"]["leave_world_s"]["n"] == 3 and total["detection"]["leave_world_s"]["max"] < 1.0
    assert "liveness" in done.stdout and "every required invariant held: yes" in done.stdout
    assert (tmp_path / "out" / "seed-0" / "faulty" / "processes.log").exists()
    # The report is rebuilt from the run directories alone, to the same verdicts and numbers.
    assert cli_main(["experiment", path, "--out", str(tmp_path / "out"), "--report-only"]) == 0
    rebuilt = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rebuilt["seeds"] == report["seeds"] and rebuilt["aggregate"] == report["aggregate"]
    made_by = {key: report["provenance"][key] for key in ("git", "versions", "machine")}
    assert rebuilt["settings"] == {**report["settings"], "report_only": True, "runs_made_by": made_by}
    assert imread(tmp_path / "out" / "report.png").ndim == 3
    # Not from seeds that never ran, nor from the runs of another schedule: refused, the report kept.
    kept = (tmp_path / "out" / "report.json").read_bytes()
    out = str(tmp_path / "out")
    assert cli_main(["experiment", path, "--out", out, "--report-only", "--seeds", "2"]) == 2
    other = write_experiment(tmp_path, "other", '[[fault]]\nat = 5.0\nfault = "crash"\ntargets = "30%"\n')
    assert cli_main(["experiment", other, "--out", out, "--report-only"]) == 2
    # Nor with the scenario changed since (same schedule, another gain): its provenance would be wrong.
    changed = tmp_path / "changed.toml"
    changed.write_text(
        Path(path).read_text().replace("overrides = { ", 'overrides = { "controller.lambda_g" = 0.1, ')
    )
    assert cli_main(["experiment", str(changed), "--out", out, "--report-only"]) == 2
    assert (tmp_path / "out" / "report.json").read_bytes() == kept


@pytest.mark.network
@pytest.mark.timeout(180)
def test_restart_pause_and_world_crash_are_applied_and_the_swarm_takes_them(tmp_path):
    faults = """\
        [[fault]]
        at = 2.0
        duration = 3.0
        fault = "pause"
        targets = [1]

        [[fault]]
        at = 4.0
        fault = "restart"
        targets = [2]
        params = { down_s = 1.0 }

        [[fault]]
        at = 15.0
        fault = "world_crash"
        params = { down_s = 1.0 }
        """
    path = write_experiment(tmp_path, "restarts", faults, horizon=40.0)  # slack for the robots held back
    done = run_cli(path, tmp_path / "out", "--lease", "1.0")
    assert done.returncode == 0, done.stderr
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    records = {(r["fault"], r["verb"]): r for r in applied(report)}
    assert set(records) == {
        ("pause", "stop"),
        ("pause", "cont"),
        ("restart", "kill"),
        ("restart", "start"),
        ("world_crash", "crash_world"),
    }
    for record in records.values():
        assert "error" not in record and on_first_sight(record, tmp_path / "out"), record
    world = records[("world_crash", "crash_world")]
    assert (
        world["restarted_wall"] - world["killed_wall"] >= 1.0
        and world["restarted_pid"] != world["pids"]["world"]
    )
    found = {d["what"] + " " + d["fault"]: d for d in report["seeds"][0]["detection"]}
    paused = found["leave pause"]["robots"][0]
    assert 0.5 < paused["world_s"] < 2.5, paused  # a stopped robot is noticed when its lease expires
    assert found["leave restart"]["robots"][0]["world_s"] < 1.0
    assert found["rejoin restart"]["robots"][0]["world_s"] is not None
    assert found["world restart world_crash"]["resumed_tick"] is not None
    verdicts = report["seeds"][0]["invariants"]
    assert verdicts["data"]["verdict"] == "pass", verdicts["data"]  # every tick, across the world's restart
    assert verdicts["liveness"]["verdict"] == "pass", verdicts["liveness"]
    assert 2 in verdicts["liveness"]["survivors"]  # the restarted robot rejoined and converged
    faulty = tmp_path / "out" / "seed-0" / "faulty"
    assert (faulty / "run.1.mcap").exists()  # the crashed world's recording, kept


EXPERIMENT_DROP = """\
    [[fault]]
    at = 1.0
    duration = 2.0
    fault = "net_drop"
    targets = "world"
    params = { p = 0.05 }
    """


def namespaces() -> list[str]:
    return subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()


@pytest.mark.network
@pytest.mark.timeout(120)
def test_a_kernel_drop_runs_in_a_namespace_and_drops_or_the_experiment_says_why_not(tmp_path):
    path = write_experiment(tmp_path, "drop", EXPERIMENT_DROP, horizon=6.0, expect="data = true\n")
    caps = probe()
    done = run_cli(path, tmp_path / "out", "--jobs", "2")
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    if not caps.drop_available:
        assert done.returncode == 4 and report["status"] == "not_run", done.stderr
        assert report["reason"].endswith(caps.reason) and not (tmp_path / "out" / "seed-0").exists()
        return
    assert done.returncode == 0, done.stderr
    drop, heal = applied(report)
    assert (drop["verb"], heal["verb"]) == ("drop", "heal") and drop["p"] == 0.05 and drop["ports"]
    assert (drop["scheduled_tick"], heal["scheduled_tick"]) == (10, 30)
    assert on_first_sight(drop, tmp_path / "out") and on_first_sight(heal, tmp_path / "out"), (drop, heal)
    assert heal["packets_matched"] > 0 and heal["packets_dropped"] > 0
    runner = json.loads((tmp_path / "out" / "seed-0" / "faulty" / "runner.json").read_text())
    assert runner["namespace"].startswith("nsb-") and runner["namespace"] not in namespaces()
    control = json.loads((tmp_path / "out" / "seed-0" / "control" / "runner.json").read_text())
    assert control["namespace"] is None and control["status"] == "completed"
    assert report["seeds"][0]["invariants"]["data"]["verdict"] == "pass"


def test_a_kernel_fault_this_machine_cannot_apply_stops_before_anything_runs(tmp_path, monkeypatch, capsys):
    path = write_experiment(tmp_path, "drop", EXPERIMENT_DROP, horizon=6.0)
    reason = "not root (effective uid 1000): namespaces and nftables need CAP_NET_ADMIN"
    missing = Capabilities(
        root=False,
        ip=True,
        netns=False,
        nft=False,
        netem=False,
        reasons={"root": reason, "netns": "-", "nft": "-"},
    )
    monkeypatch.setattr("nsb_swarm.deploy.netfaults.probe", lambda: missing)
    assert cli_main(["experiment", path, "--out", str(tmp_path / "out")]) == 4
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["status"] == "not_run"
    assert report["reason"] == f"kernel fault net_drop cannot be applied on this machine: {reason}"
    assert report["provenance"]["experiment"]["name"] == "drop" and report["seeds"] == []
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["report.json"]
    assert (
        f"NOT RUN: kernel fault net_drop cannot be applied on this machine: {reason}"
        in capsys.readouterr().out
    )


@pytest.mark.network
@pytest.mark.timeout(60)
@pytest.mark.parametrize("hang", ["stalled", "timeout"])
def test_a_hung_run_is_stopped_and_reported_and_leaves_nothing_behind(tmp_path, hang):
    experiment = parse_experiment(experiment_text(horizon=600.0), "x.toml")
    spec = plan_runs(experiment, tmp_path, (0,))[1]
    if hang == "stalled":  # one robot is never started: the world waits for it and never ticks
        options = RunOptions(join_timeout_s=60.0, stall_s=2.0)
        spec = dataclasses.replace(spec, n_robots=spec.n_robots - 1, options=options)
    else:
        spec = dataclasses.replace(spec, options=RunOptions(timeout_s=3.0))
    lines = []
    started = time.monotonic()
    record = run_one(spec, lines.append)
    assert time.monotonic() - started < 30
    assert record["status"] == hang and record["reason"]
    assert json.loads((spec.out / "runner.json").read_text())["status"] == hang
    assert lines[-1].startswith(f"seed 0 control: {hang} in")
    assert all(code is not None for code in record["exit_codes"].values())
    assert record["world_exit_code"] == record["exit_codes"]["world"]  # the stopped world's, not null


def test_a_report_rebuilt_alone_covers_the_seeds_whose_runs_are_there(tmp_path):
    """--report-only without --seeds: the seeds of the run directories in DIR, not the file's."""
    for name in ("seed-0", "seed-2", "seed-10", "seed-x", "notes"):
        (tmp_path / name).mkdir()
    (tmp_path / "seed-3").write_text("a file, not a run directory")
    assert seeds_in(tmp_path) == (0, 2, 10)
    with pytest.raises(ValueError, match="no seed-<s> run directories"):
        seeds_in(tmp_path / "notes")


def test_a_report_is_not_rebuilt_from_seeds_that_never_ran(tmp_path):
    path = write_experiment(tmp_path, "crash", '[[fault]]\nat = 3.0\nfault = "crash"\ntargets = [1]\n')
    (tmp_path / "out" / "seed-0").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"no runs of seed\(s\) \[1, 2\] in .* \(seeds there: 0\)"):
        check_runs_of(load_experiment(path), tmp_path / "out", (0, 1, 2))


def test_the_summary_says_when_a_fault_was_never_applied():
    from nsb_swarm.deploy.cmd_experiment import summary

    pending = [{"fault": "crash", "verb": "kill", "scheduled_t": 29.95, "scheduled_tick": 300}]
    report = {
        "provenance": {"experiment": {"name": "late"}},
        "status": "completed",
        "aggregate": {
            "seeds": 2,
            "runs_completed": {"faulty": 2, "control": 2},
            "invariants": {},
            "detection": {},
            "recovery": {"recovered": 2, "recovery_s": {"n": 0}},
            "all_expected_hold": True,
        },
        "seeds": [{"faults": {"not_applied": pending}}, {"faults": {"not_applied": []}}],
    }
    assert "faults never applied: 1, in 1/2 seed(s)" in summary(report, "out", 1.0)
    report["seeds"][0]["faults"]["not_applied"] = []
    assert "never applied" not in summary(report, "out", 1.0)


@pytest.mark.network
@pytest.mark.timeout(120)
def test_a_pause_with_no_end_is_continued_as_the_world_ends_so_the_robot_exits_at_once(tmp_path):
    """It used to be continued only after the robots' 10 s to exit on their own, which it could not use:
    every such run lasted 10 s longer than its world."""
    faults = '[[fault]]\nat = 1.0\nfault = "pause"\ntargets = [1]\n'
    path = write_experiment(tmp_path, "open-pause", faults, horizon=3.0, expect="")
    done = run_cli(path, tmp_path / "out", "--lease", "1.0")
    assert done.returncode == 0, done.stderr
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    faulty = report["seeds"][0]["runs"]["faulty"]
    world = json.loads((tmp_path / "out" / "seed-0" / "faulty" / "world.json").read_text())
    assert faulty["status"] == "completed" and faulty["wall_s"] - world["wall_s"] < 6.0, (faulty, world)
    (cont,) = [r for r in applied(report) if r["verb"] == "cont"]
    assert cont["at_end"] and "error" not in cont, cont
