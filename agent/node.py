"""The robot node: one robot's NSB controller wrapped in a process that talks to the swarm.

The node fetches the scenario from the world's queryable, holds a liveliness token while it runs, and for
every sensed state the world sends it publishes its pose, gathers the poses of the neighbours the state
lists and sends its velocity command. The control law is ``robot_velocity``, the very function the
reference simulator's per-robot engine calls, so with the same inputs the command is the same to the bit.

Lockstep: the command for tick k is computed once the tick-k poses of every listed neighbour are in, or
when ``pose_deadline_s`` passes (then with the freshest pose of each neighbour, and the age recorded).
Realtime: the command is computed as soon as a sensed state arrives, with the latest poses; only the
first state of a world is answered as in lockstep (the world's clock starts once every robot has).

Neighbours are heard by key expression: the swarm-wide ``robot/*/pose`` when every robot interacts with
every other, or one ``robot/{j}/pose`` subscription per listed neighbour when the interaction function
has compact support smaller than the arena (then far-apart robots exchange nothing).

Recovery: a state repeated for a tick already answered means the world did not get the command, which
is sent again; a listed neighbour whose liveliness token this robot saw go (a crash, a partition) is not
waited for: its freshest pose is used, and its age recorded. When the world's token goes the robot keeps
its state and waits; when a world token comes back it starts over from whatever tick that world sends
(a restarted world resumes from its last recorded tick, which may be earlier than the robot's). A state
or pose whose time is not its tick's (damage that still decodes) is refused as invalid (``on_the_clock``).

Faults (``RobotFaults``): message faults are switched on the node's ``FaultyTransport`` by tick (those of
tick k+1 as soon as the command of tick k is sent, so that in lockstep every robot has switched before
any message of tick k+1 exists), and sensing and actuation faults (``Alterations``) wrap the control
law, by the tick of the state being processed. The control law itself is never touched.
"""

from __future__ import annotations

import asyncio
import logging
import math
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nsb_swarm.agent.controller import ControlOutput, robot_velocity
from nsb_swarm.protocol.bridge import Inbox, InboxClosedError
from nsb_swarm.protocol.config import UsualTick
from nsb_swarm.protocol.faults import FaultSpec, FaultyTransport, ScheduledFault, ScheduledFaults, is_active
from nsb_swarm.protocol.keys import Keys, RobotIds
from nsb_swarm.protocol.messages import (
    POSITION_BOUND_M,
    RANGE_CHECK,
    Command,
    Control,
    Pose,
    ProtocolError,
    SensedState,
    Telemetry,
    decode_scenario,
    encode,
    plausible_surroundings,
    plausible_xy,
    pose_fields,
)
from nsb_swarm.protocol.stats import StreamStats
from nsb_swarm.protocol.transport import Handle, LivelinessEvent, Sample, Transport
from nsb_swarm.world.scenario import Scenario, interaction_reach

_LOG = logging.getLogger("nsb_swarm.agent")

MODES = ("lockstep", "realtime")

ALTERATIONS = ("pose_noise", "stuck_velocity", "bias_velocity", "lie")
"""The sensing and actuation faults a robot's process applies around its control law (``Alterations``)."""

SENSING_STREAM = 1
"""Robot i's sensing noise draws from ``numpy.random.default_rng([seed, i, SENSING_STREAM])``, apart from
its fault layer's ``default_rng([seed, i])``."""


