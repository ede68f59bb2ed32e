"""The launcher: one world, N robot processes (and a router when asked) on loopback, supervised.

Children are forked from the launcher after the heavy imports (numpy, zenoh, the controller) are loaded
once, so a 41-robot swarm starts in a fraction of the time that spawning interpreters would take. The
launcher itself never opens a Zenoh session: forking a process that runs Zenoh's threads is unsafe, and
it keeps the launcher able to fork again (restarts) at any time.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import json
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import time
import traceback
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from nsb_swarm.protocol.config import DEFAULT_LEASE_S
from nsb_swarm.world.progress import after_status

TOPOLOGIES = ("peer", "router")
TOPOLOGY_CHOICES = ("auto", *TOPOLOGIES)
"""What ``--topology`` accepts; ``auto`` picks by swarm size (``topology_for``)."""
_FORK = multiprocessing.get_context("fork")

PEER_MESH_MAX = 50
"""The largest swarm the automatic topology runs as a peer mesh: a mesh of N processes needs N (N - 1) / 2
sessions, and at N = 100 a raw Zenoh mesh did not form on the 2-core machine within minutes."""


@dataclass(frozen=True)
class Timing:
    """A swarm's timing flags: ``--lease`` of every process, ``--retransmit``, the world's ``--deadline``
    and the robots' ``--pose-deadline`` (``pose_deadline_for`` of the world's), all seconds."""

    lease_s: float
    retransmit_s: float
    deadline_s: float

    @property
    def pose_deadline_s(self) -> float:
        """The robots' ``--pose-deadline``: ``pose_deadline_for(deadline_s)``."""
        return pose_deadline_for(self.deadline_s)


def pose_deadline_for(deadline_s: float) -> float:
    """The robots' longest wait for their neighbours' poses under a world whose command deadline is
    ``deadline_s`` (s): half of it. When one robot stalls, the others stop waiting for its pose, answer
    with the freshest they hold, and their commands still come before the world's deadline; with equal
    deadlines every robot would miss the tick with the stalled one."""
    return deadline_s / 2


DEFAULT_TIMING = Timing(lease_s=DEFAULT_LEASE_S, retransmit_s=0.1, deadline_s=2.0)
"""Up to ``PEER_MESH_MAX`` robots: the world and agent commands' own defaults."""

BIG_SWARM_TIMING = Timing(lease_s=5.0, retransmit_s=0.5, deadline_s=10.0)
"""Above ``PEER_MESH_MAX`` robots: ticks take about a second on 2 cores, so the defaults' 1.5 s lease
drops live robots (seen at N = 100: sessions expired while the processes starved) and their 1 s retry
cap re-sends to every robot on every tick."""


AUTO_TOPOLOGY = f"auto: peer up to {PEER_MESH_MAX} robots, router above"
"""``--topology auto`` in words, for the flags' help."""


def topology_for(n: int, choice: str = "auto") -> str:
    """The topology of a swarm of ``n`` robots for a ``--topology`` ``choice`` (auto, peer or router)."""
    if choice != "auto":
        return choice
    return "peer" if n <= PEER_MESH_MAX else "router"


def timing_for(n: int) -> Timing:
    """The timing of a swarm of ``n`` robots."""
    return DEFAULT_TIMING if n <= PEER_MESH_MAX else BIG_SWARM_TIMING


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def new_run_id() -> str:
    """A fresh run id: a valid key chunk, unique enough that parallel runs never hear each other."""
    return uuid.uuid4().hex[:12]


