"""The process shells of the nodes: open a Zenoh session, run a node until it ends or a signal comes, and
close the session on every path out.

These functions are what ``nsb-swarm agent``, ``nsb-swarm world`` and ``nsb-swarm router`` run, and what the
launcher runs in its forked children, so a launched swarm and hand-started processes behave the same.

With faults, a process's Zenoh transport is wrapped in a seeded ``FaultyTransport``: robot i's draws from
``numpy.random.default_rng([seed, i])``, the world's from ``default_rng([seed])``. A world started with
``resume`` takes up the run a crashed world left in its run directory (see ``resume_recording``).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import ctypes
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable, Coroutine
from importlib.util import find_spec
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nsb_swarm.protocol.keys import Keys

if TYPE_CHECKING:  # the heavy modules load in the child that runs them, not at the command line's parse
    import zenoh

    from nsb_swarm.agent.node import AgentOptions, RobotFaults
    from nsb_swarm.world.node import WorldFaults, WorldOptions, WorldResult
    from nsb_swarm.world.scenario import Scenario

_LOG = logging.getLogger("nsb_swarm")

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_JOIN_TIMEOUT = 3
EXIT_BAD_INPUT = 2

EVENT_LOOPS = ("uvloop", "asyncio") if find_spec("uvloop") is not None else ("asyncio",)
"""The event loops a process can run on here: uvloop (libuv; installed except on Windows, and then the
default: a loaded swarm ticks about 10 % faster on it) and the standard library's asyncio loop."""

DEFAULT_EVENT_LOOP = EVENT_LOOPS[0]


def run_event_loop(main: Callable[[], Coroutine[Any, Any, int]], event_loop: str = DEFAULT_EVENT_LOOP) -> int:
    """Run ``main()`` to its end on a new event loop of kind ``event_loop`` (one of ``EVENT_LOOPS``).

    Raises:
        ValueError: an unknown event loop.
    """
    if event_loop not in EVENT_LOOPS:
        raise ValueError(f"event loop must be one of {EVENT_LOOPS}, got {event_loop!r}")
    if event_loop == "uvloop":
        import uvloop

        return uvloop.run(main())
    return asyncio.run(main())


SIGNALS = ("SIGTERM", "SIGINT")
"""The signals that stop a node (by name, as its stop reason)."""


def _on_signals(loop: asyncio.AbstractEventLoop, stop: Callable[[str], None]) -> None:
    for name in SIGNALS:
        loop.add_signal_handler(getattr(signal, name), stop, name)


def _open_transport(config, qos_mode: str, robot_id: int | None = None, fault_seed: int | None = None):
    """The process's Zenoh transport; wrapped in a ``FaultyTransport`` when it has message faults to apply
    (``fault_seed`` given)."""
    from nsb_swarm.protocol.zenoh_transport import ZenohTransport

    transport = ZenohTransport(config, qos_mode=qos_mode)
    if fault_seed is None:
        return transport
    import numpy as np

    from nsb_swarm.protocol.faults import FaultyTransport

    entropy = [fault_seed] if robot_id is None else [fault_seed, robot_id]
    return FaultyTransport(transport, robot_id, np.random.default_rng(entropy))


def run_agent(
    config: zenoh.Config,
    keys: Keys,
    options: AgentOptions,
    faults: RobotFaults | None = None,
    event_loop: str = DEFAULT_EVENT_LOOP,
) -> int:
    """Run one robot until the world stops it, a signal arrives or it fails; returns the exit code.

    Args:
        faults: the robot's ``agent.node.RobotFaults``, or None.
        event_loop: one of ``EVENT_LOOPS``.
    """
    from nsb_swarm.agent.node import NotInThisRunError, RobotFaults, RobotNode

    faults = faults or RobotFaults()
    seed = faults.seed if faults.message else None

    async def main() -> int:
        with _open_transport(config, options.mode, options.robot_id, seed) as transport:
            node = RobotNode(transport, keys, options, faults)
            _on_signals(asyncio.get_running_loop(), node.stop)
            trim = asyncio.ensure_future(_release_once_set(node.commanding))
            try:
                reason = await node.run()
            except TimeoutError as error:
                print(f"robot {options.robot_id}: {error}{_alone_hint(transport, config)}", file=sys.stderr)
                return EXIT_ERROR
            except NotInThisRunError as error:
                print(f"robot {options.robot_id}: {error}", file=sys.stderr)
                return EXIT_BAD_INPUT
            finally:
                trim.cancel()
            if node.gave_up:
                print(f"robot {options.robot_id}: {reason}: giving up", file=sys.stderr)
                return EXIT_ERROR
            _LOG.info("robot %d stopped: %s", options.robot_id, reason)
            return EXIT_OK

    return run_event_loop(main, event_loop)


