"""``nsb-swarm bench swarm``: lockstep ticks per second of the distributed swarm, and a raw Zenoh baseline
that moves the same messages per tick between the same number of processes with no control logic.

Per tick both move: one tick announcement (heard by N robots), N sensed states, N poses each heard by
the N-1 others, and N commands. The baseline's payloads have the sizes of the swarm's encoded messages
but are neither built nor validated; its robots wait for the same barrier (all N-1 poses) and its world
for all N commands. The swarm's overhead is the ratio of the two rates.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import queue
import struct
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from nsb_swarm.deploy.launch import (
    AUTO_TOPOLOGY,
    DEFAULT_TIMING,
    TOPOLOGY_CHOICES,
    Swarm,
    Timing,
    interrupt,
    new_run_id,
    timing_for,
    topology_for,
)
from nsb_swarm.protocol.config import counting_from

DEFAULT_SIZES = (21, 41, 100)
HELP = "lockstep ticks per second of the distributed swarm against a raw Zenoh baseline"
DESCRIPTION = (
    "Launch real swarms (one world and N robot processes on loopback) and, in the same run, a raw Zenoh "
    "baseline that moves the same messages per tick between the same number of processes with no "
    "control logic; print ticks per second, the ratio, join time, CPU and memory per robot process and "
    "messages per tick, and write them to JSON."
)
_TICK = struct.Struct("<q")
COMPACT_MU = (
    ("controller.mu.centres", [-20.0, -10.0, -5.0, 0.0, 40.0, 80.0]),
    ("controller.mu.outputs", [-4.0, -1.5, -0.5, 0.0, 0.4, 0.0]),
)
"""The default rule base cut off at sigma* + 80 m = 100 m: robots further apart do not interact, so each
robot hears only its neighbourhood (the key-expression neighbourhood is exact, not an approximation)."""


def describe_machine() -> dict[str, Any]:
    """The controller benchmark's machine description plus the Zenoh version."""
    from importlib.metadata import PackageNotFoundError, version

    from nsb_swarm.deploy.bench_controller import machine

    try:
        zenoh = version("eclipse-zenoh")
    except PackageNotFoundError:
        zenoh = "unknown"
    return {**machine(), "zenoh": zenoh}


# --- the raw baseline ---------------------------------------------------------------------------------


def _raw_session(listen: bool, endpoint: str, topology: str, lease_s: float):
    """A baseline process's session: in the peer topology the world listens and the robots connect to it
    (and mesh); in the router topology every process is a client of the router on ``endpoint``."""
    import zenoh

    from nsb_swarm.protocol.config import zenoh_config

    if topology == "router":
        config = zenoh_config(mode="client", connect=[endpoint], lease_s=lease_s)
    elif listen:
        config = zenoh_config(listen=[endpoint], lease_s=lease_s)
    else:
        config = zenoh_config(connect=[endpoint], lease_s=lease_s)
    return zenoh.open(config)


def _block_publisher(session, key: str):
    import zenoh

    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


def _raw_world(
    endpoint: str, topology: str, lease_s: float, run: str, n: int, ticks: int, sizes: dict, results
) -> None:
    """The baseline's world: tick + N states out, N commands in, per tick; puts its result (or the
    reason it has none) on ``results``."""
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    code = 0
    try:
        try:
            with _raw_session(True, endpoint, topology, lease_s) as session:
                session.declare_subscriber(
                    f"raw/{run}/robot/*/command", lambda s: inbox.put(s.payload.to_bytes())
                )
                joined: set[str] = set()
                session.liveliness().declare_subscriber(
                    f"raw/{run}/ready/*", _membership(joined), history=True
                )
                try:
                    result = _raw_ticks(session, run, n, ticks, sizes, inbox, joined)
                finally:
                    _stop_all(session, f"raw/{run}/stop", joined)
        except Exception as error:  # the session would not open, a put failed, ...: say why
            traceback.print_exc()
            result, code = {"error": f"its world failed: {error}"}, 1
        results.put(result)
        results.close()
        results.join_thread()  # the queue's feeder thread must flush before os._exit
    finally:
        os._exit(code)


