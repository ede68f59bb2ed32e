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

from nsb_swarm.deploy.launch import interrupt
from nsb_swarm.world.reference import simulate
from nsb_swarm.world.rundir import write_run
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
def launched(argv: list[str], new_session: bool = False) -> Iterator[subprocess.Popen]:
    """Run the launcher (``new_session``: as the leader of a process group of its own, as a shell runs a
    job); on the way out (however the test ends) interrupt it, then kill what is left."""
    proc = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=new_session
    )
    try:
        yield proc
    finally:
        interrupt(proc, grace_s=20.0)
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


def reference_trajectory(case: str, overrides: dict, out: Path) -> dict[str, np.ndarray]:
    """The arrays of the run directory the reference simulator writes to ``out`` for the same scenario
    (what ``trajectory`` reads of a distributed run's, but for the network's own extras)."""
    write_run(simulate(load_case(case, overrides=overrides)), out, plot=False)
    return trajectory(out)


def assert_same_arrays(got: dict[str, np.ndarray], expected: dict[str, np.ndarray], leave_out=()) -> None:
    """Every array of ``expected`` (a reference's ``trajectory``) but those named in ``leave_out`` is in
    ``got`` and equal to it bit for bit (nan where the reference has nan)."""
    for name, values in expected.items():
        if name not in leave_out:
            assert np.array_equal(got[name], values, equal_nan=values.dtype.kind == "f"), name


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with contextlib.suppress(OSError), open(f"/proc/{pid}/stat") as stat:
        return stat.read().split(")")[-1].split()[0] != "Z"
    return False


def write_faults(path: Path, schedule: str, n_robots: int, dt: float, seed: int = 0) -> Path:
    """Resolve a TOML fault schedule for a swarm of ``n_robots`` (step ``dt``, s) and write it as the JSON
    ``--faults`` file at ``path``."""
    from nsb_swarm.deploy.schedule import faults_to_json, parse_schedule, resolve

    events = resolve(parse_schedule(schedule, str(path)), n_robots, dt=dt)
    path.write_text(faults_to_json(events, seed))
    return path


FAST_RECONNECT = "connect/retry:{period_init_ms:100,period_max_ms:500,period_increase_factor:2}"
"""A Zenoh override that makes peers retry a lost endpoint every 0.5 s at most (Zenoh's default backs off
to 4 s), so the robots find a restarted world quickly."""


def scripted_argv(spec: dict) -> list[str]:
    """The command line of a child that runs ``scripted_main`` on ``spec`` (see there)."""
    here = str(Path(__file__).resolve().parent)
    code = f"import sys; sys.path.insert(0, {here!r}); import swarmutil; sys.exit(swarmutil.scripted_main())"
    return [sys.executable, "-c", code, json.dumps(spec)]


def scripted_main() -> int:
    """Run a swarm whose processes are killed and started again at given ticks; the child's entry point.

    ``sys.argv[1]`` is a JSON object: ``out`` (the run directory), ``scenario`` (the world's scenario flags),
    ``robots`` (N), ``world_args``, ``agent_args`` and ``extra`` (flags of every process) and ``actions``,
    each ``{"tick": k, "sleep_s": s, "do": ..., "robot": i}``: once the world's tick file says tick k (or
    later), wait ``sleep_s`` of wall time and do it: ``kill_robot``, ``start_robot`` (the same flags
    again), ``kill_world`` or ``resume_world`` (started again with ``--resume``). The world's tick file is
    ``out/tick.json``; what was done, with wall times and pids, goes to ``out/script.json``. Returns the
    exit code of the last world.
    """
    from nsb_swarm.deploy.launch import Swarm

    spec = json.loads(sys.argv[1])
    out = Path(spec["out"])
    out.mkdir(parents=True, exist_ok=True)
    tick_file = out / "tick.json"
    world_args = ["--out", str(out), "--tick-file", str(tick_file), *spec["world_args"]]
    done = []
    with Swarm(extra=spec["extra"]) as swarm:
        swarm.start_world(spec["scenario"], world_args)
        for i in range(spec["robots"]):
            swarm.start_agent(i, spec["agent_args"])
        swarm.write_manifest(out / "launch.json")
        for action in spec["actions"]:
            tick = _await_tick(tick_file, action["tick"], swarm)
            time.sleep(action.get("sleep_s", 0.0))
            done.append(
                {**action, "seen_tick": tick, "wall": time.time(), **_act(swarm, spec, world_args, action)}
            )
        world = swarm.children["world"].process
        world.join()
        for child in swarm.children.values():
            child.process.join(20.0)
    (out / "script.json").write_text(json.dumps(done, indent=2))
    return world.exitcode


def _await_tick(tick_file: Path, tick: int, swarm) -> int:
    while True:
        with contextlib.suppress(FileNotFoundError, json.JSONDecodeError, KeyError):
            seen = json.loads(tick_file.read_text())["tick"]
            if seen >= tick:
                return seen
        if not swarm.children["world"].process.is_alive():
            raise RuntimeError(f"the world ended before tick {tick}")
        time.sleep(0.005)


def _act(swarm, spec: dict, world_args: list[str], action: dict) -> dict:
    """Do one action of ``scripted_main``; returns the pids it touched."""
    name = "world" if action["do"] in ("kill_world", "resume_world") else f"robot {action['robot']}"
    if action["do"].startswith("kill"):
        pid = swarm.children[name].pid
        os.kill(pid, signal.SIGKILL)
        swarm.children.pop(name).process.join(10.0)
        return {"pid": pid}
    if action["do"] == "start_robot":
        return {"pid": swarm.start_agent(action["robot"], spec["agent_args"]).pid}
    return {"pid": swarm.start_world(spec["scenario"], [*world_args, "--resume"]).pid}
