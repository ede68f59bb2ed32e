"""The distributed swarm's commands: ``agent`` (one robot), ``world``, ``router`` and ``launch`` (all of them
on loopback, supervised)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from nsb_swarm.deploy.launch import (
    AUTO_TOPOLOGY,
    BIG_SWARM_TIMING,
    DEFAULT_TIMING,
    PEER_MESH_MAX,
    STOP_SIGNALS,
    TOPOLOGY_CHOICES,
    pose_deadline_for,
)
from nsb_swarm.deploy.processes import DEFAULT_EVENT_LOOP, EVENT_LOOPS, SIGNALS, WORLD_FILE
from nsb_swarm.deploy.scenario_args import add_scenario_arguments, scenario_argv, scenario_from_args
from nsb_swarm.protocol.config import counting_from, positive_float
from nsb_swarm.world.progress import after_status

CLOCKS = ("lockstep", "realtime")


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    from nsb_swarm.protocol.config import add_zenoh_arguments

    parser.add_argument(
        "--run",
        required=True,
        type=key_chunk,
        metavar="RUN_ID",
        help="the run id: a key chunk shared by the world and its robots, so that runs never hear each other",
    )
    parser.add_argument(
        "--prefix", default="nsb", type=key_chunk, help="first chunk of every key (default: nsb)"
    )
    parser.add_argument(
        "--clock",
        choices=CLOCKS,
        default="lockstep",
        help="lockstep: one barrier per tick, reproduces the reference simulator exactly; "
        "realtime: fixed-rate world, robots compute on the latest data, after a first tick played as in "
        "lockstep (default: lockstep)",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log every membership change")
    add_event_loop_argument(parser)
    add_zenoh_arguments(parser)


def add_event_loop_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--event-loop`` (read it back as ``args.event_loop``)."""
    parser.add_argument(
        "--event-loop",
        choices=EVENT_LOOPS,
        default=DEFAULT_EVENT_LOOP,
        help="the process's event loop: uvloop (faster) or the standard library's asyncio "
        f"(default {DEFAULT_EVENT_LOOP})",
    )


