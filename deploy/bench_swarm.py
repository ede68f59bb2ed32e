"""``nsb-swarm bench swarm``: lockstep ticks per second of the distributed swarm, and a raw Zenoh baseline
that moves the same messages per tick between the same number of processes with no control logic.

Per tick both move: one tick announcement (heard by N robots), N sensed states, N poses each heard by
the N-1 others, and N commands. The baseline's payloads have the sizes of the swarm's encoded messages
but are neither built nor validated; its robots wait for the same barrier (all N-1 poses) and its world
for all N commands. The swarm's overhead is the ratio of the two rates.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import struct
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from nsb_swarm.deploy.launch import (
    AUTO_TOPOLOGY,
    DEFAULT_TIMING,
    TOPOLOGY_CHOICES,
    Swarm,
    Timing,
    new_run_id,
    timing_for,
    topology_for,
)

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
    try:
        with _raw_session(True, endpoint, topology, lease_s) as session:
            session.declare_subscriber(
                f"raw/{run}/robot/*/command", lambda s: inbox.put(s.payload.to_bytes())
            )
            joined: set[str] = set()
            session.liveliness().declare_subscriber(f"raw/{run}/ready/*", _membership(joined), history=True)
            try:
                results.put(_raw_ticks(session, run, n, ticks, sizes, inbox, joined))
            finally:
                _stop_all(session, f"raw/{run}/stop", joined)
        results.close()
        results.join_thread()  # the queue's feeder thread must flush before os._exit
    finally:
        os._exit(0)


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
    return {"join_s": join_s, "tick_wall_s": [s - stamps[0] for s in stamps]}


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

    Memory is read at most every ``MEMORY_PERIOD_S``: reading a process's unique memory parses its
    smaps, about 0.2 ms of CPU taken from the swarm being measured, per process and sample.
    """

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
        for name, proc in self.procs.items():
            try:
                times = proc.cpu_times()
                self.cpu[name] = times.user + times.system
                if memory_due or name not in self.rss:
                    memory = proc.memory_full_info()
                    self.rss[name] = max(self.rss.get(name, 0), memory.rss)
                    self.uss[name] = max(self.uss.get(name, 0), memory.uss)
            except psutil.Error:
                continue


