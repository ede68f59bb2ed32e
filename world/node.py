"""The world node: the scenario's clock, the true robot states and the integration, over the network.

The world serves the scenario on its queryable, waits for the robots' liveliness tokens, and then for every
tick k announces the tick (with the mask of live robots), sends each live robot its sensed state, gathers
the robots' commands, integrates p_{k+1} = p_k + dt u_k and records the step with the same ``RunBuilder``
as the reference simulator.

Lockstep: tick k is integrated once every live robot's command has come, or at the deadline; a robot whose
command misses it holds still for the step and the miss is counted. Realtime: the world integrates at a
fixed wall-clock rate with the latest command of each robot (zero-order hold) and records the command's age;
its clock starts once the first tick it plays has been played as in lockstep (the swarm is ready).

Membership is liveliness: a robot whose token goes is no longer live; its body stays where it stopped and
is reported to the others as an obstacle. A robot whose token comes back is live again from the next tick,
where its body stood, and its body is no longer an obstacle.

Recovery (lockstep): while it waits for commands the world sends the state again, after each retry delay
(``config.retry_delay``: twice the usual tick, at least ``retransmit_s``, backing off once ``FREE_RESENDS``
re-sends in a row brought no command), to each live robot whose command has not come; a robot that
already answered sends its command again, one still waiting for its neighbours asks for their poses at
once. A world that crashed is replaced by one that ``restore``s the recording it left and goes on from the
next tick.

Faults (``WorldFaults``): the world switches the message faults aimed at it on its ``FaultyTransport`` by
tick, and logs every fault of the schedule as it starts and ends in this process (``fault_log``, and the
sinks' log under the name ``fault``), with the tick and wall time.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from nsb_swarm.protocol.bridge import Inbox
from nsb_swarm.protocol.config import UsualTick
from nsb_swarm.protocol.faults import FaultyTransport, ScheduledFault, ScheduledFaults, first_tick
from nsb_swarm.protocol.keys import Keys, RobotIds
from nsb_swarm.protocol.messages import (
    POSITION_BOUND_M,
    RANGE_CHECK,
    Command,
    Control,
    Telemetry,
    Tick,
    encode,
    encode_scenario,
    encode_sensed_states,
    plausible,
)
from nsb_swarm.protocol.stats import StreamStats
from nsb_swarm.protocol.transport import LivelinessEvent, Sample, Transport
from nsb_swarm.world.progress import StatusLine
from nsb_swarm.world.run import MONITOR_FIELDS, Run, RunBuilder
from nsb_swarm.world.scenario import Scenario, interaction_reach, sensed_obstacles

if TYPE_CHECKING:  # the recording's reader (foxglove, mcap) is only needed by a world that resumes
    from nsb_swarm.world.recording import LogEntry, Recording

_LOG = logging.getLogger("nsb_swarm.world")

MODES = ("lockstep", "realtime")

MEMBERSHIP_LOG = "membership"
FAULT_LOG = "fault"
"""Reporter names of the log messages a world writes as JSON (one membership event, one fault event);
a resumed world reads its predecessor's back from the recording."""

FREE_RESENDS = 2
"""Fruitless re-sends in a row (no command came after them) that the world still makes at the first retry
delay before it backs off. Under loss a re-sent state, or the command it calls for, is lost in its turn
now and then (at 20 % loss, about one round in three for a robot), so a fruitless round or two still
mean "lost" more often than "slow"; a slow swarm gets two re-sends more per late tick, then the backoff.
"""


LOGGED_AT_MOST = 10
"""The world names the robots that missed a tick's deadline for this many ticks with misses, and says
its realtime clock slipped this many times; every miss and slip is counted all the same (``world.json``:
``deadline_misses_by_robot``, ``clock_slipped_s``) and every miss recorded (``deadline_miss``)."""


class JoinTimeoutError(TimeoutError):
    """Not every expected robot joined in time; ``missing`` lists their ids."""

    def __init__(self, missing: list[int], timeout_s: float) -> None:
        self.missing = missing
        super().__init__(
            f"{len(missing)} robot(s) did not join within {timeout_s} s: ids {', '.join(map(str, missing))}"
        )


