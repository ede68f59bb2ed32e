"""Flags and files the swarm commands cannot use: each is refused with exit code 2 and a line saying
what is wrong, never a traceback, and nothing is left running."""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
from netutil import child_process, endpoint, expect_line, free_port, unique_run_id

from nsb_swarm.deploy.cmd_swarm import launch_manifest
from nsb_swarm.deploy.processes import world_summary

CLI = [sys.executable, "-m", "nsb_swarm.deploy.cli"]
SMALL = ["--case", "a", "--set", "robots.count=3", "--set", "run.horizon=1"]
LOOPBACK = "tcp/127.0.0.1:0"


def _nsb(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=60)


def _refused(result: subprocess.CompletedProcess, says: str) -> None:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    assert says in result.stderr, result.stderr
    assert ".rs:" not in result.stderr  # no Rust source locations from Zenoh's messages


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["launch", *SMALL, "--lease", "-1"], "argument --lease: must be a finite number above 0"),
        (["launch", *SMALL, "--realtime-factor", "0"], "argument --realtime-factor: must be a finite"),
        (["launch", *SMALL, "--deadline", "-5"], "argument --deadline: must be a finite number above 0"),
        (["launch", *SMALL, "--run", "a/b"], "argument --run: a key chunk 'a/b' contains forbidden"),
        (["launch", *SMALL, "--run", ""], "argument --run: a key chunk must be a non-empty string"),
        (["launch", *SMALL, "--out", "unused", "--faults", "nothing.json"], "nothing.json: file: cannot"),
        (["experiment", "x.toml", "--out", "x", "--stall", "-1"], "argument --stall: must be a finite"),
        (["agent", "--id", "-1", "--run", "r"], "argument --id: must be at least 0"),
        (["world", *SMALL, "--run", "r", "--cfg", "foo"], "expected KEY:VALUE (VALUE in JSON5), got 'foo'"),
        (["world", *SMALL, "--run", "r", "--connect", "foo"], "connect endpoint: Endpoints must be of the"),
        (["world", *SMALL, "--run", "r", "--cfg", "a/b:1"], "override a/b:1: unknown key"),
        (["world", *SMALL, "--run", "r", "--cfg", "mode:peer"], "not a JSON5 value at line 1, column 1"),
        # An unclosed array: Zenoh's message quotes the value; it once ended in a codec error.
        (
            ["world", *SMALL, "--run", "r", "--cfg", 'connect/endpoints:["tcp/a:1"'],
            "not valid JSON5 at line 1",
        ),
        (["agent", "--id", "0", "--run", "r", "--config", "no.json5"], "config file no.json5: No such file"),
        (["router", "--listen", "tcp/127.0.0.1:notaport"], "endpoint tcp/127.0.0.1:notaport: expected"),
        (["agent", "--id", "0", "--run", "r", "--connect", "tcp/127.0.0.1"], "expected tcp/HOST:PORT"),
        (["agent", "--id", "0", "--run", "r", "-e", "tcp/127.0.0.1:0"], "port 0 is not one to connect to"),
        (
            ["agent", "--id", "0", "--run", "r", "--mode", "client", "-e", "tpc/127.0.0.1:7447"],
            "connect endpoint tpc/127.0.0.1:7447: 'tpc' is not a Zenoh protocol (tcp, udp,",
        ),
        (["world", *SMALL, "--run", "r", "--listen", "tpc/127.0.0.1:0"], "'tpc' is not a Zenoh protocol"),
        (["bench", "controller", "--sizes", "0"], "argument --sizes: must be at least 1, got 0"),
        (["bench", "swarm", "--robots", "3", "--ticks", "5"], "--ticks must be more than --warmup + 1 (11)"),
        (["launch", *SMALL, "--out", "unused", "--live", "99999"], "argument --live: must be at most 65535"),
        (["world", *SMALL, "--run", "r", "--live", "70000"], "argument --live: must be at most 65535"),
        (["bench", "controller", "--obstacles", "-1"], "argument --obstacles: must be at least 0"),
        (["animate", "no-such-run", "--out", "x.mp4"], "--out x.mp4: the animation is written as a GIF"),
    ],
    ids=lambda value: value if isinstance(value, str) else " ".join(value[:1] + value[-2:]),
)
def test_an_unusable_flag_is_refused_in_one_line(argv, says):
    _refused(_nsb(*argv), says)