def _raw_ticks(session, run: str, n: int, ticks: int, sizes: dict, inbox, joined: set[str]) -> dict:
    tick_pub = _block_publisher(session, f"raw/{run}/tick")
    states = [_block_publisher(session, f"raw/{run}/robot/{i}/state") for i in range(n)]
    start = time.monotonic()
    while len(joined) < n:
        if time.monotonic() - start > mesh_timeout_s(n):
            return {
                "error": f"{len(joined)} of {n} robots had heard every other robot within "
                f"{mesh_timeout_s(n):.0f} s (the peer mesh did not form)"
            }
        time.sleep(0.01)
    join_s = time.monotonic() - start
    padding = {name: b"\0" * max(size - _TICK.size, 0) for name, size in sizes.items()}
    stamps = []
    for k in range(ticks):
        stamps.append(time.monotonic())
        head = _TICK.pack(k)
        tick_pub.put(head + padding["tick"])
        for pub in states:
            pub.put(head + padding["state"])
        got = 0
        while got < n:
            try:
                got += _TICK.unpack_from(inbox.get(timeout=30.0))[0] == k
            except queue.Empty:
                return {"error": f"{n - got} commands of tick {k} did not come within 30 s"}
    stamps.append(time.monotonic())
    return {"join_s": join_s, "tick_wall_s": [s - stamps[0] for s in stamps], "clock_origin_s": stamps[0]}


def mesh_timeout_s(n: int) -> float:
    """How long the baseline waits for its N peers to have met one another, seconds: each of the
    N (N - 1) / 2 sessions is opened by a handshake, which 2 cores on N processes take a while to do."""
    return 60.0 + 1.5 * n