@dataclass(frozen=True)
class WorldOptions:
    """How the world runs the scenario on the network.

    Attributes:
        mode: ``"lockstep"`` or ``"realtime"``.
        join_timeout_s: the longest wait for every robot's liveliness token before the first tick, s.
        command_deadline_s: lockstep: the longest wait for the commands of one tick, s.
        first_tick_deadline_s: the same for the first tick a world plays (tick 0, or the first after a
            resume), while the links between robots still form, in both modes; never shorter than
            ``command_deadline_s``, s.
        retransmit_s: lockstep: while waiting, send the state again to each live robot whose command has
            not come after a retry delay (``config.retry_delay``) of at least this long, s.
        realtime_factor: realtime: simulated seconds per wall-clock second.
        stop_timeout_s: at the end, the longest wait for the robots to withdraw their tokens once told
            to stop, s.
        progress: print a progress line (tick, live robots, robots arrived) on stderr.
    """

    mode: str = "lockstep"
    join_timeout_s: float = 30.0
    command_deadline_s: float = 2.0
    first_tick_deadline_s: float = 20.0
    retransmit_s: float = 0.1
    realtime_factor: float = 1.0
    stop_timeout_s: float = 5.0
    progress: bool = False


@dataclass
class Membership:
    """Who is in the swarm, as the world's liveliness view says, and what changed when.

    Attributes:
        n_robots: N.
        present: (N,) bool, the robots whose tokens are there now.
        live: (N,) bool, the robots taking part in the tick being played: one that goes leaves at once,
            one that comes is admitted at the start of the next tick (``admit``).
        events: one ``{"robot", "event": "joined" | "left", "tick", "wall"}`` per change, ``wall`` the
            time (``time.time()``, s) the world saw it.
    """

    n_robots: int
    present: np.ndarray = field(init=False)
    live: np.ndarray = field(init=False)
    events: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.present = np.zeros(self.n_robots, dtype=bool)
        self.live = np.zeros(self.n_robots, dtype=bool)

    def apply(self, robot: int, alive: bool, tick: int) -> dict | None:
        """Record a token appearing or going during ``tick``; returns the event (None: no change)."""
        if self.present[robot] == alive:
            return None
        self.present[robot] = alive
        if not alive:
            self.live[robot] = False
        event = {"robot": robot, "event": "joined" if alive else "left", "tick": tick, "wall": time.time()}
        self.events.append(event)
        return event

    def admit(self) -> np.ndarray:
        """Make every present robot live; returns the ids admitted now."""
        admitted = np.flatnonzero(self.present & ~self.live)
        self.live |= self.present
        return admitted


@dataclass(frozen=True)
class WorldFaults:
    """The fault schedule as the world sees it.

    Attributes:
        events: every event of the run's schedule: the world logs each as it starts and ends.
        applied: the message faults the world's own transport applies (``params`` a ``FaultSpec``; the
            world's transport must then be a ``FaultyTransport``).
        seed: the run's fault seed (the world's fault layer draws from ``default_rng([seed])``).
    """

    events: tuple[ScheduledFault, ...] = ()
    applied: tuple[ScheduledFault, ...] = ()
    seed: int = 0


@dataclass
class WorldResult:
    """What a world run produced: the run, membership changes and per-stream counters.

    ``wall_s``, ``ticks_per_s``, ``tick_wall_s`` and the counters are this process's own (``tick_wall_s``
    counts from ``clock_origin_s``, the host's ``time.monotonic()`` once the swarm had joined); ``run``,
    ``membership`` and ``faults`` include what a crashed predecessor recorded (``resumed_from`` is the
    tick this world started at, None when it started the run). ``clock_slipped_s``: realtime, the time
    its clock fell more than a tick behind its schedule (stopped, starved) and went on without playing.
    """

    run: Run
    membership: list[dict]
    stats: dict[str, dict[str, int]]
    robot_counters: dict[int, dict[str, float]]
    wall_s: float
    ticks_per_s: float
    join_s: float
    stop_reason: str
    tick_wall_s: list[float]
    clock_origin_s: float
    faults: list[dict]
    fault_counters: dict[str, float]
    resumed_from: int | None
    states_resent: int
    conflicting_commands: dict[int, int]
    clock_slipped_s: float = 0.0


def _duration(seconds: float) -> str:
    """``seconds`` for a log line: in milliseconds below a second (a tick of a fast clock is a few)."""
    return f"{seconds * 1e3:.1f} ms" if seconds < 1.0 else f"{seconds:.2f} s"


