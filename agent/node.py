"""The robot node: one robot's NSB controller wrapped in a process that talks to the swarm.

The node fetches the scenario from the world's queryable, holds a liveliness token while it runs, and for
every sensed state the world sends it publishes its pose, gathers the poses of the neighbours the state
lists and sends its velocity command. The control law is ``robot_velocity``, the very function the
reference simulator's per-robot engine calls, so with the same inputs the command is the same to the bit.

Lockstep: the command for tick k is computed once the tick-k poses of every listed neighbour are in, or
when ``pose_deadline_s`` passes (then with the freshest pose of each neighbour, and the age recorded).
Realtime: the command is computed as soon as a sensed state arrives, with the latest poses.

Neighbours are heard by key expression: the swarm-wide ``robot/*/pose`` when every robot interacts with
every other, or one ``robot/{j}/pose`` subscription per listed neighbour when the interaction function
has compact support smaller than the arena (then far-apart robots exchange nothing).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from nsb_swarm.agent.controller import ControlOutput, robot_velocity
from nsb_swarm.protocol.bridge import Inbox, InboxClosedError
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.messages import (
    Command,
    Control,
    Pose,
    SensedState,
    Telemetry,
    decode_scenario,
    encode,
)
from nsb_swarm.protocol.stats import StreamStats
from nsb_swarm.protocol.transport import Handle, LivelinessEvent, Sample, Transport
from nsb_swarm.world.scenario import Scenario, interaction_reach

_LOG = logging.getLogger("nsb_swarm.agent")

MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class AgentOptions:
    """How one robot process behaves on the network.

    Attributes:
        robot_id: this robot's id, 0 <= id < N.
        mode: ``"lockstep"`` (wait for the neighbours' poses of each tick) or ``"realtime"``.
        pose_deadline_s: lockstep: the longest wait for the neighbours' poses of one tick, seconds.
        retransmit_s: lockstep: while waiting, re-publish the own pose and ask for the missing
            neighbours' latched poses this often, seconds.
        startup_timeout_s: the longest wait for the world's scenario, seconds.
        world_timeout_s: how long the robot waits for a world that has gone (it may be restarted and
            resume) before it gives up, seconds.
    """

    robot_id: int
    mode: str = "lockstep"
    pose_deadline_s: float = 2.0
    retransmit_s: float = 0.1
    startup_timeout_s: float = 30.0
    world_timeout_s: float = 30.0


class NeighbourTable:
    """The swarm as one robot knows it: the freshest pose of every robot, its tick and its time."""

    def __init__(self, n_robots: int) -> None:
        """An empty table for ``n_robots`` robots (positions unknown, nan)."""
        self.positions = np.full((n_robots, 2), np.nan)
        self.ticks = np.full(n_robots, -1, dtype=np.int64)
        self.times = np.full(n_robots, np.nan)

    def update(self, pose: Pose) -> bool:
        """Keep ``pose`` if it is newer than what the table holds; returns whether it was kept."""
        j = pose.robot_id
        if pose.tick <= self.ticks[j]:
            return False
        self.positions[j] = pose.position
        self.ticks[j] = pose.tick
        self.times[j] = pose.t
        return True

    def missing(self, expected: np.ndarray, tick: int) -> np.ndarray:
        """Ids among ``expected`` whose pose of ``tick`` (or later) has not arrived."""
        return expected[self.ticks[expected] < tick]


def max_age(table: NeighbourTable, used: np.ndarray, state: SensedState, in_ticks: bool) -> float:
    """Age of the oldest neighbour pose used: ticks (lockstep) or simulated seconds (realtime)."""
    if not used.size:
        return 0.0
    ages = state.tick - table.ticks[used] if in_ticks else state.t - table.times[used]
    return max(float(np.max(ages)), 0.0)


def command_from(i: int, state: SensedState, out: ControlOutput, used: int, age: float) -> Command:
    """The command message of robot ``i`` for ``state``'s tick from the controller's output."""
    sigma_o = float(out.sigma_o[0])
    return Command(
        robot_id=i,
        tick=state.tick,
        velocity=out.u[0],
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

    def __init__(self, transport: Transport, keys: Keys, sink, per_neighbour: bool) -> None:
        self.transport, self.keys, self.sink = transport, keys, sink
        self.per_neighbour = per_neighbour
        self.handles: dict[int, Handle] = {}
        if not per_neighbour:
            transport.subscribe_callback(keys.poses, sink)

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


class RobotNode:
    """One robot on the network; ``await run()`` until the world stops the swarm or the node is stopped."""

    def __init__(self, transport: Transport, keys: Keys, options: AgentOptions) -> None:
        """Bind the node to a transport (which the caller owns and closes) and to the run's keys."""
        if options.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {options.mode!r}")
        self.transport = transport
        self.keys = keys
        self.options = options
        self.i = options.robot_id
        self.stats = {name: StreamStats(name) for name in ("state", "pose", "control", "command")}
        self.events: Inbox[Sample | LivelinessEvent] = Inbox()
        self.stopping = asyncio.Event()
        self.stop_reason = ""
        self.world_gone_since: float | None = None
        self.state: SensedState | None = None
        self.last_pose: bytes | None = None

    def stop(self, reason: str) -> None:
        """Ask the node to finish (from a signal handler, say)."""
        self.stop_reason = self.stop_reason or reason
        self.stopping.set()
        self.events.close()

    async def run(self) -> str:
        """Join the swarm and follow the world's ticks; returns why the node stopped."""
        self.scenario = await self._fetch_scenario()
        self.n = self.scenario.n_robots
        self.table = NeighbourTable(self.n)
        per_neighbour = math.isfinite(interaction_reach(self.scenario))
        self.poses = PoseSubscriptions(self.transport, self.keys, self.events.push, per_neighbour)
        for keyexpr in (self.keys.state(self.i), self.keys.control):
            self.transport.subscribe_callback(keyexpr, self.events.push)
        self.transport.serve(self.keys.pose(self.i), lambda: self.last_pose)
        self.transport.liveliness_callback(self.keys.world_alive, self.events.push)
        # The token comes last: when the world sees it, this robot already listens to its state.
        self.transport.declare_token(self.keys.alive(self.i))
        try:
            await self._follow_ticks()
        except InboxClosedError:
            pass
        finally:
            self._report_counters()
        return self.stop_reason or "inbox closed"

    async def _fetch_scenario(self) -> Scenario:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.options.startup_timeout_s
        while loop.time() < deadline and not self.stopping.is_set():
            for sample in await self.transport.query(self.keys.scenario, timeout=1.0):
                try:
                    return Scenario.from_dict(decode_scenario(sample.payload))
                except Exception as error:  # a foreign or broken scenario: say so, keep asking
                    _LOG.warning("robot %d: unusable scenario reply: %s", self.i, error)
            await asyncio.sleep(0.05)
        raise TimeoutError(
            f"robot {self.i}: no scenario on {self.keys.scenario} within {self.options.startup_timeout_s} s"
        )

    def _report_counters(self) -> None:
        """Publish this robot's per-stream counters (sent, received, invalid, dropped) as telemetry."""
        fields = {
            f"{name}.{counter}": float(value)
            for name, stats in self.stats.items()
            for counter, value in stats.as_dict().items()
        }
        self.transport.put(self.keys.telemetry(self.i), encode(Telemetry(self.i, fields)), "telemetry")

    # --- receiving -------------------------------------------------------------------------------------

    def _handle(self, item: Sample | LivelinessEvent) -> None:
        """Fold one event into the node's state; invalid payloads are counted and dropped."""
        if isinstance(item, LivelinessEvent):
            self.world_gone_since = None if item.alive else time.monotonic()
        elif item.key == self.keys.control:
            control = self.stats["control"].decode_or_count(item.payload, Control, key=item.key)
            if control is not None and control.kind == "stop":
                self.stop(f"stopped by the world: {control.reason}")
        elif item.key == self.keys.state(self.i):
            state = self.stats["state"].decode_or_count(
                item.payload, SensedState, self.n, key=item.key, robot_id=self.i
            )
            if state is not None and (self.state is None or state.tick > self.state.tick):
                self.state = state
            elif state is not None:
                self.stats["state"].dropped += 1
        else:
            self._handle_pose(item)

    def _handle_pose(self, item: Sample) -> None:
        robot = _robot_of(self.keys, item.key)
        if robot == self.i:
            return  # our own pose, heard through the swarm-wide subscription
        pose = self.stats["pose"].decode_or_count(item.payload, Pose, self.n, key=item.key, robot_id=robot)
        if pose is not None and not self.table.update(pose):
            self.stats["pose"].dropped += 1  # an older or repeated pose

    async def _next_events(self, timeout: float) -> None:
        """Wait for events (at most ``timeout`` s) and fold them all in."""
        if not await self.events.wait(max(timeout, 0.0)) and self.events.closed:
            raise InboxClosedError
        for item in self.events.drain():
            self._handle(item)
        gone = self.world_gone_since
        if gone is not None and time.monotonic() - gone > self.options.world_timeout_s:
            self.stop(f"the world has been gone for more than {self.options.world_timeout_s} s")

    # --- the tick --------------------------------------------------------------------------------------

    async def _follow_ticks(self) -> None:
        done = -1
        while not self.stopping.is_set():
            if self.state is None or self.state.tick <= done:
                await self._next_events(timeout=1.0)
                continue
            state = self.state
            added = self.poses.follow(state.neighbours)
            self._publish_pose(state)
            if self.options.mode == "lockstep":
                await self._await_poses(state, asked=added)
            self._send_command(state)
            done = state.tick

    async def _await_poses(self, state: SensedState, asked: list[int]) -> None:
        """Wait for the listed neighbours' tick-k poses, re-publishing ours and asking for theirs."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.options.pose_deadline_s
        if asked:
            await self._ask_for_poses(asked)  # new subscriptions may have missed this tick's poses
        next_retry = loop.time() + self.options.retransmit_s
        while (
            missing := self.table.missing(state.neighbours, state.tick)
        ).size and not self.stopping.is_set():
            now = loop.time()
            if now >= deadline or self.state.tick > state.tick:
                return  # deadline passed, or the world moved on without us: use the freshest we have
            if now >= next_retry:
                self._publish_pose(state)
                await self._ask_for_poses(missing.tolist())
                next_retry = loop.time() + self.options.retransmit_s
            await self._next_events(timeout=min(deadline, next_retry) - loop.time())

    async def _ask_for_poses(self, robots: list[int]) -> None:
        """Query the latched poses of ``robots`` and fold in the answers."""
        timeout = self.options.retransmit_s
        answers = await asyncio.gather(*(self.transport.query(self.keys.pose(j), timeout) for j in robots))
        for samples in answers:
            for sample in samples:
                self._handle_pose(sample)

    # --- sending ---------------------------------------------------------------------------------------

    def _publish_pose(self, state: SensedState) -> None:
        pose = Pose(robot_id=self.i, tick=state.tick, t=state.t, position=state.position, stamp=time.time())
        self.last_pose = encode(pose)
        self.transport.put(self.keys.pose(self.i), self.last_pose, "pose")
        self.stats["pose"].sent += 1

    def _send_command(self, state: SensedState) -> None:
        used = state.neighbours[self.table.ticks[state.neighbours] >= 0]
        known = np.zeros(self.n, dtype=bool)
        known[used] = True
        positions = self.table.positions.copy()
        positions[self.i] = state.position
        params = self.scenario.params
        out = robot_velocity(self.i, positions, known, state.obstacles, state.d_o, state.goal, params)
        age = max_age(self.table, used, state, in_ticks=self.options.mode == "lockstep")
        command = command_from(self.i, state, out, int(used.size), age)
        self.transport.put(self.keys.command(self.i), encode(command), "command")
        self.stats["command"].sent += 1


def _robot_of(keys: Keys, key: str) -> int:
    try:
        return keys.robot_id(key)
    except ValueError:
        return -1