def add_parsers(subparsers: Any) -> None:
    """Add ``agent``, ``world``, ``router`` and ``launch`` to the ``nsb-swarm`` command."""
    agent = subparsers.add_parser(
        "agent",
        help="run one robot process",
        description="One robot: fetches the scenario from the world, publishes its pose, listens to its "
        "neighbours and sends its NSB velocity every tick. Exits when the world stops the swarm, on "
        "SIGTERM/SIGINT (exit code 0), or when the world has been gone for --world-timeout seconds "
        "(exit code 1, saying so).",
    )
    agent.add_argument("--id", type=counting_from(0), required=True, metavar="I", help="robot id, 0 <= I < N")
    agent.add_argument(
        "--pose-deadline",
        type=positive_float,
        default=DEFAULT_TIMING.pose_deadline_s,
        metavar="S",
        help="lockstep: longest wait for the neighbours' poses of a tick, s (default "
        f"{DEFAULT_TIMING.pose_deadline_s:g}: keep it below the world's --deadline, "
        f"{DEFAULT_TIMING.deadline_s:g} by default, so that a robot answers in time when a neighbour stalls)",
    )
    agent.add_argument(
        "--first-tick-pose-deadline",
        type=positive_float,
        default=10.0,
        metavar="S",
        help="the same for the first tick of a world, while the links between robots still form (lockstep "
        "and realtime; never shorter than --pose-deadline), s (default 10: half the world's "
        "--first-tick-deadline)",
    )
    agent.add_argument(
        "--startup-timeout",
        type=positive_float,
        default=30.0,
        metavar="S",
        help="longest wait for the world's scenario, s (default 30)",
    )
    agent.add_argument(
        "--world-timeout",
        type=positive_float,
        default=30.0,
        metavar="S",
        help="give up this long after the world has gone, s (default 30)",
    )
    _add_retransmit(agent, "re-publish the own pose and ask for missing neighbours' poses")
    _add_faults(agent, "the message, sensing and actuation faults that name this robot")
    _add_run_arguments(agent)
    agent.set_defaults(func=run_agent_command)

    world = subparsers.add_parser(
        "world",
        help="run the world process",
        description="The world: serves the scenario, waits for the robots, runs the ticks, integrates, "
        "records and writes the run directory (same layout as simulate, plus world.json), then prints "
        "simulate's summary of the run.",
    )
    add_scenario_arguments(world)
    world.add_argument("--out", metavar="DIR", help="run directory to write at the end")
    _add_world_timing(world, "send the state again to each robot whose command has not come")
    world.add_argument("--progress", action="store_true", help="show tick, live robots, robots arrived")
    add_live_argument(world)
    _add_faults(
        world, "the message faults that target the world; every fault is logged as it starts and ends"
    )
    _add_tick_file(world)
    world.add_argument(
        "--resume",
        action="store_true",
        help="take up the run a crashed world left in --out: its run.mcap is kept as run.<k>.mcap, its "
        "ticks are copied into a new run.mcap and the run goes on from the next tick",
    )
    _add_run_arguments(world)
    world.set_defaults(func=run_world_command)

    router = subparsers.add_parser(
        "router",
        help="run a Zenoh router session",
        description="A Zenoh session in router mode (for client topologies and "
        "for joining hosts), whatever a --config file's mode (a --cfg mode:... would still win); serves "
        "until SIGTERM or SIGINT.",
    )
    from nsb_swarm.protocol.config import add_zenoh_arguments

    add_event_loop_argument(router)
    add_zenoh_arguments(router, with_mode=False)
    router.add_argument("--quiet", action="store_true", help="do not say where it listens")
    router.set_defaults(func=run_router_command, mode="router")

    launch = subparsers.add_parser(
        "launch",
        help="launch a whole swarm on loopback",
        description="Start one world and N robot processes (and a router with --topology router) on "
        "127.0.0.1 with free ports, show progress, supervise them (a child that dies is reported; Ctrl-C "
        "stops everything cleanly) and write the run directory.",
    )
    add_scenario_arguments(launch)
    launch.add_argument("--out", required=True, metavar="DIR", help="run directory to write")
    launch.add_argument(
        "--topology",
        choices=TOPOLOGY_CHOICES,
        default="auto",
        help="peer: robots connect to the world and mesh by gossip; router: everyone is a "
        f"client of one router process (default {AUTO_TOPOLOGY})",
    )
    launch.add_argument(
        "--mode",
        "--clock",
        dest="mode",
        choices=CLOCKS,
        default="lockstep",
        help="lockstep or realtime (the world's and agents' --clock, see `world --help`; default: lockstep)",
    )
    _add_world_timing(
        launch,
        "the world sends the state again to robots whose command has not come, and the robots "
        "re-publish their pose and ask for the missing ones",
        by_size=True,
    )
    launch.add_argument(
        "--lease",
        type=positive_float,
        metavar="S",
        help="Zenoh transport lease of every process: a hung process is noticed after it, s "
        f"({_by_size('lease_s')})",
    )
    launch.add_argument(
        "--pose-deadline",
        type=positive_float,
        metavar="S",
        help="lockstep: each robot's longest wait for its neighbours' poses of a tick, s (default half "
        "of --deadline, so that the others answer in time when one robot stalls)",
    )
    launch.add_argument(
        "--run", type=key_chunk, metavar="RUN_ID", help="run id (default: a fresh random one)"
    )
    add_event_loop_argument(launch)
    launch.add_argument("--quiet", action="store_true", help="no progress line")
    add_live_argument(launch)
    _add_faults(launch, "given to the world and every robot (process faults are not applied by launch)")
    _add_tick_file(launch, " (the world's)")
    launch.set_defaults(func=run_launch_command)


def _add_tick_file(parser: argparse.ArgumentParser, whose: str = "") -> None:
    parser.add_argument(
        "--tick-file",
        metavar="PATH",
        help=f'keep PATH holding {{"tick", "t", "wall"}} of the current tick{whose} (rewritten atomically, '
        "at most every 20 ms), for tools that follow simulated time without a Zenoh session",
    )


