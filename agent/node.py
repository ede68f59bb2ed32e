"""The robot node: one robot's NSB controller wrapped in a process that talks to the swarm.

The node fetches the scenario from the world's queryable, holds a liveliness token while it runs, and for
every tick the world announces it publishes its pose, gathers its neighbours' poses and sends its
velocity command. The control law is ``robot_velocity``, the very function the reference simulator's
per-robot engine calls, so with the same inputs the command is the same to the last bit.

Lockstep: the command for tick k is computed once the tick-k poses of every live neighbour are in, or when
``pose_deadline_s`` passes (then with the freshest pose of each neighbour, and the age recorded).
Realtime: the command is computed as soon as a sensed state arrives, with the latest poses.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

import numpy as np

from nsb_swarm.agent.controller import robot_velocity
from nsb_swarm.protocol.bridge import Inbox, InboxClosedError
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.messages import (
    Command,
    Control,
    Pose,
    SensedState,
    Telemetry,
    Tick,
    decode_scenario,
    encode,
)
from nsb_swarm.protocol.stats import StreamStats
from nsb_swarm.protocol.transport import LivelinessEvent, Sample, Transport
from nsb_swarm.world.scenario import Scenario

_LOG = logging.getLogger("nsb_swarm.agent")

MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class AgentOptions:
    """How one robot process behaves on the network.

    Attributes:
        robot_id: this robot's id, 0 <= id < N.
        mode: ``"lockstep"`` (wait for the neighbours' poses of each tick) or ``"realtime"``.
        pose_deadline_s: lockstep: the longest wait for the neighbours' poses of one tick, seconds.
        retransmit_s: lockstep: while waiting, re-publish the own pose this often, seconds (covers links
            between robots that form after the first publication; a repeated pose is idempotent).
        startup_timeout_s: the longest wait for the world's scenario, seconds.
        world_timeout_s: how long the robot waits for a world that has gone (it may be restarted) before
            it gives up, seconds.
    """

    robot_id: int
    mode: str = "lockstep"
    pose_deadline_s: float = 2.0
    retransmit_s: float = 0.1
    startup_timeout_s: float = 30.0
    world_timeout_s: float = 30.0


class NeighbourTable:
    """The swarm as one robot knows it: the freshest pose of every robot and when it was taken."""

    def __init__(self, n_robots: int) -> None:
        """An empty table for ``n_robots`` robots (positions unknown, nan)."""
        self.positions = np.full((n_robots, 2), np.nan)
        self.ticks = np.full(n_robots, -1, dtype=np.int64)
        self.stamps = np.full(n_robots, np.nan)

    def update(self, pose: Pose) -> bool:
        """Keep ``pose`` if it is newer than what the table holds; returns whether it was kept."""
        j = pose.robot_id
        if pose.tick < self.ticks[j]:
            return False
        self.positions[j] = pose.position
        self.ticks[j] = pose.tick
        self.stamps[j] = pose.stamp
        return True

    def forget(self, j: int) -> None:
        """Drop robot ``j`` (it left the swarm)."""
        self.positions[j] = np.nan
        self.ticks[j] = -1
        self.stamps[j] = np.nan

    def missing(self, expected: np.ndarray, tick: int) -> np.ndarray:
        """Mask of the expected robots whose pose of ``tick`` (or later) has not arrived."""
        return expected & (self.ticks < tick)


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
        self.stats = {name: StreamStats(name) for name in ("state", "tick", "pose", "control", "command")}
        self.events: Inbox[Sample | LivelinessEvent] = Inbox()
        self.stopping = asyncio.Event()
        self.stop_reason = ""
        self.world_present = True
        self.live: np.ndarray | None = None
        self.live_tick = -1
        self.state: SensedState | None = None
        self.commands_sent = 0

    def stop(self, reason: str) -> None:
        """Ask the node to finish (from a signal handler, say)."""
        self.stop_reason = self.stop_reason or reason
        self.stopping.set()
        self.events.close()

    async def run(self) -> str:
        """Join the swarm and follow the world's ticks; returns why the node stopped."""
        scenario = await self._fetch_scenario()
        self.n = scenario.n_robots
        self.scenario = scenario
        self.table = NeighbourTable(self.n)
        for keyexpr in (self.keys.state(self.i), self.keys.tick, self.keys.control, self.keys.poses):
            self.transport.subscribe_callback(keyexpr, self.events.push)
        self.transport.liveliness_callback(self.keys.world_alive, self.events.push)
        # The token comes last: when the world sees it, this robot already listens to its state.
        self.transport.declare_token(self.keys.alive(self.i))
        try:
            if self.options.mode == "lockstep":
                await self._lockstep()
            else:
                await self._realtime()
        except InboxClosedError:
            pass
        finally:
            self._report_counters()
        return self.stop_reason or "inbox closed"

    def _report_counters(self) -> None:
        """Publish this robot's per-stream counters (sent, received, invalid, dropped) as telemetry."""
        fields = {
            f"{name}.{counter}": float(value)
            for name, stats in self.stats.items()
            for counter, value in stats.as_dict().items()
        }
        telemetry = Telemetry(robot_id=self.i, fields=fields)
        self.transport.put(self.keys.telemetry(self.i), encode(telemetry), "telemetry")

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

    # --- receiving -------------------------------------------------------------------------------------

    def _handle(self, item: Sample | LivelinessEvent) -> None:
        """Fold one event into the node's state; invalid payloads are counted and dropped."""
        if isinstance(item, LivelinessEvent):
            self.world_present = item.alive
            self._world_gone_since = None if item.alive else time.monotonic()
            return
        key = item.key
        if key == self.keys.tick:
            tick = self.stats["tick"].decode_or_count(item.payload, Tick, key=key)
            if tick is not None and tick.live.shape == (self.n,) and tick.tick > self.live_tick:
                self.live, self.live_tick = np.asarray(tick.live), tick.tick
                self._forget_departed()
        elif key == self.keys.control:
            control = self.stats["control"].decode_or_count(item.payload, Control, key=key)
            if control is not None and control.kind == "stop":
                self.stop(f"stopped by the world: {control.reason}")
        elif key == self.keys.state(self.i):
            state = self.stats["state"].decode_or_count(item.payload, SensedState, self.n, key=key)
            if state is not None and state.robot_id == self.i and self._newer(state):
                self.state = state
        else:
            self._handle_pose(item)

    def _handle_pose(self, item: Sample) -> None:
        pose = self.stats["pose"].decode_or_count(item.payload, Pose, self.n, key=item.key)
        if pose is None:
            return
        if pose.robot_id == self.i:
            return  # our own pose, heard through the swarm's wildcard subscription
        if pose.robot_id != self._key_robot(item.key):
            self.stats["pose"].dropped += 1  # a pose claiming another robot's key
            return
        if not self.table.update(pose):
            self.stats["pose"].dropped += 1

    def _key_robot(self, key: str) -> int:
        try:
            return self.keys.robot_id(key)
        except ValueError:
            return -1

    def _newer(self, state: SensedState) -> bool:
        return self.state is None or state.tick > self.state.tick

    def _forget_departed(self) -> None:
        for j in np.flatnonzero(~self.live):
            if self.table.ticks[j] >= 0:
                self.table.forget(int(j))

    async def _next_event(self, timeout: float | None) -> bool:
        """Wait for events (at most ``timeout`` s) and fold them all in; False on timeout."""
        if not await self.events.wait(timeout):
            if self.events.closed:
                raise InboxClosedError
            return False
        for item in self.events.drain():
            self._handle(item)
        self._check_world()
        return True

    def _check_world(self) -> None:
        gone = getattr(self, "_world_gone_since", None)
        if gone is not None and time.monotonic() - gone > self.options.world_timeout_s:
            self.stop(f"the world has been gone for more than {self.options.world_timeout_s} s")

    # --- lockstep --------------------------------------------------------------------------------------

    async def _lockstep(self) -> None:
        done = -1
        while not self.stopping.is_set():
            state = await self._await_state(after=done)
            if state is None:
                continue
            self._publish_pose(state)
            await self._await_poses(state)
            self._send_command(state, age_unit_ticks=True)
            done = state.tick

    async def _await_state(self, after: int) -> SensedState | None:
        """The newest sensed state later than tick ``after`` together with its tick's live mask."""
        while not self.stopping.is_set():
            state = self.state
            if state is not None and state.tick > after and self.live_tick >= state.tick:
                return state
            await self._next_event(timeout=1.0)
        return None

    def _expected(self) -> np.ndarray:
        expected = self.live.copy()
        expected[self.i] = False
        return expected

    async def _await_poses(self, state: SensedState) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.options.pose_deadline_s
        next_retransmit = loop.time() + self.options.retransmit_s
        while self.table.missing(self._expected(), state.tick).any() and not self.stopping.is_set():
            now = loop.time()
            if now >= deadline or (self.state is not None and self.state.tick > state.tick):
                return  # deadline passed, or the world moved on without us: use the freshest we have
            if now >= next_retransmit:
                self._publish_pose(state)
                next_retransmit = now + self.options.retransmit_s
            await self._next_event(timeout=min(deadline, next_retransmit) - now)

    # --- realtime --------------------------------------------------------------------------------------

    async def _realtime(self) -> None:
        done = -1
        while not self.stopping.is_set():
            state = await self._await_state(after=done)
            if state is None:
                continue
            for item in self.events.drain():
                self._handle(item)
            state = self.state
            self._publish_pose(state)
            self._send_command(state, age_unit_ticks=False)
            done = state.tick

    # --- sending ---------------------------------------------------------------------------------------

    def _publish_pose(self, state: SensedState) -> None:
        pose = Pose(robot_id=self.i, tick=state.tick, t=state.t, position=state.position, stamp=time.time())
        self.transport.put(self.keys.pose(self.i), encode(pose), "pose")
        self.stats["pose"].sent += 1

    def _send_command(self, state: SensedState, age_unit_ticks: bool) -> None:
        known = self._expected() & (self.table.ticks >= 0)
        positions = self.table.positions.copy()
        positions[self.i] = state.position
        out = robot_velocity(
            self.i, positions, known, state.obstacles, state.d_o, state.goal, self.scenario.params
        )
        if known.any():
            ages = (
                state.tick - self.table.ticks[known]
                if age_unit_ticks
                else time.time() - self.table.stamps[known]
            )
            max_age = float(np.max(ages))
        else:
            max_age = 0.0
        command = Command(
            robot_id=self.i,
            tick=state.tick,
            velocity=out.u[0],
            active=out.active[0],
            V=float(out.V[0]),
            independence=float(out.independence[0]),
            singular=bool(out.singular[0]),
            stalled=bool(out.stalled[0]),
            neighbours_heard=int(known.sum()),
            max_age=max(max_age, 0.0),
            stamp=time.time(),
        )
        self.transport.put(self.keys.command(self.i), encode(command), "command")
        self.stats["command"].sent += 1
        self.commands_sent += 1