def interrupt(process: subprocess.Popen, grace_s: float) -> None:
    """Stop a launcher (or any ``nsb-swarm`` command) started as a subprocess, if it still runs: SIGINT, as
    Ctrl-C would (a launcher then stops its swarm), and SIGKILL after ``grace_s`` seconds."""
    if process.poll() is not None:
        return
    process.send_signal(signal.SIGINT)
    try:
        process.wait(grace_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def wait_for_port(port: int, timeout_s: float, host: str = "127.0.0.1") -> bool:
    """Whether something accepts TCP connections on ``host:port`` within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
            return True
        time.sleep(0.02)
    return False


PR_SET_PDEATHSIG = 1
"""Linux ``prctl`` option: the signal a process gets when its parent ends."""


def die_with_parent(parent_pid: int) -> None:
    """Have the kernel send this process SIGTERM when its parent (``parent_pid``) ends, on Linux: a
    launcher killed outright (SIGKILL, the OOM killer) then takes its swarm with it, every process
    ending as on any SIGTERM (the world writes the run so far, every session is closed). Elsewhere the
    children of such a launcher run on until their world stops them."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):  # the process's own symbols, libc's among them
            ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent_pid:  # it ended before the request was made
            os.kill(os.getpid(), signal.SIGTERM)


PR_SET_NAME = 15
"""Linux ``prctl`` option: the process's name as ``ps -o comm``, ``top`` and ``pgrep`` show it."""


def name_process(name: str) -> None:
    """Name this process ``nsb-<name>`` (spaces as dashes, at most the kernel's 15 bytes) on Linux, so
    that ``top``, ``pgrep nsb-robot`` and ``ps -o pid,comm`` tell the world, each robot and the router
    apart; the threads it starts afterwards take the name too, until they name themselves (Zenoh's do)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).prctl(PR_SET_NAME, f"nsb-{name}".replace(" ", "-").encode()[:15])


STOP_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})
"""The signals that stop a process started here; blocked while it is forked (``Swarm.start_target``)."""


def _orphan_free(parent_pid: int, name: str, target, args: tuple) -> None:
    try:
        # Forked with the stop signals blocked and the parent's handlers: take the defaults, then let a
        # signal that came meanwhile (Ctrl-C reaching the whole group) land, as a KeyboardInterrupt or
        # SIGTERM's end, rather than in the fork's own code, where it would be lost.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
        die_with_parent(parent_pid)
        name_process(name)
    except KeyboardInterrupt:
        os._exit(130)
    target(*args)


def _child(argv: list[str]) -> None:
    """Body of a forked child: the CLI with ``argv``, exiting with its code."""
    from nsb_swarm.deploy.cli import main

    signal.signal(signal.SIGINT, signal.default_int_handler)
    code = 1
    try:
        code = main(argv)
    except SystemExit as done:  # argparse and friends: their code, their message already printed
        code = done.code if isinstance(done.code, int) else 1
    except KeyboardInterrupt:
        code = 130
    except BaseException:  # os._exit below would swallow the traceback: say what went wrong first
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


@dataclass
class Child:
    """One supervised process."""

    name: str
    argv: list[str]
    process: multiprocessing.Process = field(repr=False)
    reported: bool = False

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self.process.pid


def preload() -> None:
    """Import what every child needs, once, before forking; then give the import's garbage back to the
    operating system, so that no child inherits it (a forked child's resident memory starts with all of
    its parent's)."""
    import numpy  # noqa: F401
    import zenoh  # noqa: F401

    import nsb_swarm.agent.node  # noqa: F401
    import nsb_swarm.deploy.cli  # noqa: F401
    import nsb_swarm.world.node  # noqa: F401
    import nsb_swarm.world.rundir  # noqa: F401
    from nsb_swarm.deploy.processes import DEFAULT_EVENT_LOOP, release_free_memory

    if DEFAULT_EVENT_LOOP == "uvloop":
        import uvloop  # noqa: F401
    gc.collect()
    release_free_memory()


class Swarm:
    """The processes of one launched run: start them, watch them, stop them; a context manager that
    never leaves a process behind."""

    def __init__(self, run_id: str | None = None, topology: str = "peer", extra: Sequence[str] = ()) -> None:
        """Plan a swarm on loopback.

        Args:
            run_id: key chunk of the run (default: a fresh one).
            topology: ``"peer"`` (robots connect to the world and mesh by gossip) or ``"router"``
                (everyone is a client of one router process).
            extra: further flags given to every world and agent process (e.g. ``--lease 1``).
        """
        if topology not in TOPOLOGIES:
            raise ValueError(f"topology must be one of {TOPOLOGIES}, got {topology!r}")
        self.run_id = run_id or new_run_id()
        self.topology = topology
        self.extra = list(extra)
        self.port = free_port()
        self.children: dict[str, Child] = {}
        preload()

    def endpoint(self) -> str:
        """The endpoint the world (peer topology) or the router listens on."""
        return f"tcp/127.0.0.1:{self.port}"

    def _net_flags(self, listener: bool) -> list[str]:
        if self.topology == "router":
            return ["--mode", "client", "--connect", self.endpoint()]
        if listener:
            return ["--listen", self.endpoint()]
        return ["--connect", self.endpoint()]

    def start(self, name: str, argv: list[str]) -> Child:
        """Fork a child running ``nsb-swarm <argv>``."""
        return self.start_target(name, _child, (argv,), argv)

    def start_target(self, name: str, target, args: tuple, argv: list[str] | None = None) -> Child:
        """Fork a child running ``target(*args)`` (which should end with ``os._exit``); the child ends
        with this process (``die_with_parent``). SIGINT and SIGTERM are held back while it is forked: one
        that comes meanwhile reaches this process after the fork and the child once it has its own
        handlers, never the fork's code in between."""
        parent = os.getpid()
        body = (parent, name, target, args)
        process = _FORK.Process(target=_orphan_free, args=body, name=name, daemon=False)
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        child = Child(name, argv or [], process)
        self.children[name] = child
        return child

    def start_router(self) -> Child:
        """The router process (router topology only); returns once it listens."""
        child = self.start("router", ["router", "--listen", self.endpoint(), "--quiet"])  # in launch.json
        self._await_listener(child)
        return child

    def start_world(self, scenario_args: list[str], world_args: Sequence[str] = ()) -> Child:
        """The world process; in the peer topology, returns once it listens."""
        argv = [
            "world",
            *scenario_args,
            "--run",
            self.run_id,
            *world_args,
            *self._net_flags(True),
            *self.extra,
        ]
        child = self.start("world", argv)
        if self.topology == "peer":
            self._await_listener(child)
        return child

    def start_agent(self, robot_id: int, agent_args: Sequence[str] = ()) -> Child:
        """Robot ``robot_id``'s process."""
        argv = ["agent", "--id", str(robot_id), "--run", self.run_id, *agent_args, *self._net_flags(False)]
        return self.start(f"robot {robot_id}", [*argv, *self.extra])

    def _await_listener(self, child: Child, timeout_s: float = 15.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if wait_for_port(self.port, 0.2):
                return
            if not child.process.is_alive():
                raise RuntimeError(f"{child.name} exited with code {child.process.exitcode} before listening")
        raise RuntimeError(f"{child.name} did not listen on {self.endpoint()} within {timeout_s} s")

    def write_manifest(self, path: Path) -> None:
        """``launch.json``: run id, endpoint, topology and every child's pid, for tools that inject faults
        or watch the run from outside."""
        path.parent.mkdir(parents=True, exist_ok=True)
        manifest = {
            "run_id": self.run_id,
            "endpoint": self.endpoint(),
            "topology": self.topology,
            "pids": {name: child.pid for name, child in self.children.items()},
        }
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(manifest, indent=2))
        tmp.replace(path)

    def report_deaths(self, out=sys.stderr) -> list[Child]:
        """Children that ended since the last call (each reported once, with its exit code or signal)."""
        ended = []
        for child in self.children.values():
            code = child.process.exitcode
            if code is None or child.reported:
                continue
            child.reported = True
            ended.append(child)
            if code != 0:
                how = f"signal {signal.Signals(-code).name}" if code < 0 else f"code {code}"
                text = f"{after_status(out)}launcher: {child.name} (pid {child.pid}) exited with {how}"
                print(text, file=out, flush=True)
        return ended

    def stop(self, grace_s: float = 5.0) -> None:
        """SIGTERM every child still running, wait ``grace_s``, SIGKILL the rest, reap them all."""
        running = [c for c in self.children.values() if c.process.is_alive()]
        for child in running:
            with contextlib.suppress(ProcessLookupError):
                os.kill(child.pid, signal.SIGCONT)  # a paused child cannot act on SIGTERM
                os.kill(child.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for child in running:
            child.process.join(max(0.0, deadline - time.monotonic()))
        for child in self.children.values():
            if child.process.is_alive():
                child.process.kill()
            child.process.join()

    def __enter__(self) -> Swarm:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
