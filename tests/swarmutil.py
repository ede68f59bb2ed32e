"""Helpers for tests that launch whole swarms: the real ``nsb-swarm launch`` command in a child process
(which forks the world and the robots), on 127.0.0.1 with free ports and a unique run id."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from nsb_swarm.world.reference import simulate
from nsb_swarm.world.scenario import load_case


def launch_argv(out: Path, case: str, settings: Sequence[str] = (), extra: Sequence[str] = ()) -> list[str]:
    """The command line of ``nsb-swarm launch`` for a packaged case with ``--set`` overrides."""
    argv = [
        sys.executable,
        "-m",
        "nsb_swarm.deploy.cli",
        "launch",
        "--case",
        case,
        "--out",
        str(out),
        "--quiet",
    ]
    for setting in settings:
        argv += ["--set", setting]
    return argv + list(extra)


@contextlib.contextmanager
def launched(argv: list[str]) -> Iterator[subprocess.Popen]:
    """Run the launcher; on the way out (however the test ends) interrupt it, then kill what is left."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.stdout:
            proc.stdout.close()
        if proc.stderr:
            proc.stderr.close()


def finish(proc: subprocess.Popen, timeout_s: float) -> tuple[int, str]:
    """Wait for the launcher; returns its exit code and stderr."""
    _, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, err


def wait_for_manifest(out: Path, proc: subprocess.Popen, timeout_s: float = 30.0) -> dict:
    """``launch.json`` once the launcher has written it."""
    path = out / "launch.json"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            return json.loads(path.read_text())
        if proc.poll() is not None:
            raise AssertionError(f"launcher exited early with {proc.returncode}: {proc.stderr.read()}")
        time.sleep(0.05)
    raise AssertionError(f"no {path} within {timeout_s} s")


def world_json(out: Path) -> dict:
    """The world's network figures of a finished run."""
    return json.loads((out / "world.json").read_text())


def trajectory(out: Path) -> dict[str, np.ndarray]:
    """The arrays of a run directory's trajectory.npz."""
    with np.load(out / "trajectory.npz") as data:
        return {name: data[name] for name in data.files}


def reference_positions(case: str, overrides: dict) -> np.ndarray:
    """Positions of the reference simulator's run of the same scenario."""
    return simulate(load_case(case, overrides=overrides)).positions


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with contextlib.suppress(OSError), open(f"/proc/{pid}/stat") as stat:
        return stat.read().split(")")[-1].split()[0] != "Z"
    return False