def add_live_argument(parser: argparse.ArgumentParser, what: str = "the running swarm") -> None:
    """``--live [PORT]``: serve ``what`` to Foxglove over WebSocket on 127.0.0.1 (default port 8765)."""
    parser.add_argument(
        "--live",
        type=counting_from(1, 65535),
        nargs="?",
        const=8765,
        metavar="PORT",
        help=f"serve {what} to Foxglove over WebSocket on 127.0.0.1:PORT (default 8765)",
    )


def _add_faults(parser: argparse.ArgumentParser, which: str) -> None:
    parser.add_argument(
        "--faults",
        metavar="FILE",
        help=f"a resolved fault schedule (JSON, as the experiment runner writes it): {which}",
    )


def _by_size(name: str) -> str:
    """The help text of a timing flag that ``launch`` sets by swarm size (``Timing`` field ``name``)."""
    small, big = getattr(DEFAULT_TIMING, name), getattr(BIG_SWARM_TIMING, name)
    return f"default {small:g} up to {PEER_MESH_MAX} robots, {big:g} above"


def _add_retransmit(parser: argparse.ArgumentParser, what: str, by_size: bool = False) -> None:
    parser.add_argument(
        "--retransmit",
        type=positive_float,
        default=None if by_size else DEFAULT_TIMING.retransmit_s,
        metavar="S",
        help=f"lockstep: while waiting, {what} after a retry delay of twice the usual tick, at least "
        f"this long and backing off, s ({_by_size('retransmit_s') if by_size else 'default 0.1'})",
    )


def _add_world_timing(parser: argparse.ArgumentParser, retransmit: str, by_size: bool = False) -> None:
    parser.add_argument(
        "--join-timeout",
        type=positive_float,
        default=30.0,
        metavar="S",
        help="longest wait for every robot to join, s (default 30)",
    )
    parser.add_argument(
        "--deadline",
        type=positive_float,
        default=None if by_size else DEFAULT_TIMING.deadline_s,
        metavar="S",
        help="lockstep: longest wait for the commands of one tick, s "
        f"({_by_size('deadline_s') if by_size else 'default 2'})",
    )
    parser.add_argument(
        "--first-tick-deadline",
        type=positive_float,
        default=20.0,
        metavar="S",
        help="longest wait for the commands of the first tick the world plays, while the links between "
        "robots still form (lockstep and realtime; never shorter than --deadline), s (default 20)",
    )
    parser.add_argument(
        "--stop-timeout",
        type=positive_float,
        default=5.0,
        metavar="S",
        help="at the end, longest wait for the robots to leave once told to stop, s (default 5)",
    )
    parser.add_argument(
        "--realtime-factor",
        type=positive_float,
        default=1.0,
        metavar="F",
        help="realtime: simulated seconds per wall-clock second (default 1)",
    )
    _add_retransmit(parser, retransmit, by_size)


def _keys(args: argparse.Namespace):
    from nsb_swarm.protocol.keys import Keys

    return Keys(args.run, args.prefix)


def _logging(args: argparse.Namespace) -> None:
    import logging

    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )


def key_chunk(text: str) -> str:
    """An argparse type: a run id or prefix that can stand as one chunk of a Zenoh key."""
    from nsb_swarm.protocol.keys import validate_chunk

    try:
        return validate_chunk(text, "a key chunk")
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _faults(args: argparse.Namespace):
    """The seed and events of ``--faults``, or None without it.

    Raises:
        ScheduleError: the file cannot be used.
    """
    if not args.faults:
        return None
    from nsb_swarm.deploy.schedule import load_faults

    return load_faults(args.faults)