def _membership(members: set[str]):
    """A liveliness callback that keeps ``members`` equal to the set of live tokens."""
    import zenoh

    def on_sample(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            members.add(str(sample.key_expr))
        else:
            members.discard(str(sample.key_expr))

    return on_sample


def _stop_all(session, key: str, members: set[str], timeout_s: float = 5.0) -> None:
    """Say stop until every member's token is gone (a put just before a peer closes can be lost)."""
    deadline = time.monotonic() + timeout_s
    while members and time.monotonic() < deadline:
        session.put(key, b"")
        time.sleep(0.1)


def _raw_agent(endpoint: str, topology: str, lease_s: float, run: str, i: int, n: int, sizes: dict) -> None:
    """A baseline robot: on state k, pose out, wait for the N-1 other poses of k, command out."""
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    try:
        with _raw_session(False, endpoint, topology, lease_s) as session:
            session.declare_subscriber(
                f"raw/{run}/robot/{i}/state", lambda s: inbox.put(("s", s.payload.to_bytes()))
            )
            session.declare_subscriber(
                f"raw/{run}/robot/*/pose", lambda s: inbox.put(("p", s.payload.to_bytes()))
            )
            session.declare_subscriber(f"raw/{run}/tick", lambda s: inbox.put(("t", b"")))
            session.declare_subscriber(f"raw/{run}/stop", lambda s: inbox.put(("x", b"")))
            pose = _block_publisher(session, f"raw/{run}/robot/{i}/pose")
            command = _block_publisher(session, f"raw/{run}/robot/{i}/command")
            # Peers do not forward for each other: wait until every robot's token is heard directly (the
            # mesh has formed), then say so; the world starts once every robot is ready.
            seen: set[str] = set()
            session.liveliness().declare_subscriber(
                f"raw/{run}/alive/*", lambda s: seen.add(str(s.key_expr)), history=True
            )
            tokens = [session.liveliness().declare_token(f"raw/{run}/alive/{i}")]  # held until exit
            deadline = time.monotonic() + mesh_timeout_s(n)
            while len(seen) < n and time.monotonic() < deadline:
                time.sleep(0.01)
            tokens.append(session.liveliness().declare_token(f"raw/{run}/ready/{i}"))
            pose_pad = b"\0" * max(sizes["pose"] - _TICK.size - 8, 0)
            command_pad = b"\0" * max(sizes["command"] - _TICK.size, 0)
            heard: dict[int, int] = {}
            while True:
                kind, payload = inbox.get(timeout=60.0)
                if kind == "x":
                    break
                if kind == "p":
                    k = _TICK.unpack_from(payload)[0]
                    heard[k] = heard.get(k, 0) + 1
                    continue
                if kind != "s":
                    continue
                k = _TICK.unpack_from(payload)[0]
                pose.put(_TICK.pack(k) + struct.pack("<q", i) + pose_pad)
                while heard.get(k, 0) < n:  # N-1 others plus our own echo on the wildcard
                    kind, payload = inbox.get(timeout=30.0)
                    if kind == "p":
                        kk = _TICK.unpack_from(payload)[0]
                        heard[kk] = heard.get(kk, 0) + 1
                heard.pop(k, None)
                command.put(_TICK.pack(k) + command_pad)
    finally:
        os._exit(0)


# --- measuring -----------------------------------------------------------------------------------------


class ProcessSampler:
    """CPU time and memory of a set of processes, sampled while they run (they exit at the end).

    Every sample's CPU times are kept with the time they were read (``series``), so that the steady part
    of a run can be told from its start-up (``steady_cpu``). With the memory, the robots' CPU times are
    also read thread by thread, keyed by process, ``THREAD_GROUPS`` group and thread id (``thread_series``).

    Memory is read at most every ``MEMORY_PERIOD_S``: reading a process's unique memory parses its
    smaps, about 0.2 ms of CPU taken from the swarm being measured, per process and sample.
    """

    PERIOD_S = 0.25
    """How often ``_watch`` samples the processes' CPU times, s."""
    MEMORY_PERIOD_S = 1.0

    def __init__(self, pids: dict[str, int]) -> None:
        import psutil

        self.procs = {}
        for name, pid in pids.items():
            try:
                self.procs[name] = psutil.Process(pid)
            except psutil.Error:
                continue
        self.cpu: dict[str, float] = {}
        self.series: list[tuple[float, dict[str, float]]] = []
        self.thread_series: list[tuple[float, dict[tuple[str, str, int], float]]] = []
        self.rss: dict[str, int] = {}
        self.uss: dict[str, int] = {}
        self.memory_read = -math.inf

    def sample(self) -> None:
        """Read every process's CPU time so far and (if due) its memory now."""
        import psutil

        now = time.monotonic()
        memory_due = now - self.memory_read >= self.MEMORY_PERIOD_S
        if memory_due:
            self.memory_read = now
        threads: dict[tuple[str, str], float] = {}
        for name, proc in self.procs.items():
            try:
                times = proc.cpu_times()
                self.cpu[name] = times.user + times.system
                if memory_due or name not in self.rss:
                    memory = proc.memory_full_info()
                    self.rss[name] = max(self.rss.get(name, 0), memory.rss)
                    self.uss[name] = max(self.uss.get(name, 0), memory.uss)
                if memory_due and name.startswith("robot"):
                    for (group, tid), cpu in thread_times(proc).items():
                        threads[(name, group, tid)] = cpu
            except psutil.Error:
                continue
        self.series.append((now, dict(self.cpu)))
        if threads:
            self.thread_series.append((now, threads))


THREAD_GROUPS = ("main", "callbacks", "zenoh")
"""A robot process's threads: its main thread (the event loop; the baseline's blocking loop), the other
Python threads (where Zenoh runs Python callbacks), and Zenoh's own (named rx-0, tx-0, net-0 ...)."""


def thread_times(proc) -> dict[tuple[str, int], float]:
    """CPU seconds so far of each thread of a ``psutil.Process``, keyed by its group in ``THREAD_GROUPS``
    (Linux thread names; elsewhere every thread but the main one counts as Zenoh's) and thread id."""
    python = _thread_name(proc.pid, proc.pid)
    cpu = {}
    for thread in proc.threads():
        if thread.id == proc.pid:
            group = "main"
        elif python is not None and _thread_name(proc.pid, thread.id) == python:
            group = "callbacks"
        else:
            group = "zenoh"
        cpu[(group, thread.id)] = thread.user_time + thread.system_time
    return cpu


def _thread_name(pid: int, tid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
    except OSError:
        return None


def steady_cpu(
    series: list[tuple[float, dict[Any, float]]],
    start_s: float,
    end_s: float,
    rate: float,
    started_within: bool = False,
) -> dict[Any, float]:
    """The CPU per tick, ms, of each key of ``series`` (a process, or a process's thread), between the
    first and the last sample taken within [start_s, end_s] (``time.monotonic()`` seconds), at ``rate``
    ticks per second: the steady cost, without the start-up that the run's total CPU includes. Empty
    with fewer than two such samples.

    A key missing from the first sample is left out, or with ``started_within`` (threads: one not listed
    then started later) counted from zero. A key missing from the last (a thread that ended) is left
    out: its CPU within the window is unknown."""
    inside = [(t, cpu) for t, cpu in series if start_s <= t <= end_s]
    if len(inside) < 2 or not rate > 0:
        return {}
    (t0, first), (t1, last) = inside[0], inside[-1]
    ticks = rate * (t1 - t0)
    kept = [name for name in last if started_within or name in first]
    return {name: (last[name] - first.get(name, 0.0)) / ticks * 1e3 for name in kept}


def _watch(running: Callable[[float], bool], sampler: ProcessSampler, timeout_s: float) -> None:
    """Sample until ``running(wait_s)`` (wait up to ``wait_s`` for the run to end; True while it goes on)
    says the run is over."""
    deadline = time.monotonic() + timeout_s
    while True:
        sampler.sample()
        if not running(sampler.PERIOD_S):
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"the run did not finish within {timeout_s} s")


def _child_running(child) -> Callable[[float], bool]:
    def running(wait_s: float) -> bool:
        child.process.join(wait_s)
        return child.process.is_alive()

    return running


def _popen_running(process: subprocess.Popen) -> Callable[[float], bool]:
    def running(wait_s: float) -> bool:
        try:
            process.wait(wait_s)
        except subprocess.TimeoutExpired:
            return True
        return False

    return running


def _steady_rate(tick_wall_s: list[float], warmup: int) -> float:
    """Ticks per second after the first ``warmup`` ticks (start-up and mesh forming excluded)."""
    stamps = np.asarray(tick_wall_s)
    if len(stamps) <= warmup + 1:
        return float("nan")
    return (len(stamps) - 1 - warmup) / (stamps[-1] - stamps[warmup])


def _steady(
    series: list, origin_s: float, stamps: list[float], warmup: int, started_within: bool = False
) -> dict[Any, float]:
    """``steady_cpu`` of ``series`` from tick ``warmup`` to the last (``stamps``: seconds from
    ``origin_s``)."""
    if len(stamps) <= warmup + 1:
        return {}
    window = (origin_s + stamps[warmup], origin_s + stamps[-1])
    return steady_cpu(series, *window, _steady_rate(stamps, warmup), started_within)


def _cpu_figures(
    sampler: ProcessSampler, ticks: int, origin_s: float, stamps: list[float], warmup: int
) -> dict[str, Any]:
    """A run's ``agents`` figures (``_per_agent``) and the steady CPU per tick, ms, of the world and (router
    topology; nan without) the router; ``stamps``: the ticks' start, seconds from ``origin_s``."""
    steady = _steady(sampler.series, origin_s, stamps, warmup)
    threads: dict[tuple[str, str], float] = {}
    for (name, group, _), ms in _steady(sampler.thread_series, origin_s, stamps, warmup, True).items():
        threads[(name, group)] = threads.get((name, group), 0.0) + ms
    services = {f"{name}_cpu_ms_per_tick_steady": steady.get(name, math.nan) for name in ("world", "router")}
    return {"agents": _per_agent(sampler, ticks, steady, threads), **services}


def _per_agent(
    sampler: ProcessSampler, ticks: int, steady: dict[str, float], threads: dict[tuple[str, str], float]
) -> dict[str, Any]:
    """The robot processes' CPU (over the whole run, and ``steady``, also by thread group: ``threads``)
    and memory."""
    names = [name for name in sampler.cpu if name.startswith("robot")]
    cpu = np.array([sampler.cpu[name] for name in names])
    rss = np.array([sampler.rss[name] for name in names]) / 2**20
    uss = np.array([sampler.uss[name] for name in names]) / 2**20
    per_tick = [steady[name] for name in names if name in steady]
    by_group = {group: [v for (_, g), v in threads.items() if g == group] for group in THREAD_GROUPS}
    return {
        "cpu_s_mean": float(cpu.mean()),
        "cpu_ms_per_tick_mean": float(cpu.mean() / ticks * 1e3),
        "cpu_ms_per_tick_steady_mean": _mean(per_tick),
        "threads_ms_per_tick_steady_mean": {group: _mean(values) for group, values in by_group.items()},
        "rss_mb_mean": float(rss.mean()),
        "rss_mb_max": float(rss.max()),
        "uss_mb_mean": float(uss.mean()),
    }


def message_sizes(n: int) -> dict[str, int]:
    """Encoded sizes of the swarm's messages for N robots (what the baseline's payloads mimic)."""
    from nsb_swarm.protocol.messages import Command, Pose, SensedState, Tick, encode
    from nsb_swarm.world.scenario import load_case

    scenario = load_case("a", overrides={"robots.count": n})
    k = len(scenario.obstacle_radii)
    state = SensedState(
        tick=1,
        t=0.1,
        robot_id=1,
        position=np.ones(2),
        obstacles=np.ones((k, 2)),
        d_o=np.ones(k),
        goal=np.ones(2),
        neighbours=np.arange(2, n),
    )
    command = Command(
        robot_id=1,
        tick=1,
        velocity=np.ones(2),
        active=np.ones(3, bool),
        V=1.0,
        independence=1.0,
        singular=False,
        stalled=False,
        neighbours_heard=n - 1,
        max_age=0.0,
        saturated=False,
        sigma_o=-1.0,
        stamp=time.time(),
    )
    return {
        "tick": len(encode(Tick(tick=1, t=0.1, live=np.ones(n, bool), stamp=time.time()))),
        "state": len(encode(state)),
        "pose": len(encode(Pose(robot_id=1, tick=1, t=0.1, position=np.ones(2), stamp=time.time()))),
        "command": len(encode(command)),
    }


def bench_raw(
    n: int, ticks: int, warmup: int, topology: str = "peer", timing: Timing = DEFAULT_TIMING
) -> dict[str, Any]:
    """The raw Zenoh baseline with ``n`` robot processes for ``ticks`` ticks (``timing``: its lease)."""
    import multiprocessing

    results = multiprocessing.get_context("fork").Queue()
    run = new_run_id()
    sizes = message_sizes(n)
    with Swarm(run_id=run, topology=topology) as swarm:
        if topology == "router":
            swarm.start_router()
        net = (swarm.endpoint(), topology, timing.lease_s, run)
        world = swarm.start_target("world", _raw_world, (*net, n, ticks, sizes, results))
        for i in range(n):
            swarm.start_target(f"robot {i}", _raw_agent, (*net, i, n, sizes))
        sampler = ProcessSampler({name: c.pid for name, c in swarm.children.items()})
        _watch(_child_running(world), sampler, timeout_s=600 + mesh_timeout_s(n))
        out = results.get(timeout=10)
    if "error" in out:
        raise RuntimeError(f"raw baseline: {out['error']}")
    return {
        "ticks_per_s": _steady_rate(out["tick_wall_s"], warmup),
        "join_s": out["join_s"],
        **_cpu_figures(sampler, ticks, out["clock_origin_s"], out["tick_wall_s"], warmup),
        "message_bytes": sizes,
    }


@contextlib.contextmanager
def _launched(argv: list[str], out: Path, start_timeout_s: float = 120.0):
    """Run the launcher ``argv`` (writing its run to ``out``); yield it and its children's pids (from its
    ``launch.json``) once all are started. A launcher still running on the way out is interrupted like
    Ctrl-C (it stops its swarm), then killed; one that failed raises with the end of its stderr."""
    manifest = out / "launch.json"
    with tempfile.TemporaryFile("w+") as stderr:
        launcher = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=stderr)
        try:
            deadline = time.monotonic() + start_timeout_s
            while not manifest.exists() and launcher.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            started = manifest.exists()
            if started:
                yield launcher, json.loads(manifest.read_text())["pids"]
        finally:
            interrupt(launcher, grace_s=60.0)
        if launcher.returncode != 0 or not started:
            stderr.seek(0)
            raise RuntimeError(f"launch exited with code {launcher.returncode}: {stderr.read()[-2000:]}")