async def _release_once_set(event: asyncio.Event) -> None:
    await event.wait()
    release_free_memory()


def release_free_memory() -> bool:
    """Give the C heap's free memory back to the operating system (glibc's ``malloc_trim``); returns
    False where the C library has no such call.

    A robot that joins a large swarm sets up a link to every peer at once and takes in all their
    declarations: a burst of allocations freed soon after, which the C heap would otherwise keep. Once
    it computes its first command the robot gives that back (at 41 robots the last to join held up to
    6 MB more than the first; ad-hoc runs).
    """
    try:  # the process's own symbols (libc's among them): find_library would run ldconfig in a subprocess
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):
        return False
    trim(0)
    return True


class TickFile:
    """Keeps a file holding ``{"tick": k, "t": t, "wall": time.time()}`` of the world's current tick,
    rewritten atomically (write, then rename) at most every ``min_period_s``: how a process without a
    Zenoh session follows simulated time."""

    def __init__(
        self, path: Path, min_period_s: float = 0.02, clock: Callable[[], float] = time.monotonic
    ) -> None:
        """Write to ``path`` (its folder must exist) at most every ``min_period_s`` seconds of ``clock``;
        a file an earlier run left there is removed, so that nobody takes its tick for this run's."""
        self.path = Path(path)
        self.min_period_s = min_period_s
        self.clock = clock
        self._written: tuple[int, float] | None = None
        self._latest: tuple[int, float] | None = None
        self.path.unlink(missing_ok=True)

    def __call__(self, tick: int, t: float) -> None:
        """The world is on ``tick`` (simulated time ``t``, s): say so unless it was said just now (then
        ``flush`` says it at the end, if no later call has)."""
        self._latest = (tick, t)
        now = self.clock()
        if self._written is not None and (
            self._written[0] == tick or now - self._written[1] < self.min_period_s
        ):
            return
        self._write(tick, t, now)

    def flush(self) -> None:
        """Write the latest tick if it has not been: the run's last ticks came within ``min_period_s``."""
        if self._latest is not None and (self._written is None or self._written[0] != self._latest[0]):
            self._write(*self._latest, self.clock())

    def _write(self, tick: int, t: float, now: float) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps({"tick": tick, "t": t, "wall": time.time()}))
        os.replace(tmp, self.path)
        self._written = (tick, now)


def resume_recording(out_dir: Path):
    """The recording a crashed world left as ``out_dir/run.mcap`` (left in place: the resumed world's
    recorder moves it aside with ``keep_crashed_recording`` once it has something to write).

    Raises:
        FileNotFoundError: there is no ``run.mcap`` to resume.
        ValueError: the file holds no readable recording.
    """
    from nsb_swarm.world.recording import read_recording

    return read_recording(Path(out_dir) / "run.mcap")


def keep_crashed_recording(out_dir: Path) -> Path:
    """Rename ``out_dir/run.mcap`` to ``run.<k>.mcap`` (k = 1, 2, ... the first free), so that a resumed
    world can write a new ``run.mcap``; returns the new name."""
    path = Path(out_dir) / "run.mcap"
    k = 1
    while (kept := path.with_name(f"run.{k}.mcap")).exists():
        k += 1
    path.rename(kept)
    return kept


def copy_recording(recording, recorder) -> None:
    """Write a recording's ticks, obstacle changes and log messages into ``recorder`` (a ``RunRecorder``),
    each log before the first tick after it; raw protocol messages are not copied."""
    changes = {obstacles.tick: obstacles for obstacles in recording.obstacles}
    logs = collections.deque(recording.logs)
    for k, t in zip(recording.ticks.tolist(), recording.times.tolist(), strict=True):
        while logs and logs[0].t <= t:
            _copy_log(logs.popleft(), recorder)
        geometry = {}
        if k in changes:
            o = changes[k]
            geometry = {"obstacles": o.centres, "d_o": o.d_o, "radii": o.radii}
        recorder.write_tick(
            k,
            t,
            recording.positions[k],
            recording.velocities[k],
            recording.active[k],
            {name: values[k] for name, values in recording.monitor.items()},
            live=recording.live[k],
            extras={name: values[k] for name, values in recording.extras.items()},
            **geometry,
        )
    for entry in logs:
        _copy_log(entry, recorder)


def _copy_log(entry, recorder) -> None:
    recorder.log(entry.t, entry.text, level=entry.level, name=entry.name)