@dataclass(frozen=True)
class AgentOptions:
    """How one robot process behaves on the network.

    Attributes:
        robot_id: this robot's id, 0 <= id < N.
        mode: ``"lockstep"`` (wait for the neighbours' poses of each tick) or ``"realtime"``.
        pose_deadline_s: lockstep: the longest wait for the neighbours' poses of one tick, seconds.
        first_pose_deadline_s: the same for the first tick of a world (tick 0, or its first after it
            came back), in both modes, while the links between robots still form; never shorter than
            ``pose_deadline_s``, seconds.
        retransmit_s: lockstep: while waiting, re-publish the own pose and ask for the missing
            neighbours' latched poses after a retry delay (``config.retry_delay``) of at least this
            long, seconds.
        startup_timeout_s: the longest wait for the world's scenario, seconds.
        world_timeout_s: how long the robot waits for a world that has gone (it may be restarted and
            resume) before it gives up, seconds.
    """

    robot_id: int
    mode: str = "lockstep"
    pose_deadline_s: float = 1.0
    first_pose_deadline_s: float = 10.0
    retransmit_s: float = 0.1
    startup_timeout_s: float = 30.0
    world_timeout_s: float = 30.0


@dataclass(frozen=True)
class RobotFaults:
    """The faults one robot's process applies (``deploy.schedule.robot_events`` picks them).

    Attributes:
        events: message faults (``params`` a ``FaultSpec``; the node's transport must then be a
            ``FaultyTransport``) and faults named in ``ALTERATIONS``.
        seed: the run's fault seed (see ``SENSING_STREAM``).
    """

    events: tuple[ScheduledFault, ...] = ()
    seed: int = 0

    @property
    def message(self) -> list[ScheduledFault]:
        """The message faults, switched on the node's ``FaultyTransport``."""
        return [event for event in self.events if isinstance(event.params, FaultSpec)]

    @property
    def sensing(self) -> list[ScheduledFault]:
        """The sensing and actuation faults (``Alterations``)."""
        return [event for event in self.events if not isinstance(event.params, FaultSpec)]


class Alterations:
    """The sensing and actuation faults of one robot, in force by tick, around its control law.

    - ``pose_noise`` {sigma_m}: the position the robot believes (controls on and publishes) is the true
      one plus zero-mean Gaussian noise of sigma_m metres per axis, drawn afresh every tick;
    - ``lie`` {offset}: the pose it publishes (and serves) is its belief shifted by offset, metres;
    - ``stuck_velocity`` {velocity}: the command it sends is this velocity, m/s;
    - ``bias_velocity`` {bias}: the command it sends is the computed one plus bias, m/s.

    Several in force at once apply in schedule order. ``counts`` says how many values each altered.
    """

    def __init__(self, events: Sequence[ScheduledFault], dt: float, rng: np.random.Generator) -> None:
        """Hold ``events`` (faults of ``ALTERATIONS``) for a run of step ``dt`` seconds.

        Raises:
            ValueError: an event that is not one of ``ALTERATIONS``.
        """
        unknown = [event.fault for event in events if event.fault not in ALTERATIONS]
        if unknown:
            raise ValueError(f"not sensing or actuation faults: {unknown}")
        self.events = tuple(events)
        self.dt = dt
        self.rng = rng
        self.active: list[ScheduledFault] = []
        self.counts: Counter[str] = Counter()

    def advance(self, tick: int) -> None:
        """Put in force the faults whose window holds ``tick``."""
        self.active = [event for event in self.events if is_active(event, tick, self.dt)]

    def believed(self, position: np.ndarray) -> np.ndarray:
        """The robot's own position as it believes it this tick (m); draws the noise, so once a tick."""
        for event in self._apply("pose_noise"):
            position = position + self.rng.normal(0.0, event.params.sigma_m, 2)
        return position

    def published(self, belief: np.ndarray) -> np.ndarray:
        """The position the robot tells its neighbours, m."""
        for event in self._apply("lie"):
            belief = belief + np.asarray(event.params.offset)
        return belief

    def commanded(self, velocity: np.ndarray) -> np.ndarray:
        """The velocity the robot sends for the one its controller computed, m/s."""
        for event in self.active:
            if event.fault == "stuck_velocity":
                velocity = np.asarray(event.params.velocity, dtype=float)
            elif event.fault == "bias_velocity":
                velocity = velocity + np.asarray(event.params.bias)
            else:
                continue
            self.counts[event.fault_id] += 1
        return velocity

    def counters(self) -> dict[str, float]:
        """``fault.<id>.altered`` -> how many values each fault altered, for telemetry."""
        return {f"fault.{fault_id}.altered": float(n) for fault_id, n in sorted(self.counts.items())}

    def _apply(self, fault: str) -> list[ScheduledFault]:
        """The events of ``fault`` in force, each counted as altering one more value."""
        found = [event for event in self.active if event.fault == fault]
        for event in found:
            self.counts[event.fault_id] += 1
        return found