class WorldNode:
    """The world on the network; ``await run()`` plays the scenario and returns the recorded run."""

    def __init__(
        self,
        transport: Transport,
        keys: Keys,
        scenario: Scenario,
        options: WorldOptions,
        sinks: tuple = (),
        faults: WorldFaults = WorldFaults(),
        tick_listeners: Sequence[Callable[[int, float], None]] = (),
    ) -> None:
        """Bind the world to a transport (owned and closed by the caller), the run's keys and a scenario.

        Args:
            sinks: objects with ``write_tick(...)``, ``log(...)`` and ``write_protocol(...)`` that
                receive every tick, event and protocol message (world.recording.RunRecorder, the live
                view of world.live); ``write_protocol`` is optional.
            faults: the schedule to log and the message faults to apply.
            tick_listeners: called with (tick, simulated time in s) when a tick starts and, lockstep,
                at every re-send while it waits (the tick file of ``deploy.processes``).

        Raises:
            ValueError: unknown mode.
            TypeError: message faults to apply without a ``FaultyTransport``.
        """
        if options.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {options.mode!r}")
        if faults.applied and not isinstance(transport, FaultyTransport):
            raise TypeError("message faults need the world's transport to be a FaultyTransport")
        self.transport = transport
        self.keys = keys
        self.robot_of = RobotIds(keys)
        self.scenario = scenario
        self.options = options
        self.sinks = tuple(sinks)
        self.protocol_sinks = tuple(s for s in self.sinks if hasattr(s, "write_protocol"))
        self.tick_listeners = tuple(tick_listeners)
        self.fault_events = faults.events
        self.scheduled = ScheduledFaults(transport, faults.applied, scenario.dt) if faults.applied else None
        self.fault_log: list[dict] = []
        self.bodies_recorded: tuple | None = None
        self.unwritten_step: Callable[[], None] | None = None
        self.unwritten_protocol: list[tuple[str, bytes, float]] = []
        self.n = scenario.n_robots
        self.members = Membership(self.n)
        self.expected = np.ones(self.n, dtype=bool)
        streams = ("tick", "state", "command", "control", "telemetry")
        self.stats = {name: StreamStats(name) for name in streams}
        self.robot_counters: dict[int, dict[str, float]] = {}
        self.events: Inbox[Sample | LivelinessEvent] = Inbox()
        self.commands: dict[int, Command] = {}
        self.states: dict[int, bytes] = {}
        self.states_resent = 0
        self.conflicting_commands: Counter[int] = Counter()
        self.other_clock: set[int] = set()
        self.command_payloads: dict[int, bytes] = {}
        self.builder = RunBuilder(scenario)
        self.reach = interaction_reach(scenario)
        self.tick = 0
        self.resumed_from: int | None = None
        self.misses = 0
        self.miss_ticks = 0
        self.clock_slips = 0
        self.clock_slipped_s = 0.0
        self.lag = 0
        self.usual_tick = UsualTick()
        self.status = StatusLine(refresh_s=0.5)
        self.tick_started: list[float] = []
        self.bodies: dict[int, np.ndarray] = {}
        self.stop_reason = ""

    def request_stop(self, reason: str) -> None:
        """End the run (from a signal handler, say); the run so far is kept. A lockstep tick still waiting
        for commands is not played: its robots neither moved nor missed a deadline."""
        self.stop_reason = self.stop_reason or reason
        self.events.push(None)  # wakes a wait for commands

    def restore(self, recording: Recording) -> None:
        """Take up the run a crashed world recorded: replay its ticks, expect the robots live at its last
        tick (the others' bodies are obstacles) and keep its membership and fault events. Call before
        ``run``, which then goes on from the next tick.

        Raises:
            ValueError: the recording's ticks are not 0, 1, 2, ... or its positions are not what this
                scenario's steps give (another scenario).
        """
        ticks = len(recording.ticks)
        if not np.array_equal(recording.ticks, np.arange(ticks)):
            raise ValueError("the recording's ticks are not consecutive from 0")
        for k in range(ticks):
            if not np.array_equal(recording.positions[k], self.builder.positions):
                raise ValueError(f"the recording's positions at tick {k} are not this scenario's")
            monitor = {name: recording.monitor[name][k] for name in MONITOR_FIELDS}
            extras = {name: values[k] for name, values in recording.extras.items()}
            self.builder.add_step(recording.velocities[k], recording.active[k], monitor, extras)
        self.tick = self.resumed_from = ticks
        if ticks:
            self.expected = recording.live[-1].astype(bool)
        self.bodies = {int(j): np.array(self.builder.positions[j]) for j in np.flatnonzero(~self.expected)}
        self.members.events = _logged(recording.logs, MEMBERSHIP_LOG)
        self.fault_log = _logged(recording.logs, FAULT_LOG)

    async def run(self) -> WorldResult:
        """Serve the scenario, wait for the swarm, play every tick, stop the swarm; return the run."""
        payload = encode_scenario(self.scenario.to_dict())
        self.transport.serve(self.keys.scenario, lambda: payload)
        # Commands are batched: the loop wakes once the tick's commands are in, not once per command.
        self.transport.subscribe_callback(self.keys.commands, self.events.push_batched)
        self.transport.subscribe_callback(self.keys.telemetry_all, self.events.push)
        self.transport.liveliness_callback(self.keys.robots_alive, self.events.push)
        self.transport.declare_token(self.keys.world_alive)
        start = time.monotonic()
        await self._join()  # a swarm that did not join leaves nothing in the sinks but log messages
        joined = time.monotonic()
        first = self.tick
        self._put(self.keys.control, Control(kind="start", reason="", stamp=time.time()), "control")
        try:
            if self.options.mode == "lockstep":
                await self._lockstep()
            else:
                await self._realtime()
        finally:
            played = time.monotonic()  # the rate is of the ticks, not of the stop after them
            self._progress(final=True)
            try:
                await self._stop_swarm("the run is over")
            finally:
                if self.tick > first:  # stopped before its first tick, a world has nothing to record
                    self._write_records()
        wall = time.monotonic() - joined
        # A signal that came once every tick was played only cut the stop short: the run is whole.
        reason = "horizon reached" if self.tick >= self.scenario.steps else self.stop_reason
        return WorldResult(
            run=self.builder.build(),
            membership=self.members.events,
            stats={name: s.as_dict() for name, s in self.stats.items()},
            robot_counters=self.robot_counters,
            wall_s=wall,
            ticks_per_s=(self.tick - first) / (played - joined) if played > joined else float("nan"),
            join_s=joined - start,
            stop_reason=reason or "horizon reached",
            tick_wall_s=[t - joined for t in self.tick_started],
            clock_origin_s=joined,
            faults=self.fault_log,
            fault_counters=self.scheduled.counters() if self.scheduled is not None else {},
            resumed_from=self.resumed_from,
            states_resent=self.states_resent,
            conflicting_commands=dict(sorted(self.conflicting_commands.items())),
            clock_slipped_s=self.clock_slipped_s,
        )

    # --- membership and commands -----------------------------------------------------------------------

    def _handle(self, item: Sample | LivelinessEvent | None) -> None:
        if item is None:
            return
        if isinstance(item, LivelinessEvent):
            self._membership(item)
            return
        if item.key.endswith("/telemetry"):
            self._telemetry(item)
            return
        robot = self.robot_of(item.key)  # a command for another robot is invalid (class robot_id)
        command = self.stats["command"].decode_or_count(item.payload, Command, self.n, item.key, robot)
        if command is None:
            return  # invalid: counted, not recorded (a flood of garbage must not fill the disk)
        if not self._fresh(command):
            self._record_protocol(item.key, item.payload)
            self.stats["command"].dropped += 1
            self._check_conflict(command, item.payload)
            return
        if not plausible(self.builder.positions[command.robot_id] + self.scenario.dt * command.velocity):
            # a velocity that takes the robot beyond any arena can only be damage: it holds still instead
            self.stats["command"].refuse(
                RANGE_CHECK, f"a command on {item.key} driving beyond {POSITION_BOUND_M} m"
            )
            return
        self._record_protocol(item.key, item.payload)
        self.commands[command.robot_id] = command
        self.command_payloads[command.robot_id] = item.payload
        if self.options.mode == "lockstep" and not float(command.max_age).is_integer():
            self._other_clock(command)

    def _other_clock(self, command: Command) -> None:
        """A lockstep robot gives its data's age in whole ticks; a fraction is a realtime robot's seconds
        (its commands do not wait for its neighbours' poses): warn once per robot, the run goes on."""
        if command.robot_id in self.other_clock:
            return
        self.other_clock.add(command.robot_id)
        text = (
            f"robot {command.robot_id} gives its data's age as {command.max_age:g}, not whole ticks as a "
            "lockstep robot does: if it runs --clock realtime (ages in seconds), this lockstep run will "
            "not equal the reference"
        )
        self._warn(text)

    def _check_conflict(self, command: Command, payload: bytes) -> None:
        """A second command of a robot for the tick held, with other bytes than the first (a re-sent
        command is the same bytes): most likely two processes run with that robot's id."""
        held = self.commands.get(command.robot_id)
        if held is None or held.tick != command.tick or payload == self.command_payloads[command.robot_id]:
            return
        if not self.conflicting_commands[command.robot_id]:
            _LOG.warning(
                "robot %d: two different commands for tick %d: is a second process running as robot %d?",
                command.robot_id,
                command.tick,
                command.robot_id,
            )
        self.conflicting_commands[command.robot_id] += 1

    def _telemetry(self, item: Sample) -> None:
        robot = self.robot_of(item.key)
        telemetry = self.stats["telemetry"].decode_or_count(item.payload, Telemetry, self.n, item.key, robot)
        if telemetry is not None:
            self._record_protocol(item.key, item.payload)
            self.robot_counters[telemetry.robot_id] = dict(telemetry.fields)

    def _fresh(self, command: Command) -> bool:
        """A command newer than what we hold for that robot, for the tick under way (lockstep) or one not
        yet integrated (realtime: the newest applies until a newer comes)."""
        held = self.commands.get(command.robot_id)
        oldest = self.tick if self.options.mode == "lockstep" else 0
        return oldest <= command.tick <= self.tick and (held is None or command.tick > held.tick)

    def _membership(self, event: LivelinessEvent) -> None:
        robot = self.robot_of(event.key)
        if not 0 <= robot < self.n:
            return
        change = self.members.apply(robot, event.alive, self.tick)
        if change is None:
            return
        if not event.alive:
            self.bodies[robot] = np.array(self.builder.positions[robot])
            self.commands.pop(robot, None)
        self._log(json.dumps(change), name=MEMBERSHIP_LOG)

    async def _pump(self, timeout: float, commands: int = 1) -> None:
        """Wait (at most ``timeout`` s) for an event other than a command, or for ``commands`` commands,
        and fold in everything queued; with no time left, give the event loop a turn first (signals)."""
        if timeout > 0.0:
            await self.events.wait(timeout, commands)
        else:
            await asyncio.sleep(0)
        self._fold_in()

    async def _keep_pace(self, until: float) -> None:
        """A lockstep tick with no robot to wait for (all gone) lasts until loop time ``until``, hearing
        signals and robots coming back meanwhile: without it such a tick would never await, and the world
        would run to its horizon in moments, deaf, with no time left for restarted robots to rejoin."""
        loop = asyncio.get_running_loop()
        await asyncio.sleep(0)
        self._fold_in()
        while loop.time() < until and not self.stop_reason:
            await self._pump(until - loop.time(), commands=sys.maxsize)

    def _fold_in(self) -> None:
        for item in self.events.drain():
            self._handle(item)

    async def _join(self) -> None:
        """Wait for the expected robots' tokens: every robot at the start (a robot missing at the join
        timeout fails the run), the ones live at the last recorded tick after a resume (a robot missing
        then is taken as gone)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.options.join_timeout_s
        while (self.expected & ~self.members.present).any() and not self.stop_reason:
            remaining = deadline - loop.time()
            if remaining <= 0:
                missing = np.flatnonzero(self.expected & ~self.members.present).tolist()
                if self.resumed_from is not None:
                    self._log(
                        f"robots {missing} did not come back after the world's restart", level="warning"
                    )
                    self.bodies.update({j: np.array(self.builder.positions[j]) for j in missing})
                    return
                await self._stop_swarm("not every robot joined")
                raise JoinTimeoutError(missing, self.options.join_timeout_s)
            await self._pump(remaining)

    # --- faults ----------------------------------------------------------------------------------------

    def _switch_faults(self) -> None:
        """Switch the world's own message faults for this tick and log every fault that starts or ends."""
        applied = set()
        if self.scheduled is not None:
            self.scheduled.advance(self.tick)
            applied = {event.fault_id for event in self.scheduled.events}
        logged = {(entry["fault_id"], entry["event"]) for entry in self.fault_log}
        for event in self.fault_events:
            for phase, at in (("start", event.start_s), ("end", event.end_s)):
                due = at is not None and self.tick >= first_tick(at, self.scenario.dt)
                if due and (event.fault_id, phase) not in logged:
                    self._log_fault(event, phase, at, event.fault_id in applied)

    def _log_fault(self, event: ScheduledFault, phase: str, at: float, applied: bool) -> None:
        entry = {
            "event": phase,
            "fault_id": event.fault_id,
            "fault": event.fault,
            "entry": event.entry,
            "robot_ids": list(event.robot_ids),
            "world": event.world,
            "scheduled_s": at,
            "applied_here": applied,
            "tick": self.tick,
            "t": self.tick * self.scenario.dt,
            "wall": time.time(),
        }
        self.fault_log.append(entry)
        self._log(json.dumps(entry), level="warning" if phase == "start" else "info", name=FAULT_LOG)

    # --- the tick --------------------------------------------------------------------------------------

    def _obstacles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Obstacle centres, safety distances and radii now: the scenario's plus departed robots' bodies
        (a body's radius is half the contact distance; its safety margin the obstacles' margin)."""
        sc = self.scenario
        if not self.bodies:
            return sc.obstacle_centres, sc.d_o, sc.obstacle_radii
        bodies = np.array([self.bodies[j] for j in sorted(self.bodies)])
        radii = np.concatenate([sc.obstacle_radii, np.full(len(bodies), sc.contact_distance / 2)])
        return np.concatenate([sc.obstacle_centres, bodies]), radii + sc.safety_margin, radii

    def _announce(self) -> None:
        """Admit the robots that came, switch the faults, then tick k with its live mask and each live
        robot's sensed state."""
        for robot in self.members.admit():
            self.bodies.pop(int(robot), None)
        self._switch_faults()
        self.tick_started.append(time.monotonic())
        t = self.tick * self.scenario.dt
        self._tell_listeners()
        live = self.members.live.copy()
        self._put(self.keys.tick, Tick(tick=self.tick, t=t, live=live, stamp=time.time()), "tick")
        positions = self.builder.positions
        centres, d_o, radii = self._obstacles()
        sensed = sensed_obstacles(positions, centres, radii, self.scenario.sensing_range)
        neighbours = interaction_neighbours(positions, live, self.reach)
        goal, robots = self.scenario.goal, np.flatnonzero(live)
        self.states = encode_sensed_states(
            self.tick, t, robots, positions, centres, d_o, sensed, goal, neighbours
        )
        for i, payload in self.states.items():
            self._send(self.keys.state(i), payload, "state")

    def _resend_states(self, robots: np.ndarray) -> None:
        """The tick's state again to the robots of the mask ``robots``: the state or the command may have
        been lost."""
        for i in np.flatnonzero(robots).tolist():
            self._send(self.keys.state(i), self.states[i], "state")
            self.states_resent += 1

    def _tell_listeners(self) -> None:
        for listener in self.tick_listeners:
            listener(self.tick, self.tick * self.scenario.dt)

    def _put(self, key: str, message, stream: str) -> None:
        self._send(key, encode(message), stream)

    def _send(self, key: str, payload: bytes, stream: str) -> None:
        self.transport.put(key, payload, stream)
        self.stats[stream].sent += 1
        self._record_protocol(key, payload)

    def _record_protocol(self, key: str, payload: bytes) -> None:
        """Hold a message sent or received for the protocol sinks (``_write_records`` writes it)."""
        if self.protocol_sinks:
            self.unwritten_protocol.append((key, payload, self.tick * self.scenario.dt))

    def _write_records(self) -> None:
        """Hand the sinks what ``_record`` and ``_record_protocol`` hold. Called once a tick's states
        are out (and at the end): the writing then overlaps the robots' work on that tick instead of
        holding the whole swarm up between the last command of one tick and the first state of the next."""
        if self.unwritten_step is not None:
            write, self.unwritten_step = self.unwritten_step, None
            write()
        protocol, self.unwritten_protocol = self.unwritten_protocol, []
        for key, payload, t in protocol:
            for sink in self.protocol_sinks:
                sink.write_protocol(key, payload, t)

    def _waiting_for(self) -> np.ndarray:
        """Live robots whose command for the current tick has not come."""
        have = np.zeros(self.n, dtype=bool)
        for i, command in self.commands.items():
            have[i] = command.tick == self.tick
        return self.members.live & ~have

    def _integrate(self, zero_order_hold: bool) -> None:
        """Apply the commands held for this tick (or the latest ones: zero-order hold) and record.

        Recorded per robot: ``data_age``, the age of the oldest neighbour pose its command used, ticks;
        ``command_age``, ticks since the tick the applied command answers (0 in lockstep).
        """
        n, t = self.n, len(self.scenario.params.stack)
        u = np.zeros((n, 2))
        active = np.zeros((n, t), dtype=bool)
        monitor = {name: np.full(n, np.nan) for name in MONITOR_FIELDS}
        for name in ("singular", "stalled", "saturated"):
            monitor[name] = np.zeros(n, dtype=bool)
        age = np.full(n, np.nan)
        command_age = np.full(n, np.nan)
        heard = np.zeros(n, dtype=np.int64)
        applied = np.zeros(n, dtype=bool)
        # Realtime robots give their data's age in simulated seconds; the record keeps ticks.
        age_unit = self.scenario.dt if self.options.mode == "realtime" else 1.0
        for i, c in self.commands.items():
            if not self.members.live[i] or (c.tick != self.tick and not zero_order_hold):
                continue
            applied[i] = True
            u[i], active[i], heard[i] = c.velocity, c.active, c.neighbours_heard
            age[i] = round(c.max_age / age_unit, 9)  # seconds / dt: whole ticks but for float noise
            command_age[i] = self.tick - c.tick
            for name in ("V", "independence", "singular", "stalled", "saturated"):
                monitor[name][i] = getattr(c, name)
            monitor["sigma_o"][i] = np.nan if c.sigma_o is None else c.sigma_o
        live = self.members.live.copy()
        self._count_misses(np.flatnonzero(live & ~applied))
        if zero_order_hold:  # realtime: how far behind the clock, for the progress line
            self.lag = int(np.nanmax(command_age)) if applied.any() else 0
        extras = {
            "live": live,
            "deadline_miss": live & ~applied,
            "data_age": age,
            "command_age": command_age,
            "neighbours_heard": heard,
        }
        positions_before = self.builder.positions
        self.builder.add_step(u, active, monitor, extras)
        self._record(positions_before, u, active, monitor, live, extras)
        self.tick += 1

    def _slip(self, late_s: float) -> None:
        """The realtime clock is ``late_s`` seconds behind its schedule: say so (for the first
        ``LOGGED_AT_MOST`` times) and count it in ``clock_slipped_s``."""
        self.clock_slipped_s += late_s
        self.clock_slips += 1
        if self.clock_slips <= LOGGED_AT_MOST:
            more = "; further slips are counted, not logged" if self.clock_slips == LOGGED_AT_MOST else ""
            self._warn(
                f"tick {self.tick}: the realtime clock was {_duration(late_s)} behind, more than a tick "
                "(the world was stopped or starved of processor, or cannot keep this rate): it goes on at "
                f"its pace from here, the lost time not played{more}"
            )

    def _count_misses(self, robots: np.ndarray) -> None:
        """Count the live ``robots`` whose command for this tick did not come, and name them in the log
        for the first ``LOGGED_AT_MOST`` ticks that had any."""
        if not robots.size:
            return
        self.misses += int(robots.size)
        self.miss_ticks += 1
        if self.miss_ticks <= LOGGED_AT_MOST:
            more = "; further misses are counted, not logged" if self.miss_ticks == LOGGED_AT_MOST else ""
            when = "yet" if self.options.mode == "realtime" else "by the deadline"
            self._warn(
                f"tick {self.tick}: no command {when} from robot(s) {robots.tolist()}: held still{more}"
            )

    def _record(self, positions, u, active, monitor, live, extras) -> None:
        """Hold the step for every sink (``_write_records`` writes it); the obstacle set only when
        departures or returns changed it."""
        geometry = {}
        bodies = tuple(sorted(self.bodies))
        if bodies != self.bodies_recorded:
            centres, d_o, radii = self._obstacles()
            geometry = {"obstacles": centres, "d_o": d_o, "radii": radii}
            self.bodies_recorded = bodies
        tick, t = self.tick, self.tick * self.scenario.dt

        def write() -> None:
            for sink in self.sinks:
                sink.write_tick(tick, t, positions, u, active, monitor, live=live, extras=extras, **geometry)

        self.unwritten_step = write

    async def _lockstep(self) -> None:
        first = self.tick
        while self.tick < self.scenario.steps and not self.stop_reason:
            await self._barrier_tick(first=self.tick == first)

    async def _barrier_tick(self, first: bool) -> None:
        """Play one tick behind a barrier: announce it, wait until every live robot's command has come
        (sending the state again to those whose command has not) or the deadline passes, and integrate.
        ``first``: the first tick this world plays, whose deadline is ``first_tick_deadline_s``."""
        loop = asyncio.get_running_loop()
        self._announce()
        self._write_records()
        budget = self.options.command_deadline_s
        if first:
            budget = max(budget, self.options.first_tick_deadline_s)
        deadline = loop.time() + budget
        resent, stalled, awaited = False, 0, int(self.members.live.sum())
        retry = loop.time() + self.usual_tick.retry_delay(self.options.retransmit_s)
        waiting = self._waiting_for()
        if not waiting.any():  # the robots have all gone: go on at the pace of the usual tick
            await self._keep_pace(deadline - budget + self.usual_tick.period)
            waiting = self._waiting_for()
        while waiting.any() and loop.time() < deadline and not self.stop_reason:
            if loop.time() >= retry:
                self._resend_states(waiting)
                self._tell_listeners()
                # Commands came since the last re-send (or the announcement): re-send again soon; none,
                # FREE_RESENDS times in a row: back off, so that a slow tick does not turn into a storm of
                # re-sends.
                still = int(waiting.sum())
                stalled = 0 if still < awaited else stalled + 1
                resent, awaited = True, still
                backoff = max(0, stalled - FREE_RESENDS)
                retry = loop.time() + self.usual_tick.retry_delay(self.options.retransmit_s, backoff)
            await self._pump(min(deadline, retry) - loop.time(), commands=int(waiting.sum()))
            waiting = self._waiting_for()
        if waiting.any() and self.stop_reason:
            return  # stopped while the tick was under way: it is not played, and nobody missed it
        self._integrate(zero_order_hold=False)
        self._progress()
        taken = loop.time() - (deadline - budget)
        if not resent and awaited and not waiting.any() and taken <= budget:
            # The usual tick (so that re-sends start when a tick is late): a clean tick, its every
            # command held within the deadline. One that outlasted the deadline with nothing re-sent was
            # the world's own delay (a paused or starved process): taught, it would slow every later tick
            # without robots to a crawl, as none of those teaches it back.
            self.usual_tick.learn(taken)

    async def _realtime(self) -> None:
        if self.tick < self.scenario.steps and not self.stop_reason:
            # The clock starts once the swarm is ready: the first tick waits for every robot as in
            # lockstep, so that the links still forming are not counted as missed commands.
            await self._barrier_tick(first=True)
        loop = asyncio.get_running_loop()
        period = self.scenario.dt / self.options.realtime_factor
        next_tick = loop.time()
        while self.tick < self.scenario.steps and not self.stop_reason:
            self._announce()
            self._write_records()
            next_tick += period
            if loop.time() > next_tick + period:
                # More than a whole tick late (the world was stopped, or starved of processor): keep the
                # pace from now on rather than play the ticks it lost in a burst on commands held since.
                self._slip(loop.time() - next_tick)
                next_tick = loop.time() + period
            # Commands wait in the inbox until the tick is due: the latest of each robot applies. A world
            # behind its clock still takes in what came (and gives the loop a turn) before integrating.
            await self._pump(next_tick - loop.time(), commands=sys.maxsize)
            while loop.time() < next_tick and not self.stop_reason:
                await self._pump(next_tick - loop.time(), commands=sys.maxsize)
            self._integrate(zero_order_hold=True)
            self._progress()

    # --- the end ---------------------------------------------------------------------------------------

    async def _stop_swarm(self, reason: str) -> None:
        """Tell every robot to stop and wait (bounded) until their tokens are gone, and for the last
        counters of the robots that were there (``TELEMETRY_GRACE_S`` at most once the tokens are gone:
        a token's withdrawal can overtake the lower-priority telemetry sent just before it)."""
        reporting = set(np.flatnonzero(self.members.present).tolist())
        self._put(self.keys.control, Control(kind="stop", reason=reason, stamp=time.time()), "control")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.options.stop_timeout_s
        while self.members.present.any() and loop.time() < deadline:
            await self._pump(min(0.5, deadline - loop.time()))
            if self.members.present.any():  # a stop sent before a late robot subscribed: say it again
                self._put(
                    self.keys.control, Control(kind="stop", reason=reason, stamp=time.time()), "control"
                )
        deadline = min(deadline, loop.time() + TELEMETRY_GRACE_S)
        while reporting - set(self.robot_counters) and loop.time() < deadline:
            await self._pump(deadline - loop.time())

    def _warn(self, text: str) -> None:
        """Say ``text`` on the process's log (stderr) and in the run's log, as a warning."""
        _LOG.warning(text)
        self._log(text, level="warning")

    def _log(self, text: str, level: str = "info", name: str = "world") -> None:
        _LOG.info(text)
        for sink in self.sinks:
            sink.log(self.tick * self.scenario.dt, text, level=level, name=name)

    def _progress(self, final: bool = False) -> None:
        if not self.options.progress or not self.status.due(final):
            return
        positions = self.builder.positions
        arrived = int(
            (np.linalg.norm(positions - self.scenario.goal, axis=1) <= self.scenario.goal_radius).sum()
        )
        text = (
            f"tick {self.tick}/{self.scenario.steps}  t={self.tick * self.scenario.dt:7.2f} s  "
            f"live {int(self.members.live.sum())}/{self.n}  arrived {arrived}/{self.n}  "
            f"deadline misses {self.misses}"
        )
        if self.options.mode == "realtime":  # how far the robots are behind the clock
            text += f"  commands up to {self.lag} tick{'' if self.lag == 1 else 's'} late"
        self.status.show(text, final)


TELEMETRY_GRACE_S = 1.0
"""The longest wait, once the robots have gone, for the last counters of those that have not reported."""


def _logged(logs: Sequence[LogEntry], name: str) -> list[dict]:
    """The JSON events a world logged under ``name``."""
    return [json.loads(entry.text) for entry in logs if entry.name == name]


def interaction_neighbours(positions: np.ndarray, live: np.ndarray, reach: float) -> np.ndarray:
    """(N, N) bool: robot j is listed to robot i (both live, j != i, closer than ``reach``)."""
    pair = live[:, None] & live[None, :]
    np.fill_diagonal(pair, False)
    if math.isinf(reach):
        return pair
    gaps = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
    return pair & (gaps < reach)