def run_agent_command(args: argparse.Namespace) -> int:
    """The ``agent`` command."""
    from nsb_swarm.agent.node import AgentOptions, RobotFaults
    from nsb_swarm.deploy.processes import run_agent
    from nsb_swarm.deploy.schedule import ScheduleError, robot_events
    from nsb_swarm.protocol.config import zenoh_config_from_args

    _logging(args)
    options = AgentOptions(
        robot_id=args.id,
        mode=args.clock,
        pose_deadline_s=args.pose_deadline,
        first_pose_deadline_s=args.first_tick_pose_deadline,
        retransmit_s=args.retransmit,
        startup_timeout_s=args.startup_timeout,
        world_timeout_s=args.world_timeout,
    )
    try:
        schedule = _faults(args)
    except ScheduleError as error:
        print(f"nsb-swarm agent: {error}", file=sys.stderr)
        return 2
    faults = None
    if schedule is not None:
        seed, events = schedule
        faults = RobotFaults(tuple(robot_events(events, args.id)), seed)
    return _with_zenoh(
        "agent",
        lambda: run_agent(zenoh_config_from_args(args), _keys(args), options, faults, args.event_loop),
    )


def run_world_command(args: argparse.Namespace) -> int:
    """The ``world`` command."""
    from nsb_swarm.deploy.processes import run_world
    from nsb_swarm.deploy.schedule import ScheduleError
    from nsb_swarm.protocol.config import zenoh_config_from_args
    from nsb_swarm.world.node import WorldOptions
    from nsb_swarm.world.scenario import ScenarioError

    _logging(args)
    try:
        scenario = scenario_from_args(args)
    except ScenarioError as error:
        print(f"nsb-swarm world: {error}", file=sys.stderr)
        return 2
    try:
        schedule = _faults(args)
    except ScheduleError as error:
        print(f"nsb-swarm world: {error}", file=sys.stderr)
        return 2
    if args.resume and not (args.out and (Path(args.out) / "run.mcap").exists()):
        print("nsb-swarm world: --resume needs --out DIR holding the run.mcap to resume", file=sys.stderr)
        return 2
    if problem := _tick_file_problem(args.tick_file):
        print(f"nsb-swarm world: {problem}", file=sys.stderr)
        return 2
    options = WorldOptions(
        mode=args.clock,
        join_timeout_s=args.join_timeout,
        command_deadline_s=args.deadline,
        first_tick_deadline_s=args.first_tick_deadline,
        stop_timeout_s=args.stop_timeout,
        retransmit_s=args.retransmit,
        realtime_factor=args.realtime_factor,
        progress=args.progress,
    )
    out = Path(args.out) if args.out else None
    return _with_zenoh(
        "world",
        lambda: run_world(
            zenoh_config_from_args(args),
            _keys(args),
            scenario,
            options,
            out,
            args.live,
            faults=_world_faults(schedule),
            tick_file=Path(args.tick_file) if args.tick_file else None,
            resume=args.resume,
            event_loop=args.event_loop,
        ),
    )


def _tick_file_problem(path: str | None) -> str:
    """Why ``--tick-file`` cannot be written ('' if it can, or is not given): its folder must exist and
    be writable, and the path must not be a folder."""
    if not path:
        return ""
    folder = Path(path).resolve().parent
    if not folder.is_dir():
        return f"--tick-file {path}: its folder does not exist"
    if Path(path).is_dir():
        return f"--tick-file {path}: is a folder"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"--tick-file {path}: cannot write in its folder"
    return ""


def _world_faults(schedule):
    if schedule is None:
        return None
    from nsb_swarm.deploy.schedule import world_events
    from nsb_swarm.world.node import WorldFaults

    seed, events = schedule
    return WorldFaults(events=tuple(events), applied=tuple(world_events(events)), seed=seed)


def run_router_command(args: argparse.Namespace) -> int:
    """The ``router`` command."""
    from nsb_swarm.deploy.processes import run_router
    from nsb_swarm.protocol.config import zenoh_config_from_args

    return _with_zenoh(
        "router", lambda: run_router(zenoh_config_from_args(args), args.event_loop, quiet=args.quiet)
    )


def _with_zenoh(command: str, run) -> int:
    """``run()``, or exit code 2 with one line when its Zenoh configuration or session cannot be made."""
    from nsb_swarm.protocol.config import ZenohSetupError

    try:
        return run()
    except ZenohSetupError as error:
        print(f"nsb-swarm {command}: {error}", file=sys.stderr)
        return 2