def test_launch_checks_its_faults_file_and_out_before_starting_anything(tmp_path):
    faults = tmp_path / "faults.json"
    event = {"start_s": 1.0, "end_s": 2.0, "fault": "drop", "robot_ids": [99], "params": {"p": 0.5}}
    event |= {"world": False, "entry": 0}
    faults.write_text(json.dumps({"seed": 0, "events": [event]}))
    result = _nsb("launch", *SMALL, "--out", str(tmp_path / "run"), "--faults", str(faults))
    _refused(result, "names robot(s) [99], beyond this swarm's ids 0..2")
    assert not (tmp_path / "run").exists()
    file = tmp_path / "a-file"
    file.write_text("")
    _refused(_nsb("launch", *SMALL, "--out", str(file)), f"--out {file} is a file, not a directory")


def test_a_router_on_a_taken_port_says_so_in_one_line():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        _refused(_nsb("router", "--listen", f"tcp/127.0.0.1:{port}"), "Address already in use")


def test_a_world_whose_live_view_port_is_taken_says_so_and_the_launch_fails_cleanly(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = _nsb("launch", *SMALL, "--out", str(tmp_path / "run"), "--live", str(port))
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert f"world: cannot serve the live view on 127.0.0.1:{port}" in result.stderr
    assert "nsb-swarm launch: world exited with code 2 before listening" in result.stderr


def test_a_world_that_fails_before_its_swarm_joins_leaves_an_earlier_run_as_it_was(tmp_path):
    """A taken port, a taken live-view port or a join timeout: the earlier run's recording stays."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.mcap").write_bytes(b"an earlier run")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        world = ["world", *SMALL, "--run", "earlier", "--out", str(out), "--join-timeout", "0.5"]
        _refused(_nsb(*world, "--listen", f"tcp/127.0.0.1:{port}"), "Address already in use")
        # Both ports taken are flags that cannot be used: exit 2 (the live view's was 1).
        _refused(
            _nsb(*world, "--listen", "tcp/127.0.0.1:0", "--live", str(port)), "cannot serve the live view"
        )
    late = _nsb(*world, "--listen", "tcp/127.0.0.1:0")
    assert late.returncode == 3 and "did not join within 0.5 s" in late.stderr, late.stderr
    assert (out / "run.mcap").read_bytes() == b"an earlier run"
    assert sorted(path.name for path in out.iterdir()) == ["run.mcap"]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_an_agent_stopped_while_it_waits_for_a_world_exits_cleanly(signum):
    agent = subprocess.Popen(
        [*CLI, "agent", "--id", "0", "--run", "nobody-here", "--listen", "tcp/127.0.0.1:0"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(3.0)  # imports done, session open, asking for the scenario
        agent.send_signal(signum)
        _, stderr = agent.communicate(timeout=10)
    finally:
        agent.kill()
        agent.wait()
    assert agent.returncode == 0, stderr
    assert "no scenario" not in stderr and "Traceback" not in stderr, stderr


SILENT_ROBOTS = """
import sys, time, zenoh
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.config import zenoh_config
keys, port = Keys(sys.argv[1]), sys.argv[2]
config = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"], multicast=False, lease_s=1.0)
with zenoh.open(config) as session:
    states = []
    session.declare_subscriber(keys.state(0), lambda sample: states.append(sample))
    tokens = [session.liveliness().declare_token(keys.alive(i)) for i in range(3)]
    while not states:
        time.sleep(0.01)
    print("state", flush=True)
    sys.stdin.read()
"""
"""Three robots that join a world on the port given, say when tick 0's first state comes, and never
answer it."""


@pytest.mark.parametrize("joined", [False, True], ids=["waiting-for-robots", "first-tick-under-way"])
def test_a_world_stopped_before_its_first_tick_writes_nothing(tmp_path, joined):
    """Stopped while it waits for its swarm, or once the swarm has joined and tick 0 is announced (its
    states recorded so far) but before any command came: the earlier run's recording stays."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.mcap").write_bytes(b"an earlier run")
    run, port = unique_run_id("first"), free_port()
    world = subprocess.Popen(
        [*CLI, "world", *SMALL, "--run", run, "--out", str(out), "--listen", endpoint(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        with contextlib.ExitStack() as stack:
            if joined:
                robots = stack.enter_context(child_process(SILENT_ROBOTS, run, str(port)))
                expect_line(robots, "state", timeout=30)
                time.sleep(0.5)  # tick 0's states sent and handed to the recorder, its commands awaited
            else:
                time.sleep(3.0)  # waiting for robots that never come
            world.send_signal(signal.SIGTERM)
            _, stderr = world.communicate(timeout=15)
    finally:
        world.kill()
        world.wait()
    assert world.returncode == 1, stderr
    assert f"stopped (SIGTERM) before its first tick: nothing written to {out}" in stderr, stderr
    assert sorted(path.name for path in out.iterdir()) == ["run.mcap"]
    assert (out / "run.mcap").read_bytes() == b"an earlier run"


def test_a_resume_that_fails_leaves_the_crashed_recording_in_place_to_try_again(tmp_path):
    out = tmp_path / "run"
    simulated = _nsb("simulate", *SMALL, "--out", str(out))
    assert simulated.returncode == 0, simulated.stderr
    before = (out / "run.mcap").read_bytes()
    other = ["--case", "a", "--set", "robots.count=4", "--set", "run.horizon=1"]
    resumed = _nsb("world", *other, "--run", "r", "--out", str(out), "--resume", "--listen", LOOPBACK)
    assert resumed.returncode == 1 and "cannot resume the run" in resumed.stderr, resumed.stderr
    assert (out / "run.mcap").read_bytes() == before and not (out / "run.1.mcap").exists()
    (out / "run.mcap").write_bytes(b"garbage")
    garbage = _nsb("world", *SMALL, "--run", "r", "--out", str(out), "--resume", "--listen", LOOPBACK)
    assert garbage.returncode == 1 and "Traceback" not in garbage.stderr, garbage.stderr
    assert f"world: cannot resume the run in {out}: " in garbage.stderr, garbage.stderr
    assert "not an MCAP file" in garbage.stderr, garbage.stderr
    assert (out / "run.mcap").read_bytes() == b"garbage" and not (out / "run.1.mcap").exists()


def test_a_launch_whose_world_writes_no_run_leaves_the_earlier_run_and_its_launch_json(tmp_path):
    """launch.json is written as the processes start (tools find the pids in it); when the world then
    writes no run (its swarm did not join, or it was stopped first), the earlier one comes back."""
    (tmp_path / "launch.json").write_text("the earlier launch")
    (tmp_path / "world.json").write_text("the earlier run")
    with launch_manifest(tmp_path) as manifest:
        manifest.write_text("this launch")  # and then the swarm does not join
    assert (tmp_path / "launch.json").read_text() == "the earlier launch"
    with launch_manifest(tmp_path) as manifest:
        manifest.write_text("this launch")
        (tmp_path / "world.json").write_text("this run, written")
    assert (tmp_path / "launch.json").read_text() == "this launch"
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    with launch_manifest(fresh) as manifest:
        manifest.write_text("this launch")
    assert not (fresh / "launch.json").exists()


def test_the_world_summary_says_how_many_ticks_had_no_live_robot():
    live = np.ones((10, 3), dtype=bool)
    live[4:, :] = False  # every robot gone from tick 4 on
    run = SimpleNamespace(steps=10, extras={"live": live, "deadline_miss": np.zeros((10, 3), dtype=bool)})
    result = SimpleNamespace(run=run, ticks_per_s=12.0, stop_reason="horizon reached", clock_slipped_s=0.0)
    assert world_summary(result) == (
        "  world: 12.0 ticks/s, 0 deadline misses, 6 of 10 ticks with no live robot, ended: horizon reached"
    )
    run.extras["live"][:] = True
    assert "no live robot" not in world_summary(result)
    run.extras["deadline_miss"][[2, 5, 6], 1] = True
    run.extras["deadline_miss"][5, 0] = True
    assert world_summary(result) == (
        "  world: 12.0 ticks/s, 4 deadline misses (robot 1: 3, robot 0: 1), ended: horizon reached"
    )
    result.clock_slipped_s = 3.04
    assert world_summary(result).endswith(
        ", its realtime clock 3.0 s behind (not played), ended: horizon reached"
    )


@pytest.mark.timeout(60)
def test_a_world_nobody_could_reach_says_so_when_its_swarm_does_not_join():
    """A world started by hand without --listen listens on a port the system picks and tells nobody:
    its join timeout says why no robot came; one on a port given says nothing more."""
    run = ["world", *SMALL, "--run", "alone", "--join-timeout", "1"]
    alone = _nsb(*run)
    assert alone.returncode == 3 and "did not join within 1.0 s: ids 0, 1, 2" in alone.stderr, alone.stderr
    assert "nothing could reach this world: listening on tcp/127.0.0.1:0 (port 0" in alone.stderr
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    reachable = _nsb(*run, "--listen", f"tcp/127.0.0.1:{port}")
    assert reachable.returncode == 3 and "nothing could reach" not in reachable.stderr, reachable.stderr


@pytest.mark.timeout(60)
def test_a_world_that_writes_nothing_leaves_no_empty_run_directory(tmp_path):
    """A swarm that does not join: the run directory the world made for it, and the folder it made above
    it, are removed again (they stayed, empty); one that was there stays."""
    made, there = tmp_path / "new" / "run", tmp_path / "there"
    there.mkdir()
    for out in (made, there):
        result = _nsb("world", *SMALL, "--run", "nobody", "--out", str(out), "--join-timeout", "0.5")
        assert result.returncode == 3, result.stderr
    assert not (tmp_path / "new").exists() and there.is_dir()  # nor the folder made above it


def test_an_agent_that_reaches_nobody_says_where_it_looked():
    port = free_port()  # nobody listens there
    argv = ["agent", "--id", "0", "--run", unique_run_id("alone"), "--connect", endpoint(port)]
    alone = _nsb(*argv, "--startup-timeout", "2")
    assert alone.returncode == 1 and "Traceback" not in alone.stderr, alone.stderr
    assert "robot 0: no scenario on " in alone.stderr, alone.stderr
    hint = f"reached no other (it connects to {endpoint(port)}): is the world listening there?"
    assert hint in alone.stderr, alone.stderr


@pytest.mark.parametrize("where", ["nowhere/tick.json", "."], ids=["no-folder", "a-folder"])
def test_a_tick_file_that_cannot_be_written_is_refused_before_anything_starts(tmp_path, where):
    """The world crashed with a traceback at its first tick, once the whole swarm had joined (a folder
    that does not exist), or as it started (the path of a folder)."""
    tick_file = str(tmp_path / where)
    why = "its folder does not exist" if "/" in where else "is a folder"
    for command in ("world", "launch"):
        argv = [command, *SMALL, "--out", str(tmp_path / command), "--tick-file", tick_file]
        result = _nsb(*argv, *(["--run", "x"] if command == "world" else []))
        assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
        assert f"--tick-file {tick_file}: {why}" in result.stderr
    assert not (tmp_path / "world").exists() and not (tmp_path / "launch").exists()