class TickPeriod:
    """How long ticks take here, start to start, to time retries: a retry sooner than twice the usual tick
    would only add traffic to a swarm that is merely slow (a big swarm on a busy machine), not one that
    lost data. Only clean ticks (no retry) teach it (``config.UsualTick``), as in the world."""

    def __init__(self, clock=time.monotonic) -> None:
        self.clock = clock
        self.last: float | None = None
        self.clean = True
        self.usual = UsualTick()

    @property
    def period(self) -> float:
        """The usual tick, s (0 before the first clean one)."""
        return self.usual.period

    def start_tick(self) -> None:
        """Note the start of a tick; the interval since the last start teaches the period if it was clean."""
        now = self.clock()
        if self.last is not None and self.clean:
            self.usual.learn(now - self.last)
        self.last = now
        self.clean = True

    def retried(self) -> None:
        """The tick under way needed a retry: its length says nothing about the usual tick."""
        self.clean = False

    def retry_interval(self, floor_s: float, stalled: int = 0) -> float:
        """The delay before the next retry, after ``stalled`` retries in a row that recovered nothing,
        seconds (``config.retry_delay`` of the usual tick)."""
        return self.usual.retry_delay(floor_s, stalled)


class NeighbourTable:
    """The swarm as one robot knows it: the freshest pose of every robot, its tick and its time."""

    def __init__(self, n_robots: int) -> None:
        """An empty table for ``n_robots`` robots (positions unknown, nan)."""
        self.positions = np.full((n_robots, 2), np.nan)
        self.ticks = np.full(n_robots, -1, dtype=np.int64)
        self.times = np.full(n_robots, np.nan)

    def update(self, robot_id: int, tick: int, t: float, x: float, y: float) -> bool:
        """Keep robot ``robot_id``'s pose of ``tick`` (time ``t``, s; position (x, y), m) if it is newer
        than what the table holds; returns whether it was kept."""
        if tick <= self.ticks[robot_id]:
            return False
        self.positions[robot_id] = (x, y)
        self.ticks[robot_id] = tick
        self.times[robot_id] = t
        return True

    def missing(self, expected: np.ndarray, tick: int) -> np.ndarray:
        """Ids among ``expected`` whose pose of ``tick`` (or later) has not arrived."""
        return expected[self.ticks[expected] < tick]


CLOCK_CHECK = "clock"
"""``StreamStats.invalid_by_kind`` class of a state or pose whose time is not its tick's."""


def on_the_clock(tick: int, t: float, dt: float) -> bool:
    """Whether simulated time ``t`` is tick ``tick``'s, k dt, within half a step ``dt`` (all seconds).

    A byte damaged in transit may still decode; in the tick it would make a state or pose from the far
    future, which would then shadow every genuine one. Tick and time are sent side by side, so such damage
    shows here.
    """
    return abs(t - tick * dt) < dt / 2


def max_age(table: NeighbourTable, used: np.ndarray, state: SensedState, in_ticks: bool) -> float:
    """Age of the oldest neighbour pose used: ticks (lockstep) or simulated seconds (realtime)."""
    if not used.size:
        return 0.0
    ages = state.tick - table.ticks[used] if in_ticks else state.t - table.times[used]
    return max(float(np.max(ages)), 0.0)