def run_world(
    config: zenoh.Config,
    keys: Keys,
    scenario: Scenario,
    options: WorldOptions,
    out_dir: Path | None,
    live_port: int | None = None,
    faults: WorldFaults | None = None,
    tick_file: Path | None = None,
    resume: bool = False,
    event_loop: str = DEFAULT_EVENT_LOOP,
) -> int:
    """Run the world until the horizon (or a signal), stop the swarm and write the run directory.

    With ``out_dir`` the world records ``out_dir/run.mcap`` as it goes (flushed about every second); with
    ``live_port`` it serves the run to Foxglove on ``ws://127.0.0.1:<live_port>``.

    Args:
        faults: the schedule as ``world.node.WorldFaults``, or None.
        tick_file: keep this file telling the tick the world is on (``TickFile``).
        resume: take up the run recorded in ``out_dir/run.mcap`` by a world that crashed (see
            ``resume_recording``): its ticks are copied into the new recording and the run goes on
            from the next tick; a file that holds no readable recording, or another scenario's,
            is left in place and the world exits 1, saying why.
        event_loop: one of ``EVENT_LOOPS``.

    Raises:
        ValueError: ``resume`` without ``out_dir``.
    """
    from nsb_swarm.world.node import JoinTimeoutError, WorldFaults, WorldNode

    if resume and out_dir is None:
        raise ValueError("resuming needs the run directory of the crashed world")
    faults = faults or WorldFaults()
    listeners = [TickFile(tick_file)] if tick_file is not None else []
    seed = faults.seed if faults.applied else None

    async def main() -> int:
        if out_dir is None:
            print("world: no --out: this run will not be written", file=sys.stderr)
        with contextlib.ExitStack() as stack:
            try:
                sinks = _sinks(stack, scenario, out_dir, live_port, keep_crashed=resume)
            except OSError as error:  # --out names a file, a directory it cannot write, a port taken
                print(f"world: {error}", file=sys.stderr)
                return EXIT_BAD_INPUT  # as for a Zenoh endpoint taken: a flag that cannot be used
            transport = stack.enter_context(_open_transport(config, options.mode, None, seed))
            node = WorldNode(transport, keys, scenario, options, sinks, faults, listeners)
            if resume:
                try:
                    recording = resume_recording(out_dir)
                    node.restore(recording)
                except (OSError, ValueError) as error:  # unreadable, cut short, another run's
                    print(f"world: cannot resume the run in {out_dir}: {error}", file=sys.stderr)
                    return EXIT_ERROR
                copy_recording(recording, sinks[0])
            _on_signals(asyncio.get_running_loop(), node.request_stop)
            try:
                result = await node.run()
            except JoinTimeoutError as error:
                hint = (
                    f"; nothing could reach this world: {_listening(config)}" if _unreachable(config) else ""
                )
                print(f"world: {error}{hint}", file=sys.stderr)
                return EXIT_JOIN_TIMEOUT
            finally:
                for listener in listeners:
                    listener.flush()  # the run's last tick, if it came too soon after the one before
        from nsb_swarm.world.metrics import fell_behind, staleness, world_behind

        stopped_early = result.run.steps == (result.resumed_from or 0) and result.stop_reason in SIGNALS
        if stopped_early and out_dir is not None:
            print(
                f"world: stopped ({result.stop_reason}) before its first tick: nothing written to {out_dir}",
                file=sys.stderr,
            )
            return EXIT_ERROR
        ages = staleness(result.run)
        if out_dir is not None:
            from nsb_swarm.deploy.cmd_simulate import simulate_summary

            metrics = write_world_result(result, out_dir, ages)
            print(simulate_summary(metrics, str(out_dir)), flush=True)
            print(world_summary(result), flush=True)
        warnings = [fell_behind(ages)]
        if options.mode == "realtime":
            warnings.append(world_behind(result.tick_wall_s, options.realtime_factor / scenario.dt))
        for warning in filter(None, warnings):
            print(f"world: {warning}", file=sys.stderr)
        return EXIT_OK

    return run_event_loop(main, event_loop)