def run_launch_command(args: argparse.Namespace) -> int:
    """The ``launch`` command: returns the world's exit code (non-zero if the run did not complete)."""
    from nsb_swarm.deploy.launch import Swarm
    from nsb_swarm.world.scenario import ScenarioError

    try:
        scenario = scenario_from_args(args)
    except ScenarioError as error:
        print(f"nsb-swarm launch: {error}", file=sys.stderr)
        return 2
    problem = _unusable_launch(args, scenario.n_robots)
    if problem:
        print(f"nsb-swarm launch: {problem}", file=sys.stderr)
        return 2
    _fill_by_size(args, scenario.n_robots)
    world_args = [
        "--out",
        args.out,
        "--clock",
        args.mode,
        "--join-timeout",
        str(args.join_timeout),
        "--deadline",
        str(args.deadline),
        "--first-tick-deadline",
        str(args.first_tick_deadline),
        "--stop-timeout",
        str(args.stop_timeout),
        "--realtime-factor",
        str(args.realtime_factor),
        "--retransmit",
        str(args.retransmit),
    ]
    agent_args = ["--clock", args.mode, "--retransmit", str(args.retransmit)]
    agent_args += ["--pose-deadline", str(args.pose_deadline)]
    agent_args += ["--first-tick-pose-deadline", str(pose_deadline_for(args.first_tick_deadline))]
    if args.faults:
        world_args += ["--faults", args.faults]
        agent_args += ["--faults", args.faults]
    if not args.quiet:
        world_args.append("--progress")
    if args.live is not None:
        world_args += ["--live", str(args.live)]
    if args.tick_file:
        world_args += ["--tick-file", args.tick_file]
    started = time.monotonic()
    extra = ["--lease", str(args.lease), "--event-loop", args.event_loop]
    out = Path(args.out)
    with (
        StopSignals() as signals,
        launch_manifest(out) as manifest,
        Swarm(args.run, args.topology, extra) as swarm,
    ):
        try:
            if args.topology == "router":
                swarm.start_router()
            world = swarm.start_world(scenario_argv(args), world_args)
        except RuntimeError as error:  # the child has said why, or a signal stopped it first
            if signals.received:
                return 128 + signals.received[0]
            print(f"nsb-swarm launch: {error}", file=sys.stderr)
            return 1
        for i in range(scenario.n_robots):
            if signals.received:  # stopped while starting: the rest would only be stopped in turn
                break
            swarm.start_agent(i, agent_args)
        swarm.write_manifest(manifest)
        if not args.quiet and not signals.received:
            print(
                f"launcher: run {swarm.run_id}: world and {scenario.n_robots} robots started in "
                f"{time.monotonic() - started:.2f} s ({args.topology} topology, {args.mode})",
                file=sys.stderr,
            )
        code = _supervise(swarm, world, signals, out)
    if code == 0 and not args.quiet:
        print(f"launcher: run written to {args.out} in {time.monotonic() - started:.1f} s", file=sys.stderr)
    return code


def _unusable_launch(args: argparse.Namespace, n: int) -> str:
    """Why ``launch`` cannot run as asked ('' if it can): ``--out`` names a file, or the faults file is
    unusable or names robots beyond the swarm's ``n``. Process faults it holds are announced as skipped."""
    from nsb_swarm.deploy.schedule import ScheduleError
    from nsb_swarm.world.rundir import file_in_the_way

    if problem := file_in_the_way(args.out) or _tick_file_problem(args.tick_file):
        return problem
    try:
        schedule = _faults(args)
    except ScheduleError as error:
        return str(error)
    if schedule is None:
        return ""
    events = schedule[1]
    beyond = sorted({i for event in events for i in event.robot_ids if i >= n})
    if beyond:
        return f"{args.faults}: names robot(s) {beyond}, beyond this swarm's ids 0..{n - 1}"
    skipped = sorted({event.fault for event in events if event.category in ("process", "world", "kernel")})
    if skipped:
        print(
            f"launch: {args.faults}: {', '.join(skipped)} not applied (process faults need "
            "`nsb-swarm experiment`); message, sensing and actuation faults are",
            file=sys.stderr,
        )
    return ""