def command_from(
    i: int, state: SensedState, out: ControlOutput, used: int, age: float, velocity: np.ndarray
) -> Command:
    """The command message of robot ``i`` for ``state``'s tick: ``velocity`` (m/s) to apply, and the
    controller's output it came from."""
    sigma_o = float(out.sigma_o[0])
    return Command(
        robot_id=i,
        tick=state.tick,
        velocity=velocity,
        active=out.active[0],
        V=float(out.V[0]),
        independence=float(out.independence[0]),
        singular=bool(out.singular[0]),
        stalled=bool(out.stalled[0]),
        neighbours_heard=used,
        max_age=age,
        saturated=bool(out.saturated[0]),
        sigma_o=sigma_o if math.isfinite(sigma_o) else None,
        stamp=time.time(),
    )


class PoseSubscriptions:
    """Which pose keys a robot listens to: the swarm-wide wildcard, or one key per listed neighbour."""

    def __init__(self, transport: Transport, keys: Keys, sink, per_neighbour: bool, own: int) -> None:
        """Listen on ``transport`` for the run's ``keys``, passing samples to ``sink`` (never robot
        ``own``'s: the swarm-wide wildcard would also hear this robot's own pose)."""
        self.transport, self.keys, self.sink = transport, keys, sink
        self.per_neighbour = per_neighbour
        self.handles: dict[int, Handle] = {}
        if not per_neighbour:
            own_key = keys.pose(own)
            transport.subscribe_callback(keys.poses, lambda sample: sample.key == own_key or sink(sample))

    def follow(self, neighbours: np.ndarray) -> list[int]:
        """Listen to exactly ``neighbours`` (per-neighbour mode); returns the ids newly subscribed."""
        if not self.per_neighbour:
            return []
        wanted = set(neighbours.tolist())
        for j in set(self.handles) - wanted:
            self.handles.pop(j).undeclare()
        added = sorted(wanted - set(self.handles))
        for j in added:
            self.handles[j] = self.transport.subscribe_callback(self.keys.pose(j), self.sink)
        return added


class NotInThisRunError(Exception):
    """The robot's id is not one of the run's: the world's scenario has fewer robots."""