def bench_lockstep(
    n: int, ticks: int, warmup: int, topology: str = "peer", settings=(), timing: Timing = DEFAULT_TIMING
) -> dict[str, Any]:
    """The real swarm with ``n`` robots for ``ticks`` ticks, started as users start it: ``nsb-swarm launch``
    in a process of its own, whose world and robot processes (forked from it) are measured."""
    from nsb_swarm.world.scenario import load_case

    overrides = {"robots.count": n, **dict(settings)}
    horizon = ticks * load_case("a", overrides=overrides).dt
    sets = [f"--set=robots.count={n}", f"--set=run.horizon={horizon!r}"]
    sets += [f"--set={key}={json.dumps(value)}" for key, value in settings]
    timing_flags = ["--lease", str(timing.lease_s), "--retransmit", str(timing.retransmit_s)]
    timing_flags += ["--deadline", str(timing.deadline_s), "--pose-deadline", str(timing.pose_deadline_s)]
    with tempfile.TemporaryDirectory() as out:
        argv = [sys.executable, "-m", "nsb_swarm.deploy.cli", "launch", "--case", "a", *sets, "--out", out]
        argv += ["--topology", topology, "--join-timeout", "120", *timing_flags, "--quiet"]
        with _launched(argv, Path(out)) as (launcher, pids):
            sampler = ProcessSampler(pids)
            _watch(_popen_running(launcher), sampler, timeout_s=900)
        network = json.loads((Path(out) / "world.json").read_text())
    reports = [robot["pose.received"] for robot in network["robots"].values()]
    poses_heard = float(np.mean(reports)) * n / ticks if reports else float("nan")
    stamps = network["tick_wall_s"]
    return {
        "ticks_per_s": _steady_rate(stamps, warmup),
        "join_s": network["join_s"],
        "ready_s": network["join_s"] + (stamps[1] - stamps[0] if len(stamps) > 1 else float("nan")),
        "deadline_misses": network["deadline_misses"],
        **_cpu_figures(sampler, ticks, network["clock_origin_s"], stamps, warmup),
        "messages_per_tick": {
            "sent": n + 1 + n + n,  # tick + states + poses + commands
            # tick to N, N states, the poses the robots heard (N (N-1) when all hear all), N commands
            "delivered": n + n + poses_heard + n,
            "poses_heard": poses_heard,
        },
        "world_streams": network["streams"],
    }