def _fill_by_size(args: argparse.Namespace, n: int) -> None:
    """Resolve ``--topology auto`` and every timing flag left unset for a swarm of ``n`` robots."""
    from nsb_swarm.deploy.launch import timing_for, topology_for

    args.topology = topology_for(n, args.topology)
    timing = timing_for(n)
    for flag, value in (
        ("lease", timing.lease_s),
        ("retransmit", timing.retransmit_s),
        ("deadline", timing.deadline_s),
    ):
        if getattr(args, flag) is None:
            setattr(args, flag, value)
    if args.pose_deadline is None:
        args.pose_deadline = pose_deadline_for(args.deadline)


class StopSignals:
    """SIGINT and SIGTERM as the launcher receives them, from before its first fork to its end: noted,
    never raised, so that none is lost in the fork's code or a library's hook (where an exception is
    swallowed, and the run went on to its end and exited 0); the launcher acts on them where it polls.
    A context manager: the handlers before are put back on the way out."""

    AGAIN_AFTER_S = 0.05
    """A signal counts as a second one (kill at once) only this long after the first: ``timeout`` and
    some service managers send one SIGTERM to the process and another to its group back to back."""

    def __init__(self) -> None:
        self.received: list[signal.Signals] = []
        self._times: list[float] = []
        self._before: dict[signal.Signals, Any] = {}

    def again(self) -> signal.Signals | None:
        """The signal that came as a second one, if any (see ``AGAIN_AFTER_S``)."""
        for sig, at in zip(self.received[1:], self._times[1:], strict=True):
            if at - self._times[0] >= self.AGAIN_AFTER_S:
                return sig
        return None

    def __enter__(self) -> StopSignals:
        for sig in sorted(STOP_SIGNALS):
            if signal.getsignal(sig) is not signal.SIG_IGN:  # ignored (a shell's background job): it stays so
                self._before[sig] = signal.signal(sig, self._note)
        return self

    def __exit__(self, *exc_info) -> None:
        for sig, handler in self._before.items():
            signal.signal(sig, handler)

    def _note(self, signum: int, frame) -> None:
        self.received.append(signal.Signals(signum))
        self._times.append(time.monotonic())


@contextlib.contextmanager
def launch_manifest(out: Path):
    """Yield the path of ``out/launch.json`` for the launcher to write; on the way out, if the world wrote
    nothing (``world.json`` and ``run.mcap`` unchanged: the swarm did not join, or it was stopped first),
    put back the launch.json that was there (or remove the new one), so that the directory keeps the run
    it held. A world that died mid-run leaves its recording (which ``world --resume`` takes up), and
    this launch.json beside it."""
    from nsb_swarm.deploy.processes import missing_folders, remove_if_empty

    manifest, written = out / "launch.json", (out / WORLD_FILE, out / "run.mcap")
    earlier = manifest.read_bytes() if manifest.is_file() else None
    earlier_run = [_file_stamp(path) for path in written]
    made = missing_folders(out)
    try:
        yield manifest
    finally:
        if [_file_stamp(path) for path in written] == earlier_run:
            if earlier is None:
                manifest.unlink(missing_ok=True)
            else:
                manifest.write_bytes(earlier)
            remove_if_empty(made)


def _file_stamp(path: Path) -> tuple[int, int] | None:
    """A file's (modification time in ns, size), None if there is none: whether it was written since."""
    return (path.stat().st_mtime_ns, path.stat().st_size) if path.is_file() else None