class RobotNode:
    """One robot on the network; ``await run()`` until the world stops the swarm or the node is stopped.

    Attributes:
        stats: per-stream counters (state, pose, control, command).
        counts: the node's own counters: ``pose_deadline_misses`` (ticks computed without every
            reachable neighbour's pose), ``commands_resent`` (a repeated state answered again),
            ``world_returns`` (a world came back and the robot started over).
        belief: the robot's own position as this tick's command uses it, m (``Alterations.believed``).
        told: the position this tick's pose tells the swarm, m (``Alterations.published``).
        commanding: set once the robot has sent its first command (it has joined a running swarm).
        gave_up: the node stopped because the world had been gone for its world timeout.
        asked_again: the world has re-sent the state of the tick under way (our command is late): the
            robot retries at once instead of after its own, possibly backed-off, retry delay.
        taken: the state the robot last took up; a newer one replacing another it never took up (a
            realtime robot behind the world's clock) counts that one as dropped.
    """

    def __init__(
        self, transport: Transport, keys: Keys, options: AgentOptions, faults: RobotFaults = RobotFaults()
    ) -> None:
        """Bind the node to a transport (which the caller owns and closes) and to the run's keys.

        Raises:
            ValueError: unknown mode, or a fault that is neither a message fault nor in ``ALTERATIONS``.
            TypeError: message faults without a ``FaultyTransport`` to apply them.
        """
        if options.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {options.mode!r}")
        if faults.message and not isinstance(transport, FaultyTransport):
            raise TypeError("message faults need the node's transport to be a FaultyTransport")
        self.transport = transport
        self.keys = keys
        self.options = options
        self.i = options.robot_id
        self.state_key = keys.state(self.i)
        self.robot_of = RobotIds(keys)
        self.faults = faults
        self.stats = {name: StreamStats(name) for name in ("state", "pose", "control", "command")}
        self.counts: Counter[str] = Counter()
        self.events: Inbox[Sample | LivelinessEvent] = Inbox()
        self.stopping = asyncio.Event()
        self.stop_reason = ""
        self.gave_up = False
        self.world_gone_since: float | None = None
        self.state: SensedState | None = None
        self.taken: SensedState | None = None
        self.done = -1
        self.asked_again = False
        self.tick_period = TickPeriod()
        self.epoch = 0
        self.last_pose: bytes | None = None
        self.last_command: bytes | None = None
        self.belief: np.ndarray | None = None
        self.told: np.ndarray | None = None
        self.commanding = asyncio.Event()

    def stop(self, reason: str) -> None:
        """Ask the node to finish (from a signal handler, say)."""
        self.stop_reason = self.stop_reason or reason
        self.stopping.set()
        self.events.close()

    async def run(self) -> str:
        """Join the swarm and follow the world's ticks; returns why the node stopped."""
        scenario = await self._fetch_scenario()
        if scenario is None:
            return self.stop_reason  # stopped while waiting for the world: it had nothing to do yet
        self.scenario = scenario
        self.n, self.steps = self.scenario.n_robots, self.scenario.steps
        if self.i >= self.n:
            raise NotInThisRunError(f"id {self.i} is outside this run's robots 0..{self.n - 1}")
        self.table = NeighbourTable(self.n)
        self.unreachable = np.zeros(self.n, dtype=bool)
        self._arm_faults(self.scenario.dt)
        per_neighbour = math.isfinite(interaction_reach(self.scenario))
        # Poses are batched: the loop wakes once the poses it waits for are in, not once per pose.
        self.poses = PoseSubscriptions(
            self.transport, self.keys, self.events.push_batched, per_neighbour, own=self.i
        )
        for keyexpr in (self.state_key, self.keys.control):
            self.transport.subscribe_callback(keyexpr, self.events.push)
        self.transport.serve(self.keys.pose(self.i), lambda: self.last_pose)
        for keyexpr in (self.keys.world_alive, self.keys.robots_alive):
            self.transport.liveliness_callback(keyexpr, self.events.push)
        # The token comes last: when the world sees it, this robot already listens to its state.
        self.transport.declare_token(self.keys.alive(self.i))
        try:
            await self._follow_ticks()
        except InboxClosedError:
            pass
        finally:
            self._report_counters()
        return self.stop_reason or "inbox closed"

    def _arm_faults(self, dt: float) -> None:
        """Bind the faults to the run's step ``dt`` (s), now that the scenario is known."""
        message = self.faults.message
        self.scheduled = ScheduledFaults(self.transport, message, dt) if message else None
        rng = np.random.default_rng([self.faults.seed, self.i, SENSING_STREAM])
        self.alterations = Alterations(self.faults.sensing, dt, rng)

    async def _fetch_scenario(self) -> Scenario | None:
        """The world's scenario; None if the node is stopped first.

        Raises:
            TimeoutError: no usable scenario within the startup timeout.
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.options.startup_timeout_s
        while loop.time() < deadline and not self.stopping.is_set():
            for sample in await self.transport.query(self.keys.scenario, timeout=1.0):
                try:
                    return Scenario.from_dict(decode_scenario(sample.payload))
                except Exception as error:  # a foreign or broken scenario: say so, keep asking
                    _LOG.warning("robot %d: unusable scenario reply: %s", self.i, error)
            await asyncio.sleep(0.05)
        if self.stopping.is_set():
            return None
        raise TimeoutError(f"no scenario on {self.keys.scenario} within {self.options.startup_timeout_s} s")

    def telemetry_fields(self) -> dict[str, float]:
        """Every counter of this robot by name: ``<stream>.<counter>`` (sent, received, invalid, dropped),
        ``node.<count>`` (see ``counts``) and the faults' ``fault.<id>...`` counters."""
        fields = {
            f"{name}.{counter}": float(value)
            for name, stats in self.stats.items()
            for counter, value in stats.as_dict().items()
        }
        fields.update({f"node.{name}": float(value) for name, value in sorted(self.counts.items())})
        if self.scheduled is not None:
            fields.update(self.scheduled.counters())
        fields.update(self.alterations.counters())
        return fields

    def _report_counters(self) -> None:
        """Publish this robot's counters (``telemetry_fields``) as telemetry."""
        telemetry = Telemetry(self.i, self.telemetry_fields())
        self.transport.put(self.keys.telemetry(self.i), encode(telemetry), "telemetry")

    # --- receiving -------------------------------------------------------------------------------------

    def _handle(self, item: Sample | LivelinessEvent) -> None:
        """Fold one event into the node's state; invalid payloads are counted and dropped."""
        if isinstance(item, LivelinessEvent):
            self._token(item)
        elif item.key == self.keys.control:
            control = self.stats["control"].decode_or_count(item.payload, Control, key=item.key)
            if control is not None and control.kind == "stop":
                self.stop(f"stopped by the world: {control.reason}")
        elif item.key == self.state_key:
            self._handle_state(item)
        else:
            self._handle_pose(item)

    def _token(self, event: LivelinessEvent) -> None:
        """The world's token (gone: wait for it; back: start over) or a robot's (gone: do not wait for it)."""
        if event.key != self.keys.world_alive:
            robot = self.robot_of(event.key)
            if 0 <= robot < self.n:
                self.unreachable[robot] = not event.alive
        elif not event.alive:
            self.world_gone_since = time.monotonic()
        elif self.world_gone_since is not None:
            self.world_gone_since = None
            self._rewind()

    def _rewind(self) -> None:
        """Forget the ticks of the world that went: the new one may resume from an earlier tick."""
        self.state = None
        self.done = -1
        self.epoch += 1
        self.table = NeighbourTable(self.n)
        self.last_pose = None  # a pose of the old world's ticks must not answer the new world's queries
        self.last_command = None
        self.counts["world_returns"] += 1

    def _decode_timed(self, stream: str, item: Sample, cls: type, robot_id: int):
        """Decode a state or pose, refusing (as invalid) one whose time is not its tick's or whose
        position is not ``plausible``."""
        stats = self.stats[stream]
        message = stats.decode_or_count(item.payload, cls, self.n, key=item.key, robot_id=robot_id)
        if message is None:
            return None
        x, y = message.position.tolist()
        return message if self._in_time_and_place(stats, item.key, message.tick, message.t, x, y) else None

    def _in_time_and_place(
        self, stats: StreamStats, key: str, tick: int, t: float, x: float, y: float
    ) -> bool:
        """Whether a received state or pose (tick, time t in s, position (x, y) in m) is ``on_the_clock``,
        of a tick the run has and ``plausible``; else it is refused as invalid."""
        if not on_the_clock(tick, t, self.scenario.dt):
            stats.refuse(CLOCK_CHECK, f"a message on {key} whose time is not its tick's")
            return False
        if tick >= self.steps:
            # No world plays it: kept, it would shadow every genuine state or pose of the run after it.
            last = self.steps - 1
            stats.refuse(CLOCK_CHECK, f"a message on {key} for tick {tick}, beyond the run's last ({last})")
            return False
        if not plausible_xy(x, y):
            stats.refuse(RANGE_CHECK, f"a message on {key} placing a robot beyond {POSITION_BOUND_M} m")
            return False
        return True

    def _handle_state(self, item: Sample) -> None:
        state = self._decode_timed("state", item, SensedState, self.i)
        if state is None:
            return
        if not plausible_surroundings(state):
            self.stats["state"].refuse(
                RANGE_CHECK, f"a state on {item.key} with a point beyond {POSITION_BOUND_M} m"
            )
            return
        if self.state is None or state.tick > self.state.tick:
            if self.state is not None and self.state is not self.taken:
                self.stats["state"].dropped += 1  # superseded before the robot took it up (realtime)
            self.state = state
            return
        self.stats["state"].dropped += 1
        if state.tick == self.done and self.last_command is not None:
            # The world asks again: our command for that tick was lost on the way.
            self.transport.put(self.keys.command(self.i), self.last_command, "command")
            self.stats["command"].sent += 1
            self.counts["commands_resent"] += 1
        elif state.tick == self.state.tick:
            self.asked_again = True  # the world waits for our command: retry now, whatever our backoff

    def _handle_pose(self, item: Sample) -> None:
        """Fold a neighbour's pose into the table (never our own: ``PoseSubscriptions`` keeps it out).

        A pose in the form conforming senders write is read by ``pose_fields`` (N - 1 of them a tick);
        any other payload gets the full ``decode``, which accepts it or says why not.
        """
        j, stats = self.robot_of(item.key), self.stats["pose"]
        fields = pose_fields(item.payload, self.n, j)
        if fields is not None:
            stats.received += 1
            tick, t, x, y, _ = fields
            if not self._in_time_and_place(stats, item.key, tick, t, x, y):
                return
        else:
            pose = self._decode_timed("pose", item, Pose, j)
            if pose is None:
                return
            tick, t, (x, y) = pose.tick, pose.t, pose.position.tolist()
        if not self.table.update(j, tick, t, x, y):
            stats.dropped += 1  # an older or repeated pose

    def _drain(self) -> None:
        for item in self.events.drain():
            self._handle(item)

    async def _next_events(self, timeout: float, poses: int | None = None) -> None:
        """Wait (at most ``timeout`` s) for an event other than a pose, or for ``poses`` poses (None: any
        number; poses alone then do not end the wait), and fold in everything queued."""
        quorum = sys.maxsize if poses is None else poses
        if not await self.events.wait(max(timeout, 0.0), quorum) and self.events.closed:
            raise InboxClosedError
        self._drain()
        gone = self.world_gone_since
        if gone is not None and time.monotonic() - gone > self.options.world_timeout_s:
            self.gave_up = True
            self.stop(f"the world has been gone for more than {self.options.world_timeout_s:g} s")

    # --- the tick --------------------------------------------------------------------------------------

    async def _follow_ticks(self) -> None:
        while not self.stopping.is_set():
            state = self.state
            if state is None or state.tick <= self.done:
                await self._next_events(timeout=1.0)
                continue
            epoch, self.taken = self.epoch, state
            self.tick_period.start_tick()
            added = self._begin_tick(state)
            if self.options.mode == "lockstep" or self.done < 0:
                # In realtime too, the first tick of a world is a barrier: its command uses every
                # neighbour's pose of that tick, and the world's clock starts once the swarm is there.
                await self._await_poses(state, asked=added)
            if self.epoch == epoch and self._send_command(state):  # else the world came back: start over
                self.done = state.tick
                self.commanding.set()
                # The next tick's message faults go in force now: in lockstep every robot has switched
                # before the world announces that tick, so none of its messages meets the old set.
                self._switch_faults(state.tick + 1)

    def _switch_faults(self, tick: int) -> None:
        """Put the message faults of ``tick`` in force."""
        if self.scheduled is not None:
            self.scheduled.advance(tick)
            self._drain()  # a partition switched on or off hides or shows tokens at once

    def _begin_tick(self, state: SensedState) -> list[int]:
        """Put this tick's faults in force, form the belief, follow the neighbours and publish our pose;
        returns the neighbours newly subscribed."""
        self._switch_faults(state.tick)
        self.alterations.advance(state.tick)
        self.belief = self.alterations.believed(state.position)
        self.told = self.alterations.published(self.belief)
        added = self.poses.follow(state.neighbours)
        self._publish_pose(state)
        return added

    async def _await_poses(self, state: SensedState, asked: list[int]) -> None:
        """Wait for the listed neighbours' tick-k poses, re-publishing ours and asking for theirs; robots
        whose tokens are gone are not waited for."""
        loop = asyncio.get_running_loop()
        budget = self.options.pose_deadline_s
        if self.done < 0:  # the first tick of this world
            budget = max(budget, self.options.first_pose_deadline_s)
        deadline = loop.time() + budget
        if asked:
            await self._ask_for_poses(asked)  # new subscriptions may have missed this tick's poses
        stalled, self.asked_again = 0, False
        next_retry = loop.time() + self.tick_period.retry_interval(self.options.retransmit_s)
        while (missing := self._missing(state)).size and not self.stopping.is_set():
            now = loop.time()
            if self.state is not state:
                return  # the world moved on without us, or went: use the freshest we have
            if now >= deadline:
                self.counts["pose_deadline_misses"] += 1
                return
            if now >= next_retry or self.asked_again:
                self.asked_again = False
                self._publish_pose(state)
                await self._ask_for_poses(missing.tolist())
                # Answers mean those poses had been sent and lost: ask again soon. No answer means the
                # neighbours have not sent yet: back off, so that a slow big swarm is not flooded.
                stalled = 0 if self._missing(state).size < missing.size else stalled + 1
                self.tick_period.retried()
                next_retry = loop.time() + self.tick_period.retry_interval(self.options.retransmit_s, stalled)
            await self._next_events(timeout=min(deadline, next_retry) - loop.time(), poses=missing.size)

    def _missing(self, state: SensedState) -> np.ndarray:
        reachable = state.neighbours[~self.unreachable[state.neighbours]]
        return self.table.missing(reachable, state.tick)

    async def _ask_for_poses(self, robots: list[int]) -> None:
        """Query the latched poses of ``robots`` and fold in the answers."""
        timeout = self.options.retransmit_s
        answers = await asyncio.gather(*(self.transport.query(self.keys.pose(j), timeout) for j in robots))
        for samples in answers:
            for sample in samples:
                self._handle_pose(sample)

    # --- sending ---------------------------------------------------------------------------------------

    def _publish_pose(self, state: SensedState) -> None:
        pose = Pose(robot_id=self.i, tick=state.tick, t=state.t, position=self.told, stamp=time.time())
        self.last_pose = encode(pose)
        self.transport.put(self.keys.pose(self.i), self.last_pose, "pose")
        self.stats["pose"].sent += 1

    def _send_command(self, state: SensedState) -> bool:
        """Compute and send the command answering ``state``; False if the control law's answer is not a
        valid command (numbers that overflowed: the state was damage that passed every check), in which
        case the state is refused as invalid and the world's next copy of it is taken up instead."""
        used = state.neighbours[self.table.ticks[state.neighbours] >= 0]
        known = np.zeros(self.n, dtype=bool)
        known[used] = True
        positions = self.table.positions.copy()
        positions[self.i] = self.belief
        params = self.scenario.params
        out = robot_velocity(self.i, positions, known, state.obstacles, state.d_o, state.goal, params)
        age = max_age(self.table, used, state, in_ticks=self.options.mode == "lockstep")
        velocity = self.alterations.commanded(out.u[0])
        try:
            command = command_from(self.i, state, out, int(used.size), age, velocity)
        except ProtocolError as error:
            self.stats["state"].refuse(
                RANGE_CHECK, f"the command for state {state.tick} would be invalid: {error}"
            )
            if self.state is state:
                self.state = None
            return False
        self.last_command = encode(command)
        self.transport.put(self.keys.command(self.i), self.last_command, "command")
        self.stats["command"].sent += 1
        return True