def _sinks(
    stack: contextlib.ExitStack, scenario, out_dir: Path | None, live_port: int | None, keep_crashed: bool
) -> list:
    """The recorder and the live view the world feeds, closed by ``stack`` on every path out; with
    ``keep_crashed`` the recorder, when it comes to be, first moves the crashed world's run.mcap aside
    (a resume that fails before then leaves it in place, to be tried again)."""
    sinks = []
    if out_dir is not None:
        from nsb_swarm.world.recording import RunRecorder
        from nsb_swarm.world.rundir import file_in_the_way

        if problem := file_in_the_way(out_dir):
            raise NotADirectoryError(problem)
        stack.callback(remove_if_empty, missing_folders(Path(out_dir)))  # made for a run that wrote nothing
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        if not os.access(out_dir, os.W_OK | os.X_OK):
            raise PermissionError(f"cannot write in the run directory {out_dir}")
        path, content = Path(out_dir) / "run.mcap", scenario.to_dict()

        def make() -> RunRecorder:
            if keep_crashed:
                keep_crashed_recording(out_dir)
            forget_earlier_results(Path(out_dir))
            return RunRecorder(path, content, scenario.params.stack)

        recorder = RecorderOnFirstTick(make)
        sinks.append(stack.enter_context(recorder))
    if live_port is not None:
        from nsb_swarm.world.live import LiveView

        view = LiveView(scenario.to_dict(), scenario.params.stack, port=live_port)
        print(f"world: live view on {view.url} (open it in Foxglove)", file=sys.stderr, flush=True)
        sinks.append(stack.enter_context(view))
    return sinks


def missing_folders(path: Path) -> list[Path]:
    """The folders of ``path`` (itself included) that do not exist yet, deepest first."""
    missing = []
    while not path.exists() and path != path.parent:
        missing.append(path)
        path = path.parent
    return missing


def remove_if_empty(folders: list[Path]) -> None:
    """Remove each of ``folders`` (deepest first) that is empty: the run directory, and the folders above
    it, made for a run that wrote nothing; the first that is not empty ends it."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            return


WORLD_FILE = "world.json"
"""The world's network figures, beside ``rundir.RUN_FILES``."""


def forget_earlier_results(out_dir: Path) -> None:
    """Remove an earlier run's results from ``out_dir`` as this run's recording replaces its ``run.mcap``:
    kept, they would describe a run that is no longer there, beside a recording of another (a launch
    killed before its world wrote them left the two mixed, with nothing to tell)."""
    from nsb_swarm.world.rundir import RUN_FILES

    for name in (*RUN_FILES, WORLD_FILE):
        (out_dir / name).unlink(missing_ok=True)


def write_world_result(result: WorldResult, out_dir: Path, ages: dict) -> dict:
    """The run directory (same layout as ``simulate``) plus ``world.json`` with the network's figures,
    ``ages`` being the run's ``world.metrics.staleness``."""
    from nsb_swarm.world.rundir import write_run

    metrics = write_run(result.run, out_dir)
    misses, miss_ticks = _deadline_misses(result.run)
    network = {
        "wall_s": result.wall_s,
        "join_s": result.join_s,
        "ticks": result.run.steps,
        "ticks_per_s": result.ticks_per_s,
        "deadline_misses": misses,
        "deadline_miss_ticks": miss_ticks,
        "deadline_misses_by_robot": _misses_by_robot(result.run),
        "staleness": ages,
        "membership": result.membership,
        "faults": result.faults,
        "fault_counters": result.fault_counters,
        "resumed_from": result.resumed_from,
        "states_resent": result.states_resent,
        "conflicting_commands": {str(i): n for i, n in result.conflicting_commands.items()},
        "clock_slipped_s": result.clock_slipped_s,
        "streams": result.stats,
        "robots": {str(i): _whole(counters) for i, counters in sorted(result.robot_counters.items())},
        "stop_reason": result.stop_reason,
        "tick_wall_s": result.tick_wall_s,
        "clock_origin_s": result.clock_origin_s,
    }
    (Path(out_dir) / WORLD_FILE).write_text(json.dumps(network, indent=2))
    return metrics


def world_summary(result: WorldResult) -> str:
    """The world's line under ``simulate``'s summary: its rate, deadline misses, how many ticks had no
    live robot, and why it ended."""
    empty = int((result.run.extras["live"].sum(axis=1) == 0).sum()) if result.run.steps else 0
    unmanned = f", {empty} of {result.run.steps} ticks with no live robot" if empty else ""
    by_robot = sorted(_misses_by_robot(result.run).items(), key=lambda item: -item[1])
    named = ", ".join(f"robot {i}: {n}" for i, n in by_robot[:5]) + (", ..." if len(by_robot) > 5 else "")
    slipped = result.clock_slipped_s
    slip = f", its realtime clock {slipped:.1f} s behind (not played)" if slipped else ""
    return (
        f"  world: {result.ticks_per_s:.1f} ticks/s, {_deadline_misses(result.run)[0]} deadline misses"
        f"{f' ({named})' if by_robot else ''}{unmanned}{slip}, ended: {result.stop_reason}"
    )