def run(args) -> int:
    """The ``bench swarm`` command: print a table and write JSON."""
    from nsb_swarm.world.metrics import json_safe

    too_short = [n for n in args.robots if _ticks(n, args) <= args.warmup + 1]
    if too_short:
        print(
            f"nsb-swarm bench swarm: --ticks must be more than --warmup + 1 ({args.warmup + 1}): the rate "
            "is measured after the warm-up",
            file=sys.stderr,
        )
        return 2
    results: dict[str, Any] = {"machine": describe_machine(), "sizes": {}}
    print(f"machine: {results['machine']['cpu']}, {results['machine']['cores']} cores", flush=True)
    for n in args.robots:
        results["sizes"][str(n)] = _measure_size(n, _ticks(n, args), args)
        # After every size, so nothing is lost; a figure that could not be measured is null (strict JSON).
        Path(args.out).write_text(json.dumps(json_safe(results), indent=2, allow_nan=False))
    print(f"wrote {args.out}")
    return 0


def _ticks(n: int, args) -> int:
    """Ticks per run at N = n: ``--ticks``, else max(60, 6000 / n)."""
    return args.ticks or max(60, int(6000 / n))


SWARM_RUNS = ("swarm", "compact")
"""The swarm runs of a round: all-to-all, and (unless --no-compact) with a compact-support mu."""

