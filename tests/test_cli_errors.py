"""Flags and files the swarm commands cannot use: each is refused with exit code 2 and a line saying
what is wrong, never a traceback, and nothing is left running."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time

import pytest

CLI = [sys.executable, "-m", "nsb_swarm.deploy.cli"]
SMALL = ["--case", "a", "--set", "robots.count=3", "--set", "run.horizon=1"]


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
        (["agent", "--id", "0", "--run", "r", "--config", "no.json5"], "config file no.json5: No such file"),
        (["router", "--listen", "tcp/127.0.0.1:notaport"], "cannot open the router's Zenoh session"),
        (["bench", "controller", "--sizes", "0"], "argument --sizes: must be at least 1, got 0"),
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
    assert "nsb-swarm launch: world exited with code 1 before listening" in result.stderr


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
        live = _nsb(*world, "--listen", "tcp/127.0.0.1:0", "--live", str(port))
        assert live.returncode == 1 and "cannot serve the live view" in live.stderr, live.stderr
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