def _whole(counters: dict[str, float]) -> dict[str, float | int]:
    """A robot's telemetry counters with the whole numbers as ints (telemetry carries floats, and the
    world's own counters beside them in world.json are ints)."""
    return {name: int(value) if float(value).is_integer() else value for name, value in counters.items()}


class RecorderOnFirstTick:
    """The world's ``RunRecorder``, created by ``make`` at the first tick written to it (log and protocol
    messages before then are held and written first, in their order): a world that fails or is stopped
    before it has integrated a tick (a join timeout, a signal while its first tick waits for the swarm)
    does not replace an earlier run's recording in its run directory."""

    def __init__(self, make: Callable[[], Any]) -> None:
        self.make = make
        self.recorder = None
        self.held: list[tuple[str, tuple, dict]] = []

    def log(self, *args, **kwargs) -> None:
        """``RunRecorder.log``, held until the recorder exists."""
        self._write("log", args, kwargs)

    def write_protocol(self, *args, **kwargs) -> None:
        """``RunRecorder.write_protocol``, held until the recorder exists."""
        self._write("write_protocol", args, kwargs)

    def write_tick(self, *args, **kwargs) -> None:
        """``RunRecorder.write_tick``; the first creates the recorder and writes what was held."""
        if self.recorder is None:
            self.recorder = self.make()
            for method, held_args, held_kwargs in self.held:
                getattr(self.recorder, method)(*held_args, **held_kwargs)
            self.held.clear()
        self.recorder.write_tick(*args, **kwargs)

    def close(self) -> None:
        """Close the recorder if there is one."""
        if self.recorder is not None:
            self.recorder.close()

    def __enter__(self) -> RecorderOnFirstTick:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _write(self, method: str, args: tuple, kwargs: dict) -> None:
        if self.recorder is None:
            self.held.append((method, args, kwargs))
        else:
            getattr(self.recorder, method)(*args, **kwargs)


def _deadline_misses(run) -> tuple[int, int]:
    """The robot-ticks whose command missed the world's deadline, and the ticks that had at least one."""
    if not run.steps:
        return 0, 0
    missed = run.extras["deadline_miss"]
    return int(missed.sum()), int(missed.any(axis=1).sum())


def _misses_by_robot(run) -> dict[str, int]:
    """Robot id -> the ticks whose command from it missed the world's deadline, for those with any."""
    if not run.steps:
        return {}
    counts = run.extras["deadline_miss"].sum(axis=0).tolist()
    return {str(i): n for i, n in enumerate(counts) if n}


def _alone_hint(transport, config) -> str:
    """What to add to a robot's 'no scenario' when its session reached no other session at all: the
    world may well be running, but not where this robot looks for it."""
    if transport.reaches_anyone() is not False:
        return ""
    from nsb_swarm.protocol.config import session_endpoints

    where = ", ".join(session_endpoints(config, "connect")) or "nothing (no --connect)"
    return f"; this robot's session reached no other (it connects to {where}): is the world listening there?"


def _listening(config) -> str:
    """Where a session of ``config`` listens, as its configuration says."""
    from nsb_swarm.protocol.config import endpoint_port, session_endpoints

    endpoints = session_endpoints(config, "listen")
    text = f"listening on {', '.join(endpoints) or 'nothing'}"
    if any(endpoint_port(e) == 0 for e in endpoints):
        text += " (port 0: the system picks one, which nobody is told; give --listen tcp/HOST:PORT)"
    return text


def _unreachable(config) -> bool:
    """Whether no other session can find one of ``config``: it connects to nothing, scouts nobody by
    multicast, and listens on no port anybody could be told (only port 0, or nothing)."""
    from nsb_swarm.protocol.config import endpoint_port, session_endpoints

    if session_endpoints(config, "connect") or json.loads(config.get_json("scouting/multicast/enabled")):
        return False
    return all(endpoint_port(e) == 0 for e in session_endpoints(config, "listen"))


def run_router(config: zenoh.Config, event_loop: str = DEFAULT_EVENT_LOOP, quiet: bool = False) -> int:
    """A Zenoh session in router mode that serves until SIGTERM or SIGINT, on ``event_loop``
    (one of ``EVENT_LOOPS``); it says where it listens unless ``quiet``."""
    from nsb_swarm.protocol.zenoh_transport import open_session

    async def main() -> int:
        stop = asyncio.Event()
        _on_signals(asyncio.get_running_loop(), lambda _name: stop.set())
        with open_session(config, "the router's Zenoh session"):
            if not quiet:
                print(f"router: {_listening(config)}", file=sys.stderr, flush=True)
            await stop.wait()
        return EXIT_OK

    return run_event_loop(main, event_loop)