RATIO_KEYS = {"swarm": "ratio", "compact": "compact_ratio"}
"""Where a size's row keeps the median, over its rounds, of each swarm's rate over the baseline's."""


def _measure_size(n: int, ticks: int, args) -> dict[str, Any]:
    """``args.rounds`` rounds at N = n, each the baseline and then the swarms, and the baseline once more
    at the end. This machine's load moves both rates by a fifth within minutes, so each swarm run is
    compared with the baseline runs just before and after it (their mean), and the size's figures are
    the medians over the rounds; the row keeps every run."""
    topology, timing = topology_for(n, args.topology), timing_for(n)
    row: dict[str, Any] = {"ticks": ticks, "topology": topology, "timing": dataclasses.asdict(timing)}
    row["rounds"] = args.rounds
    measures = {
        "raw": lambda: bench_raw(n, ticks, args.warmup, topology, timing),
        "swarm": lambda: bench_lockstep(n, ticks, args.warmup, topology, timing=timing),
        "compact": lambda: bench_lockstep(n, ticks, args.warmup, topology, COMPACT_MU, timing),
    }
    names = list(SWARM_RUNS) if args.compact else ["swarm"]
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in ["raw", *names]}
    for k in range(args.rounds + 1):
        for name in ["raw", *names] if k < args.rounds else ["raw"]:
            runs[name].append(_measured(n, name, measures[name]))
    row.update(runs)
    row.update(_summary(runs))
    lines = [_row(n, row)]
    if "compact_ratio" in row and "swarm_ticks_per_s" in row:
        lines.append(_compact_row(n, row))
    lines.append(_threads_row(n, row))
    if any(UNSAMPLED in line for line in lines):
        lines.append(
            f"N={n:4d}  {UNSAMPLED}: not sampled, the runs' steady part (the ticks after the warm-up) was "
            f"too short for two CPU samples (a process's every {ProcessSampler.PERIOD_S:g} s, its threads' "
            f"every {ProcessSampler.MEMORY_PERIOD_S:g} s): give more --ticks"
        )
    print("\n".join(lines), flush=True)
    return row