def _supervise(swarm, world, signals: StopSignals, out: Path) -> int:
    """Watch the children until the world ends, and return the launcher's exit code.

    Ctrl-C (SIGINT) or SIGTERM, even during start-up, lets the world write what it has, then stops all;
    the launcher exits once they have, with 128 + the signal's number (the run written so far: a script
    must not take it for a finished one), or 0 if the world had finished the run all the same. It waits
    for the world as long as the world takes to write; a second signal kills every child at once (the
    run directory may then lack the world's files), with the same code. A router that dies ends the run
    the same way (nothing can reach anything any more and the launcher does not restart it; the robots,
    whom the world's stop cannot reach, are stopped by the launcher), with 1. A world that dies leaves
    the robots nothing to do: they are stopped at once, and the code is the world's (128 + S for a
    signal S).
    """
    stopped_by, router_lost = None, False
    while world.process.is_alive():
        ended = swarm.report_deaths()
        lost = any(child.name == "router" for child in ended)
        if lost and not router_lost and not signals.received:  # not the router a Ctrl-C reached too
            router_lost = True
            _say("launcher: the router is gone and nothing can reach anything: stopping the run")
            with contextlib.suppress(ProcessLookupError):
                os.kill(world.pid, signal.SIGTERM)
        if signals.received and stopped_by is None:
            stopped_by = signals.received[0]
            _say(f"launcher: {stopped_by.name}, stopping the swarm (once more to kill it at once)")
            # Ctrl-C in a terminal reaches every process of the group, a signal sent to the launcher
            # alone only the launcher: pass it on, so that the world writes the run so far and stops the
            # robots (a paused world first goes on, to act on it).
            with contextlib.suppress(ProcessLookupError):
                os.kill(world.pid, signal.SIGCONT)
                os.kill(world.pid, stopped_by)
        if again := signals.again():
            return _kill_swarm(swarm, again)
        world.process.join(0.2)
    if stopped_by is None and signals.received:  # it came as the world ended (Ctrl-C reached both)
        stopped_by = signals.received[0]
    reason = _stop_reason(out) if world.process.exitcode == 0 else None
    if stopped_by is None and not router_lost and reason in SIGNALS:
        stopped_by = signal.Signals[reason]  # the world was signalled, not the launcher (it ignored it)
    swarm.report_deaths()
    code = world.process.exitcode
    if router_lost:
        swarm.stop()  # the world's stop could not reach them
    elif code != 0 and stopped_by is None:
        _say("launcher: the world is gone: stopping the robots")
        swarm.stop()
    if not _robots_exit(swarm, signals):
        return _kill_swarm(swarm, signals.again())
    if stopped_by is not None and code == 0 and reason == "horizon reached":
        _say(f"launcher: the run had finished before the {stopped_by.name} came: it is complete")
        return 0
    if stopped_by is not None or router_lost:
        if code == 0:
            _say("launcher: the run so far is written")
        return 1 if stopped_by is None else 128 + stopped_by
    return 128 - code if code < 0 else code  # a world killed by signal S: 128 + S, as a shell says


def _kill_swarm(swarm, signum: signal.Signals) -> int:
    """The second signal: kill every child at once; the launcher's exit code."""
    _say(f"launcher: {signum.name} again, killing the swarm; the run directory may be incomplete")
    swarm.stop(grace_s=0.0)
    return 128 + signum


ROBOTS_EXIT_S = 2.0
"""How long the robots have, once the world has ended, to exit on their own, s: the world has stopped
them and waited for their tokens to go. A robot still running then never heard the stop (it was still
starting, or the world went first): it is sent SIGTERM, on which it exits as cleanly."""


def _robots_exit(swarm, signals: StopSignals) -> bool:
    """Wait ``ROBOTS_EXIT_S`` for the robots to exit on their own, then stop the rest; False if a second
    signal came meanwhile (the caller kills them all)."""
    robots = [c for c in swarm.children.values() if c.name.startswith("robot")]
    deadline = time.monotonic() + ROBOTS_EXIT_S
    while any(c.process.is_alive() for c in robots) and time.monotonic() < deadline:
        if signals.again():
            return False
        time.sleep(0.05)
    left = [c.name.removeprefix("robot ") for c in robots if c.process.is_alive()]
    if left:
        _say(f"launcher: robot(s) {', '.join(left)} had not heard the world's stop: stopping them")
        swarm.stop()
    swarm.report_deaths()
    return True


def _stop_reason(out: Path) -> str | None:
    """The ``stop_reason`` of the world.json in ``out`` (None if there is none to read)."""
    try:
        return json.loads((out / WORLD_FILE).read_text()).get("stop_reason")
    except (OSError, ValueError):
        return None


def _say(text: str) -> None:
    """A launcher line on stderr, after the progress line if one is shown."""
    print(f"{after_status(sys.stderr)}{text}", file=sys.stderr, flush=True)