def _watch(swarm: Swarm, world, sampler: ProcessSampler, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while world.process.is_alive():
        if time.monotonic() > deadline:
            raise TimeoutError(f"the run did not finish within {timeout_s} s")
        sampler.sample()
        world.process.join(0.25)


def _steady_rate(tick_wall_s: list[float], warmup: int) -> float:
    """Ticks per second after the first ``warmup`` ticks (start-up and mesh forming excluded)."""
    stamps = np.asarray(tick_wall_s)
    if len(stamps) <= warmup + 1:
        return float("nan")
    return (len(stamps) - 1 - warmup) / (stamps[-1] - stamps[warmup])


def _per_agent(sampler: ProcessSampler, prefix: str, ticks: int) -> dict[str, float]:
    names = [name for name in sampler.cpu if name.startswith(prefix)]
    cpu = np.array([sampler.cpu[name] for name in names])
    rss = np.array([sampler.rss[name] for name in names]) / 2**20
    uss = np.array([sampler.uss[name] for name in names]) / 2**20
    return {
        "cpu_s_mean": float(cpu.mean()),
        "cpu_ms_per_tick_mean": float(cpu.mean() / ticks * 1e3),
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
        _watch(swarm, world, sampler, timeout_s=600 + mesh_timeout_s(n))
        out = results.get(timeout=10)
    if "error" in out:
        raise RuntimeError(f"raw baseline: {out['error']}")
    return {
        "ticks_per_s": _steady_rate(out["tick_wall_s"], warmup),
        "join_s": out["join_s"],
        "agents": _per_agent(sampler, "robot", ticks),
        "message_bytes": sizes,
    }


def bench_lockstep(
    n: int, ticks: int, warmup: int, topology: str = "peer", settings=(), timing: Timing = DEFAULT_TIMING
) -> dict[str, Any]:
    """The real swarm (launcher, world and robot processes) with ``n`` robots for ``ticks`` ticks."""
    from nsb_swarm.world.scenario import load_case

    overrides = {"robots.count": n, **dict(settings)}
    scenario = load_case("a", overrides=overrides)
    horizon = ticks * scenario.dt
    sets = [f"--set=robots.count={n}", f"--set=run.horizon={horizon!r}"]
    sets += [f"--set={key}={json.dumps(value)}" for key, value in settings]
    common = ["--lease", str(timing.lease_s), "--retransmit", str(timing.retransmit_s)]
    with tempfile.TemporaryDirectory() as out, Swarm(topology=topology, extra=common) as swarm:
        if topology == "router":
            swarm.start_router()
        world_args = ["--out", out, "--join-timeout", "120", "--deadline", str(timing.deadline_s)]
        world = swarm.start_world(["--case", "a", *sets], world_args)
        for i in range(n):
            swarm.start_agent(i, ["--pose-deadline", str(timing.deadline_s)])
        sampler = ProcessSampler({name: c.pid for name, c in swarm.children.items()})
        _watch(swarm, world, sampler, timeout_s=900)
        network = json.loads((Path(out) / "world.json").read_text())
    reports = [robot["pose.received"] for robot in network["robots"].values()]
    poses_heard = float(np.mean(reports)) * n / ticks if reports else float("nan")
    stamps = network["tick_wall_s"]
    return {
        "ticks_per_s": _steady_rate(stamps, warmup),
        "join_s": network["join_s"],
        "ready_s": network["join_s"] + (stamps[1] - stamps[0] if len(stamps) > 1 else float("nan")),
        "deadline_misses": network["deadline_misses"],
        "agents": _per_agent(sampler, "robot", ticks),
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
    results: dict[str, Any] = {"machine": describe_machine(), "sizes": {}}
    print(f"machine: {results['machine']['cpu']}, {results['machine']['cores']} cores", flush=True)
    for n in args.robots:
        ticks = args.ticks or max(60, int(6000 / n))
        results["sizes"][str(n)] = _measure_size(n, ticks, args)
        Path(args.out).write_text(json.dumps(results, indent=2))  # after every size: nothing is lost
    print(f"wrote {args.out}")
    return 0


def _measure_size(n: int, ticks: int, args) -> dict[str, Any]:
    """The baseline, the all-to-all swarm, (unless --no-compact) the compact-support swarm and the
    baseline again at N = n; the ratios are taken against the mean of the two baselines."""
    topology, timing = topology_for(n, args.topology), timing_for(n)
    row: dict[str, Any] = {"ticks": ticks, "topology": topology, "timing": dataclasses.asdict(timing)}

    def raw() -> dict[str, Any]:
        return bench_raw(n, ticks, args.warmup, topology, timing)

    runs = {"raw": raw, "swarm": lambda: bench_lockstep(n, ticks, args.warmup, topology, timing=timing)}
    if args.compact:
        runs["compact"] = lambda: bench_lockstep(n, ticks, args.warmup, topology, COMPACT_MU, timing)
    runs["raw_after"] = raw
    for name, measure in runs.items():
        try:
            row[name] = measure()
        except MEASUREMENT_ERRORS as error:
            # a run that cannot be measured here is reported as such, and the others still are
            row[name] = {"error": f"{type(error).__name__}: {error}"}
            print(f"N={n:4d}  {name} not measured: {row[name]['error']}", flush=True)
    baselines = _baselines(row)
    if baselines:
        row["raw_ticks_per_s"] = float(np.mean(baselines))
    for name in ("swarm", "compact"):
        if "ticks_per_s" in row.get(name, {}) and baselines:
            row[RATIO_KEYS[name]] = row[name]["ticks_per_s"] / row["raw_ticks_per_s"]
    print(_row(n, row), flush=True)
    if "compact_ratio" in row:
        print(_compact_row(n, row), flush=True)
    return row


RATIO_KEYS = {"swarm": "ratio", "compact": "compact_ratio"}
"""Where a row keeps each swarm's rate over the baseline's (``raw_ticks_per_s``)."""

BASELINE_RUNS = ("raw", "raw_after")
"""The baseline runs of a size, before and after the swarms': this machine's load moves the baseline
more than the swarm (by a fifth between two runs an hour apart), so the ratio uses their mean and the
row keeps both."""


def _baselines(row: dict) -> list[float]:
    """The rates of the baseline runs of ``row`` that could be measured, ticks/s."""
    return [row[name]["ticks_per_s"] for name in BASELINE_RUNS if "ticks_per_s" in row.get(name, {})]


MEASUREMENT_ERRORS = (TimeoutError, RuntimeError, OSError, queue.Empty)
"""What a run that could not be measured raises (a mesh that did not form, a run past its time)."""


def _row(n: int, row: dict) -> str:
    s, baselines = row["swarm"], _baselines(row)
    rates = " / ".join(f"{rate:.1f}" for rate in baselines)
    raw = f"raw {rates} ticks/s" if baselines else "raw not measured"
    if "error" in s:
        return f"N={n:4d}  swarm not measured  {raw}"
    ratio = f"ratio {row['ratio']:.2f}" if "ratio" in row else "ratio n/a"
    return (
        f"N={n:4d}  swarm {s['ticks_per_s']:7.1f} ticks/s  {raw}  "
        f"{ratio}  join {s['join_s']:.2f} s  "
        f"agent CPU {s['agents']['cpu_ms_per_tick_mean']:.2f} ms/tick  "
        f"RSS {s['agents']['rss_mb_mean']:.0f} MB (USS {s['agents']['uss_mb_mean']:.0f} MB)  "
        f"deliveries/tick {s['messages_per_tick']['delivered']}"
    )


def _compact_row(n: int, row: dict) -> str:
    c, s = row["compact"], row["swarm"]
    speedup = c["ticks_per_s"] / s["ticks_per_s"]
    return (
        f"N={n:4d}  compact-support mu: {c['ticks_per_s']:7.1f} ticks/s (x{speedup:.2f} vs all-to-all, "
        f"{row['compact_ratio']:.2f} of raw)  poses heard/tick "
        f"{c['messages_per_tick']['poses_heard']:.0f} vs {s['messages_per_tick']['poses_heard']:.0f}"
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
    parser.add_argument("--ticks", type=int, metavar="K", help="ticks per run (default: max(60, 6000 / N))")
    parser.add_argument(
        "--warmup",
        type=int,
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