def _measured(n: int, name: str, measure) -> dict[str, Any]:
    """One run's figures, or (a run that cannot be measured here) why not: the others still are."""
    try:
        return measure()
    except MEASUREMENT_ERRORS as error:
        failed = {"error": f"{type(error).__name__}: {error}"}
        print(f"N={n:4d}  {name} not measured: {failed['error']}", flush=True)
        return failed


def _summary(runs: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Medians of a size's runs: each swarm's rate, the baseline's, and each swarm's ratios round by
    round (a round's ratio needs its swarm run and at least one of the baseline runs around it)."""
    summary: dict[str, Any] = {}
    raw = _rates(runs["raw"])
    if raw:
        summary["raw_ticks_per_s"] = float(np.median(raw))
    for name in SWARM_RUNS:
        if name not in runs:
            continue
        rates = _rates(runs[name])
        if rates:
            summary[f"{name}_ticks_per_s"] = float(np.median(rates))
        ratios = _round_ratios(runs[name], runs["raw"])
        summary[f"{RATIO_KEYS[name]}s"] = ratios
        known = [ratio for ratio in ratios if ratio is not None]
        if known:
            summary[RATIO_KEYS[name]] = float(np.median(known))
    return summary


def _rates(runs: list[dict[str, Any]]) -> list[float]:
    """The rates of the runs that could be measured, ticks/s."""
    return [run["ticks_per_s"] for run in runs if "ticks_per_s" in run]


def _round_ratios(swarm: list[dict[str, Any]], raw: list[dict[str, Any]]) -> list[float | None]:
    """Round k's swarm rate over the mean of baseline runs k and k + 1 (None where not measured)."""
    ratios: list[float | None] = []
    for k, run in enumerate(swarm):
        around = _rates(raw[k : k + 2])
        measured = "ticks_per_s" in run and around
        ratios.append(run["ticks_per_s"] / float(np.mean(around)) if measured else None)
    return ratios


MEASUREMENT_ERRORS = (TimeoutError, RuntimeError, OSError, queue.Empty)
"""What a run that could not be measured raises (a mesh that did not form, a run past its time)."""


def _agents(runs: list[dict[str, Any]]) -> dict[str, float]:
    """Per-robot CPU and memory over the measured runs: mean of the means, highest of the highs."""
    measured = [run["agents"] for run in runs if "agents" in run]
    return {
        "cpu_ms_per_tick_mean": float(np.mean([a["cpu_ms_per_tick_mean"] for a in measured])),
        "cpu_ms_per_tick_steady_mean": _finite_mean([a["cpu_ms_per_tick_steady_mean"] for a in measured]),
        "rss_mb_mean": float(np.mean([a["rss_mb_mean"] for a in measured])),
        "rss_mb_max": float(max(a["rss_mb_max"] for a in measured)),
        "uss_mb_mean": float(np.mean([a["uss_mb_mean"] for a in measured])),
    }


def _spread(values: list[float | None]) -> str:
    known = [value for value in values if value is not None]
    return f"{min(known):.2f}-{max(known):.2f}" if known else "n/a"


def _row(n: int, row: dict) -> str:
    swarm = [run for run in row["swarm"] if "ticks_per_s" in run]
    raw = f"raw {row['raw_ticks_per_s']:.1f}" if "raw_ticks_per_s" in row else "raw not measured"
    if not swarm:
        return f"N={n:4d}  swarm not measured  {raw}"
    ratio = f"ratio {row['ratio']:.2f} ({_spread(row['ratios'])})" if "ratio" in row else "ratio n/a"
    agents = _agents(swarm)
    world, router = (
        _finite_mean([run[f"{name}_cpu_ms_per_tick_steady"] for run in swarm]) for name in ("world", "router")
    )
    services = f"world {_ms(world)}" + (f", router {_ms(router)}" if math.isfinite(router) else "")
    joins = [run["join_s"] for run in swarm]
    return (
        f"N={n:4d}  swarm {row['swarm_ticks_per_s']:7.1f}  {raw} ticks/s  {ratio}  "
        f"join {max(joins):.2f} s  agent CPU {_ms(agents['cpu_ms_per_tick_steady_mean'])} ms/tick steady "
        f"({agents['cpu_ms_per_tick_mean']:.2f} with start-up), {services}  "
        f"RSS {agents['rss_mb_mean']:.0f} MB (max {agents['rss_mb_max']:.0f}, USS "
        f"{agents['uss_mb_mean']:.0f})  deliveries/tick {swarm[0]['messages_per_tick']['delivered']:.0f}"
        f" (poses heard {swarm[0]['messages_per_tick']['poses_heard']:.0f})"
        f"  (medians of {row['rounds']} rounds)"
    )


def _thread_means(runs: list[dict[str, Any]]) -> dict[str, float]:
    """Each thread group's steady CPU per robot and tick, ms, averaged over the runs that measured it."""
    means = {}
    for group in THREAD_GROUPS:
        values = [run["agents"]["threads_ms_per_tick_steady_mean"][group] for run in runs if "agents" in run]
        means[group] = _finite_mean(values)
    return means


def _mean(values: list[float]) -> float:
    """The mean, nan for none."""
    return float(np.mean(values)) if values else float("nan")


def _finite_mean(values: list[float]) -> float:
    """The mean of the values that were measured (not nan), nan for none."""
    return _mean([value for value in values if math.isfinite(value)])


def _threads_row(n: int, row: dict) -> str:
    swarm, raw = _thread_means(row["swarm"]), _thread_means(row["raw"])
    parts = [f"{group} {_ms(swarm[group])} (raw {_ms(raw[group])})" for group in THREAD_GROUPS]
    return f"N={n:4d}  robot CPU by thread, ms/tick steady: " + ", ".join(parts)


UNSAMPLED = "n/a*"
"""What the table prints for a CPU figure the runs were too short to sample (a footnote says so)."""


def _ms(value: float) -> str:
    """A CPU figure for the table; ``UNSAMPLED`` where the run was too short to sample it."""
    return f"{value:.2f}" if math.isfinite(value) else UNSAMPLED


def _compact_row(n: int, row: dict) -> str:
    compact = [run for run in row["compact"] if "ticks_per_s" in run]
    speedup = row["compact_ticks_per_s"] / row["swarm_ticks_per_s"]
    heard = compact[0]["messages_per_tick"]["poses_heard"]
    all_heard = next(run for run in row["swarm"] if "ticks_per_s" in run)["messages_per_tick"]["poses_heard"]
    return (
        f"N={n:4d}  compact-support mu: {row['compact_ticks_per_s']:7.1f} ticks/s (x{speedup:.2f} vs "
        f"all-to-all, {row['compact_ratio']:.2f} of raw, {_spread(row['compact_ratios'])})  "
        f"poses heard/tick {heard:.0f} vs {all_heard:.0f}"
    )


def add_arguments(parser) -> None:
    """Flags of ``bench swarm``."""
    parser.add_argument(
        "--robots",
        type=int,
        nargs="+",
        default=list(DEFAULT_SIZES),
        metavar="N",
        help=f"swarm sizes to measure (default: {' '.join(map(str, DEFAULT_SIZES))})",
    )
    parser.add_argument(
        "--ticks", type=counting_from(1), metavar="K", help="ticks per run (default: max(60, 6000 / N))"
    )
    parser.add_argument(
        "--warmup",
        type=counting_from(0),
        default=10,
        metavar="W",
        help="ticks excluded from the rate (start-up, mesh forming; default 10)",
    )
    parser.add_argument(
        "--topology",
        choices=TOPOLOGY_CHOICES,
        default="auto",
        help=f"topology of every run of a size, baseline included (default {AUTO_TOPOLOGY})",
    )
    parser.add_argument(
        "--rounds",
        type=counting_from(1),
        default=3,
        metavar="R",
        help="rounds per size (baseline, then the swarms), the figures being their medians (default 3)",
    )
    parser.add_argument(
        "--no-compact",
        dest="compact",
        action="store_false",
        help="skip the runs with a compact-support mu (neighbourhoods by key expression)",
    )
    parser.add_argument(
        "--out",
        default="bench-swarm.json",
        metavar="FILE",
        help="JSON results file (default bench-swarm.json)",
    )


if __name__ == "__main__":  # pragma: no cover
    import argparse

    parser = argparse.ArgumentParser(description=__doc__)
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
