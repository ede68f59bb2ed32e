"""Faults applied inside the nodes, on the in-memory bus: message faults switched by tick, sensing and
actuation faults around the control law (checked against the controller recomputed from the recorded
positions), recovery from lost messages, partitions, a robot that rejoins, a world that crashes and
resumes from its recording, realtime under faults; and the faults file, tick file and resume helpers."""

from __future__ import annotations

import asyncio
import json
import math
import re
import time

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from nsb_swarm.agent.node import (
    AgentOptions,
    Alterations,
    NotInThisRunError,
    RobotFaults,
    RobotNode,
    on_the_clock,
)
from nsb_swarm.deploy.launch import pose_deadline_for
from nsb_swarm.deploy.processes import TickFile, copy_recording, keep_crashed_recording, resume_recording
from nsb_swarm.deploy.schedule import (
    BiasVelocityParams,
    DownParams,
    FaultEvent,
    LieParams,
    NoParams,
    PoseNoiseParams,
    ScheduleError,
    StuckVelocityParams,
    faults_from_json,
    faults_to_json,
    robot_events,
    world_events,
)
from nsb_swarm.protocol.faults import (
    CorruptSpec,
    DelaySpec,
    DropSpec,
    DuplicateSpec,
    FaultyTransport,
    PartitionSpec,
    ReorderSpec,
    ScheduledFaults,
    first_tick,
    is_active,
)
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.memory_transport import MemoryBus, MemoryTransport
from nsb_swarm.protocol.messages import (
    POSITION_BOUND_M,
    Command,
    Pose,
    SensedState,
    decode,
    encode,
    encode_scenario,
    plausible,
)
from nsb_swarm.protocol.transport import TransportWrapper
from nsb_swarm.world.node import Membership, WorldFaults, WorldNode, WorldOptions
from nsb_swarm.world.recording import RunRecorder, read_recording
from nsb_swarm.world.reference import per_robot_output, simulate
from nsb_swarm.world.replay import record_run
from nsb_swarm.world.scenario import load_case

KEYS = Keys("nodes")
ROBOTS = 4
WORLD = WorldOptions(retransmit_s=0.01, first_tick_deadline_s=5.0, stop_timeout_s=2.0)
"""Lockstep world options for the bus: retransmissions every 10 ms keep lossy runs quick."""


def scenario(horizon: float = 6.0, **overrides):
    """Case (a) with four robots over ``horizon`` seconds (dt = 0.1 s)."""
    return load_case("a", overrides={"robots.count": ROBOTS, "run.horizon": horizon, **overrides})


def event(fault, start, end, robots=(), params=None, world=False, entry=0) -> FaultEvent:
    return FaultEvent(start, end, fault, tuple(robots), params or NoParams(), world=world, entry=entry)


class Harness:
    """A world and its robots on one memory bus, in this event loop; every transport is closed when its
    node ends (what a process exit does), so tokens vanish as they would."""

    def __init__(self, scenario, events=(), seed: int = 0, mode: str = "lockstep") -> None:
        self.scenario = scenario
        self.events = list(events)
        self.seed = seed
        self.mode = mode
        self.bus = MemoryBus()
        self.robots: dict[int, RobotNode] = {}
        self.tasks: dict[int, asyncio.Task] = {}
        self.killed: list[asyncio.Task] = []

    def transport(self, robot_id: int | None, faulty: bool):
        inner = MemoryTransport(self.bus, self.mode)
        if not faulty:
            return inner
        entropy = [self.seed] if robot_id is None else [self.seed, robot_id]
        return FaultyTransport(inner, robot_id, np.random.default_rng(entropy))

    def world(self, options: WorldOptions = WORLD, **kwargs) -> WorldNode:
        applied = tuple(world_events(self.events))
        faults = WorldFaults(tuple(self.events), applied, self.seed)
        transport = kwargs.pop("transport", None) or self.transport(None, bool(applied))
        options = WorldOptions(**{**options.__dict__, "mode": self.mode})
        return WorldNode(transport, KEYS, self.scenario, options, faults=faults, **kwargs)

    def start_robot(self, i: int, **options) -> RobotNode:
        faults = RobotFaults(tuple(robot_events(self.events, i)), self.seed)
        transport = self.transport(i, bool(faults.message))
        agent = AgentOptions(i, **{"mode": self.mode, "retransmit_s": 0.01, **options})
        node = self.robots[i] = RobotNode(transport, KEYS, agent, faults)
        self.tasks[i] = asyncio.get_running_loop().create_task(self._run(node))
        return node

    def kill_robot(self, i: int) -> None:
        """Its process ends: the token vanishes with the transport."""
        del self.robots[i]
        task = self.tasks.pop(i)
        task.cancel()
        self.killed.append(task)

    @staticmethod
    async def _run(node: RobotNode) -> None:
        try:
            await node.run()
        except asyncio.CancelledError:
            pass  # killed
        finally:
            node.transport.close()

    async def play(self, world: WorldNode | None = None, options: dict[int, dict] | None = None):
        """Run the world and every robot (``options``: a robot's ``AgentOptions`` changes, by id)."""
        world = world or self.world()
        for i in range(self.scenario.n_robots):
            self.start_robot(i, **(options or {}).get(i, {}))
        try:
            result = await world.run()
        finally:
            world.transport.close()
        await asyncio.gather(*self.tasks.values(), *self.killed)
        return result


def recomputed(scenario, positions: np.ndarray) -> np.ndarray:
    """Every robot's command from ``positions`` (N, 2), as a robot process computes it with no fault."""
    return per_robot_output(scenario, positions).u


# --- the faults file and who applies what ------------------------------------------------------------


def test_faults_file_round_trips_every_kind_of_parameter():
    events = [
        event("drop", 1.0, 5.0, [0, 1], DropSpec(p=0.2, streams=["pose", "state"])),
        event(
            "delay", 0.0, None, [], DelaySpec(mean_s=0.01, jitter_s=0.002, fifo=False), world=True, entry=1
        ),
        event("partition", 2.0, 3.0, [0, 1, 2, 3], PartitionSpec(groups=[[0, 1], [2, 3]]), entry=2),
        event("lie", 1.0, None, [2], LieParams(offset=[40.0, -1.5]), entry=3),
        event("restart", 4.0, 5.0, [1], DownParams(down_s=1.0), entry=4),
        event("crash", 4.0, None, [3], entry=5),
    ]
    seed, back = faults_from_json(faults_to_json(events, 11))
    assert seed == 11
    assert back == events
    assert json.loads(faults_to_json(events, 11))["events"][2]["params"]["groups"] == [[0, 1], [2, 3]]


@pytest.mark.parametrize(
    "text, where",
    [
        ("not json", "JSON"),
        ('{"seed": 1}', "faults"),
        ('{"seed": -1, "events": []}', "seed"),
        ('{"seed": 1, "events": [{"fault": "drop"}]}', "events[0]"),
        (
            '{"seed": 1, "events": [{"start_s": 1, "end_s": null, "fault": "drop", "robot_ids": [0], '
            '"params": {"p": 1.5}, "world": false, "entry": 0}]}',
            "events[0]",
        ),
        (
            '{"seed": 1, "events": [{"start_s": 1, "end_s": null, "fault": "drip", "robot_ids": [0], '
            '"params": {}, "world": false, "entry": 0}]}',
            "events[0]",
        ),
    ],
)
def test_a_bad_faults_file_is_refused_saying_where(text, where):
    with pytest.raises(ScheduleError) as caught:
        faults_from_json(text, "faults.json")
    assert caught.value.where == where and caught.value.file == "faults.json"


def test_each_process_picks_the_events_it_applies():
    drop = event("drop", 1.0, 2.0, [1, 2], DropSpec(p=0.1))
    world_drop = event("drop", 1.0, 2.0, [], DropSpec(p=0.1), world=True, entry=1)
    split = event("partition", 1.0, 2.0, [0, 1, 2, 3], PartitionSpec(groups=[[0, 1], [2, 3]]), entry=2)
    lie = event("lie", 1.0, 2.0, [2], LieParams(offset=[1.0, 0.0]), entry=3)
    crash = event("crash", 1.0, None, [2], entry=4)
    events = [drop, world_drop, split, lie, crash]
    assert robot_events(events, 2) == [drop, split, lie]
    assert robot_events(events, 0) == [split]
    assert world_events(events) == [world_drop, split]


def test_a_fault_is_in_force_from_its_start_tick_up_to_its_end_tick():
    assert first_tick(1.0, 0.1) == 10 and first_tick(0.3, 0.1) == 3 and first_tick(0.31, 0.1) == 4
    window = event("drop", 1.0, 2.0, [0], DropSpec(p=0.1))
    assert [k for k in range(30) if is_active(window, k, 0.1)] == list(range(10, 20))
    assert is_active(event("lie", 0.0, None, [0], LieParams(offset=[1.0, 0.0])), 10**6, 0.1)


def test_scheduled_faults_switch_by_tick_both_ways_and_keep_their_counts():
    bus = MemoryBus()
    sender = MemoryTransport(bus)
    receiver = FaultyTransport(MemoryTransport(bus), 1, np.random.default_rng(0))
    heard = []
    receiver.subscribe_callback(KEYS.poses, heard.append)
    scheduled = ScheduledFaults(receiver, [event("drop", 1.0, 2.0, [1], DropSpec(p=1.0))], dt=0.1)

    def send(tick: int) -> None:
        pose = Pose(robot_id=0, tick=tick, t=tick * 0.1, position=[0.0, 0.0], stamp=0.0)
        sender.put(KEYS.pose(0), encode(pose), "pose")

    for tick in (5, 10, 19, 20, 15, 25):  # back to 15: a resumed run switches the fault on again
        started, ended = scheduled.advance(tick)
        send(tick)
    assert [decode(s.payload).tick for s in heard] == [5, 20, 25]
    assert scheduled.counters()["fault.0-drop.pose.dropped"] == 3.0
    with pytest.raises(TypeError):
        ScheduledFaults(receiver, [event("lie", 1.0, 2.0, [1], LieParams(offset=[1.0, 0.0]))], dt=0.1)
    receiver.close()
    sender.close()


async def test_query_replies_meet_the_faults_of_the_querier():
    bus = MemoryBus()
    server = MemoryTransport(bus)
    server.serve(KEYS.pose(2), lambda: b"latched")
    asker = FaultyTransport(MemoryTransport(bus), 0, np.random.default_rng(0))
    assert [s.payload for s in await asker.query(KEYS.pose(2), 0.1)] == [b"latched"]
    asker.activate("split", PartitionSpec(groups=[[0, 1], [2, 3]]))
    assert await asker.query(KEYS.pose(2), 0.1) == []
    asker.deactivate("split")
    asker.activate("slow", DelaySpec(mean_s=0.05))
    assert await asker.query(KEYS.pose(2), 0.1) == []  # a retimed reply comes too late for its query
    assert asker.counters()["split"]["pose"]["dropped"] == 1
    asker.close()
    server.close()


def test_a_node_with_message_faults_needs_a_faulty_transport():
    faults = RobotFaults((event("drop", 1.0, 2.0, [0], DropSpec(p=0.1)),))
    with MemoryTransport(MemoryBus()) as plain:
        with pytest.raises(TypeError):
            RobotNode(plain, KEYS, AgentOptions(0), faults)
        with pytest.raises(TypeError):
            WorldNode(plain, KEYS, scenario(), WORLD, faults=WorldFaults((), faults.events))
    with pytest.raises(ValueError):
        Alterations(faults.events, 0.1, np.random.default_rng(0))


# --- lockstep under message faults -------------------------------------------------------------------


async def test_lost_states_poses_and_commands_are_recovered_and_the_run_is_unchanged():
    sc = scenario()
    events = [
        event("drop", 1.0, 5.0, range(ROBOTS), DropSpec(p=0.2, streams=["state", "pose"])),
        event("drop", 1.0, 5.0, [], DropSpec(p=0.2, streams=["command"]), world=True, entry=1),
    ]
    result = await Harness(sc, events).play()
    assert np.array_equal(result.run.positions, simulate(sc).positions)
    assert not result.run.extras["deadline_miss"].any()
    assert result.states_resent > 0
    counters = result.robot_counters
    lost = sum(c["fault.0-drop.pose.dropped"] + c["fault.0-drop.state.dropped"] for c in counters.values())
    assert lost > 20
    assert sum(c.get("node.commands_resent", 0) for c in counters.values()) > 0
    assert [(f["event"], f["fault_id"], f["tick"]) for f in result.faults] == [
        ("start", "0-drop", 10),
        ("start", "1-drop", 10),
        ("end", "0-drop", 50),
        ("end", "1-drop", 50),
    ]
    assert [f["applied_here"] for f in result.faults] == [False, True, False, True]


async def test_a_robot_the_world_asks_again_retries_at_once_and_misses_nothing():
    """Robot 0 loses half the poses sent to it for 10 ticks, and its own retry delay (30 s) is longer
    than its pose deadline: only the states the world sends again while it waits for robot 0's command
    can make it ask for what it lost. It must ask each time, so the run stays the fault-free one."""
    sc = scenario(horizon=3.0)
    events = [event("drop", 1.0, 2.0, [0], DropSpec(p=0.5, streams=["pose"]))]
    result = await Harness(sc, events).play(options={0: {"retransmit_s": 30.0}})
    assert result.robot_counters[0]["fault.0-drop.pose.dropped"] > 5
    assert result.robot_counters[0]["pose.sent"] > sc.steps  # it re-published while asking
    assert not result.run.extras["deadline_miss"].any()
    assert np.array_equal(result.run.positions, simulate(sc).positions)


@pytest.mark.parametrize(
    "spec",
    [
        DelaySpec(mean_s=0.003, jitter_s=0.002, streams=["pose", "state"]),
        DuplicateSpec(p=0.3, streams=["pose", "state"]),
        ReorderSpec(p=0.3, max_hold_s=0.01, streams="pose"),
    ],
    ids=["delay", "duplicate", "reorder"],
)
async def test_retimed_and_copied_messages_leave_the_lockstep_run_unchanged(spec):
    sc = scenario(horizon=3.0)
    kind = {DelaySpec: "delay", DuplicateSpec: "duplicate", ReorderSpec: "reorder"}[type(spec)]
    result = await Harness(sc, [event(kind, 0.5, 2.5, range(ROBOTS), spec)]).play()
    assert np.array_equal(result.run.positions, simulate(sc).positions)
    counter = {"delay": "delayed", "duplicate": "duplicated", "reorder": "reordered"}[kind]
    assert sum(c[f"fault.0-{kind}.pose.{counter}"] for c in result.robot_counters.values()) > 0


async def test_truncated_payloads_are_counted_invalid_one_for_one():
    sc = scenario(horizon=3.0)
    events = [
        event("corrupt", 0.5, 2.5, range(ROBOTS), CorruptSpec(p=0.3, mode="truncate", streams="state")),
        event("corrupt", 0.5, 2.5, [], CorruptSpec(p=0.3, mode="truncate", streams="command"), True, 1),
        event("corrupt", 0.5, 2.5, [1], CorruptSpec(p=0.3, mode="truncate", streams="pose"), entry=2),
    ]
    result = await Harness(sc, events).play()
    assert np.array_equal(result.run.positions, simulate(sc).positions)
    for counters in result.robot_counters.values():
        assert counters["state.invalid"] == counters["fault.0-corrupt.state.corrupted"] > 0
    # Robot 1 truncates poses as they reach it; its own pose's echo among them is never read.
    robot_1 = result.robot_counters[1]
    assert 0 < robot_1["pose.invalid"] <= robot_1["fault.2-corrupt.pose.corrupted"]
    assert all(result.robot_counters[i]["pose.invalid"] == 0 for i in (0, 2, 3))
    assert (
        result.stats["command"]["invalid"] == result.fault_counters["fault.1-corrupt.command.corrupted"] > 0
    )


def written_with_integers(message) -> bytes:
    """``message`` as an encoder that writes integral floats as integers would (valid: receivers accept
    integers for numbers), which a robot's short pose path leaves to the full decode."""

    def ints(value):
        if isinstance(value, list):
            return [ints(item) for item in value]
        integral = isinstance(value, float) and value.is_integer() and abs(value) < 2**63
        return int(value) if integral else value

    return msgpack.packb({key: ints(value) for key, value in msgpack.unpackb(encode(message)).items()})


async def play_with_forgeries(sc, forgeries: list[tuple[str, object, str]], writer=encode):
    """Play ``sc`` while a foreign transport sends ``forgeries`` (key, message, stream), written by
    ``writer``, when tick 10 starts, before the tick's own states, so they come ahead of the genuine
    messages; the run must be the reference's all the same."""
    harness = Harness(sc)
    forger = MemoryTransport(harness.bus)

    def forge(tick: int, t: float) -> None:
        if tick == 10:
            for key, message, stream in forgeries:
                forger.put(key, writer(message), stream)

    try:
        result = await harness.play(harness.world(tick_listeners=[forge]))
    finally:
        forger.close()
    assert np.array_equal(result.run.positions, simulate(sc).positions)
    return result


WRITERS = pytest.mark.parametrize("writer", [encode, written_with_integers], ids=["floats", "integers"])


@WRITERS
async def test_a_state_or_pose_whose_time_is_not_its_ticks_is_refused_and_harms_nobody(writer):
    sc = scenario(horizon=2.0)
    # A flipped byte in the tick that still decodes: from the far future, on the clock of tick 10.
    pose = Pose(robot_id=1, tick=9999, t=1.0, position=[0.0, 0.0], stamp=0.0)
    state = SensedState(
        9999, 1.0, 2, np.zeros(2), np.zeros((0, 2)), np.zeros(0), sc.goal, np.array([0, 1, 3])
    )
    forgeries = [(KEYS.pose(1), pose, "pose"), (KEYS.state(2), state, "state")]
    result = await play_with_forgeries(sc, forgeries, writer)
    counters = result.robot_counters
    assert counters[0]["pose.invalid"] == counters[3]["pose.invalid"] == 1
    assert counters[2]["state.invalid"] == 1
    assert on_the_clock(100, 10.0, 0.1) and on_the_clock(3, 0.30000000000000004, 0.1)
    assert not on_the_clock(101, 10.0, 0.1)


async def test_a_state_or_pose_of_a_tick_beyond_the_run_is_refused_and_harms_nobody():
    """On its tick's clock, but of a tick no world of this run plays: a pose of robot 1 for tick 99
    took the place of its genuine poses for the rest of the run (every later one dropped as older), and
    a state for robot 2 of tick 5000 silenced robot 2 (every genuine state dropped as stale)."""
    sc = scenario(horizon=2.0)  # 20 steps: ticks 0..19
    beyond = sc.steps
    pose = Pose(robot_id=1, tick=beyond, t=beyond * sc.dt, position=[10.0, 10.0], stamp=0.0)
    far = 5000
    state = SensedState(
        far, far * sc.dt, 2, np.full(2, 5.0), np.zeros((0, 2)), np.zeros(0), sc.goal, np.array([0, 1, 3])
    )
    forgeries = [(KEYS.pose(1), pose, "pose"), (KEYS.state(2), state, "state")]
    result = await play_with_forgeries(sc, forgeries)  # the run is the reference's
    counters = result.robot_counters
    assert counters[0]["pose.invalid"] == counters[3]["pose.invalid"] == 1
    assert counters[2]["state.invalid"] == 1
    assert not result.run.extras["deadline_miss"].any()


@pytest.mark.parametrize("damage", ["obstacle", "goal", "d_o"])
async def test_a_state_with_any_point_beyond_any_arena_is_refused_and_the_robot_lives_on(damage):
    """Damage in a state's obstacles, goal or safety distances that still decodes as a huge finite number
    made the control law overflow, and the robot died building a command of infinities (three robots of
    nine in a corrupt-states experiment). Such a state is refused (class range); the world's next copy
    is taken up, and the run is the reference's."""
    sc = scenario(horizon=2.0)
    huge = {
        "obstacle": ([[1e200, 0.0]], [1.0]),
        "goal": ([[0.0, 0.0]], [1.0]),
        "d_o": ([[0.0, 0.0]], [1e300]),
    }
    obstacles, d_o = huge[damage]
    goal = np.array([1e200, 0.0]) if damage == "goal" else sc.goal
    state = SensedState(
        10, 1.0, 2, sc.initial_positions[2], np.array(obstacles), np.array(d_o), goal, np.array([0, 1, 3])
    )
    result = await play_with_forgeries(sc, [(KEYS.state(2), state, "state")])
    assert result.robot_counters[2]["state.invalid"] == 1


async def test_a_control_law_answer_that_is_no_valid_command_costs_a_retry_not_the_robot(monkeypatch):
    """Should damage pass every check and still make the control law overflow, the robot refuses that
    state (class range) instead of dying on the command it cannot build, and answers the world's next copy."""
    import dataclasses

    import nsb_swarm.agent.node as node

    law, spoilt = node.robot_velocity, []

    def overflowing(i, *args):
        out = law(i, *args)
        if i == 2 and len(spoilt) < 1:
            spoilt.append(i)
            return dataclasses.replace(out, u=np.full_like(out.u, np.inf), V=np.full_like(out.V, np.inf))
        return out

    monkeypatch.setattr(node, "robot_velocity", overflowing)
    sc = scenario(horizon=2.0)
    result = await Harness(sc).play()
    assert spoilt and result.robot_counters[2]["state.invalid"] == 1
    assert np.array_equal(result.run.positions, simulate(sc).positions)
    assert not result.run.extras["deadline_miss"].any()


@WRITERS
async def test_a_pose_or_command_beyond_any_arena_is_refused_and_harms_nobody(writer):
    """Damage that still decodes as a huge but finite number: robots acting on it would overflow."""
    sc = scenario(horizon=2.0)
    pose = Pose(robot_id=1, tick=10, t=1.0, position=[1e12, 0.0], stamp=0.0)
    command = Command(
        0, 10, [1e300, 0.0], [True, True, True], 0.0, 1.0, False, False, 20, 0.0, False, None, 0.0
    )
    result = await play_with_forgeries(
        sc, [(KEYS.pose(1), pose, "pose"), (KEYS.command(0), command, "command")], writer
    )
    assert all(counters["pose.invalid"] == 1 for i, counters in result.robot_counters.items() if i != 1)
    assert result.stats["command"]["invalid"] == 1
    assert plausible(np.array([-9.9e8, 9.9e8])) and not plausible(np.array([0.0, -POSITION_BOUND_M]))


def forged_command(robot_id: int, tick: int) -> Command:
    return Command(
        robot_id, tick, [1.0, 0.0], [True, True, True], 0.0, 1.0, False, False, 3, 0.0, False, None, 0.0
    )


async def test_a_command_on_another_robots_key_is_invalid_and_one_for_an_old_tick_is_dropped():
    """PROTOCOL.md: a robot_id other than the key's is invalid (class robot_id), a valid message for a
    tick already done is dropped; neither harms the run."""
    sc = scenario(horizon=2.0)
    forgeries = [
        (KEYS.command(1), forged_command(0, 10), "command"),
        (KEYS.command(0), forged_command(0, 3), "command"),
    ]
    result = await play_with_forgeries(sc, forgeries)
    assert (result.stats["command"]["invalid"], result.stats["command"]["dropped"]) == (1, 1)


async def test_the_world_records_what_it_sends_and_the_valid_messages_it_receives_not_garbage(tmp_path):
    """Invalid payloads are counted and dropped, and not recorded: a flood of garbage filled run.mcap
    (469 MB in 13 minutes), whose protocol channels are read as msgpack."""
    sc = scenario(horizon=2.0)
    harness = Harness(sc)
    forger = MemoryTransport(harness.bus)
    garbage = [b"\xc1", b"not msgpack", msgpack.packb([1, 2, 3])]

    def flood(tick: int, t: float) -> None:
        for payload in garbage:
            forger.put(KEYS.command(1), payload, "command")
            forger.put(KEYS.telemetry(2), payload, "telemetry")

    with RunRecorder(tmp_path / "run.mcap", sc.to_dict(), sc.params.stack) as recorder:
        try:
            result = await harness.play(harness.world(sinks=(recorder,), tick_listeners=[flood]))
        finally:
            forger.close()
    assert result.stats["command"]["invalid"] >= len(garbage) * sc.steps
    command = result.stats["command"]  # by class too (PROTOCOL.md section 4)
    assert command["invalid.encoding"] + command["invalid.envelope"] == command["invalid"]
    assert result.stats["telemetry"]["invalid"] >= len(garbage) * sc.steps
    assert np.array_equal(result.run.positions, simulate(sc).positions)
    with open(tmp_path / "run.mcap", "rb") as file:
        recorded = [
            m.data for _, c, m in make_reader(file).iter_messages() if c.topic.startswith("/protocol/")
        ]
    assert recorded and all(isinstance(msgpack.unpackb(data), dict) for data in recorded)
    counts = read_recording(tmp_path / "run.mcap").protocol_counts
    assert counts[KEYS.command(1)] >= sc.steps and counts[KEYS.telemetry(2)] == 1  # its one report


async def test_a_second_different_command_for_a_tick_is_counted_as_a_conflict():
    """Two processes running as one robot send two commands per tick that differ (a re-sent command is the
    same bytes): the world keeps the first, drops the second and counts the conflict, by robot."""
    sc = scenario(horizon=2.0)
    harness = Harness(sc)
    forger = MemoryTransport(harness.bus)
    sent = []

    def second_robot_zero(tick: int, t: float) -> None:
        if tick == 11 and not sent:  # robot 0's tick-10 command is held until its tick-11 one comes
            sent.append(tick)
            forger.put(KEYS.command(0), encode(forged_command(0, 10)), "command")

    try:
        result = await harness.play(harness.world(tick_listeners=[second_robot_zero]))
    finally:
        forger.close()
    assert result.conflicting_commands == {0: 1} and result.stats["command"]["dropped"] == 1
    assert np.array_equal(result.run.positions, simulate(sc).positions)
    plain = await Harness(sc).play()
    assert plain.conflicting_commands == {}


async def test_a_lockstep_command_for_a_tick_gone_by_is_dropped_when_the_world_holds_none():
    """The world forgets a robot's command when its token goes; one for a played tick arriving after
    that (a late copy from before a crash) was kept, never applied and counted nowhere."""
    harness = Harness(scenario(horizon=2.0))
    forger = MemoryTransport(harness.bus)
    gone, late, sent = 5, 10, []

    def nemesis(tick: int, t: float) -> None:
        if tick == gone and 3 in harness.robots:
            harness.kill_robot(3)
        elif tick == late and not sent:  # once: a re-sent tick calls the listeners again
            sent.append(tick)
            forger.put(KEYS.command(3), encode(forged_command(3, late - 2)), "command")

    world = harness.world(tick_listeners=[nemesis])
    try:
        result = await harness.play(world)
    finally:
        forger.close()
    assert result.stats["command"]["dropped"] == 1


async def test_a_partition_keeps_the_halves_apart_without_deadline_misses_then_heals():
    sc = scenario(horizon=5.0)
    split = PartitionSpec(groups=[[0, 1], [2, 3]])
    result = await Harness(sc, [event("partition", 1.0, 3.0, range(ROBOTS), split)]).play()
    extras = result.run.extras
    assert not extras["deadline_miss"].any()
    age = extras["data_age"]
    assert np.all(age[:10] == 0) and np.all(age[30:] == 0)
    assert np.array_equal(age[29], np.full(ROBOTS, 20.0))  # the other half's poses, frozen at tick 9
    positions = result.run.positions
    assert not np.array_equal(positions, simulate(sc).positions)
    for counters in result.robot_counters.values():
        assert counters["fault.0-partition.pose.dropped"] > 0


async def test_a_partition_that_cuts_robots_off_from_the_world_heals_for_them_too():
    """Robots switch their faults by the world's ticks; the half cut off from the world gets none and
    used to keep its side of the cut for ever (missing every deadline after the heal, then giving up
    on a world 'gone'). The world's first state past the window heals their side."""
    sc = scenario(horizon=4.0)
    split = PartitionSpec(groups=[[0, 1], [2, 3]], world_group=0)
    harness = Harness(sc, [event("partition", 1.0, 1.5, range(ROBOTS), split)])
    result = await asyncio.wait_for(harness.play(), timeout=30)
    live, missed = result.run.extras["live"], result.run.extras["deadline_miss"]
    assert not live[12:15, 2:].any() and live[12:15, :2].all()  # cut off from the world in the window
    assert live[20:].all() and not missed[20:].any(), np.flatnonzero(missed.any(axis=1))  # back, answering
    # before the run's end, where everyone leaves; to robots 2 and 3 the world has gone and come back
    left_and_back = [(e["robot"], e["event"], e["tick"]) for e in result.membership if e["tick"] < sc.steps]
    assert [e for e in left_and_back if e[0] >= 2] == [
        (2, "joined", 0),
        (3, "joined", 0),
        (2, "left", 10),
        (3, "left", 10),
        (2, "joined", 15),
        (3, "joined", 15),
    ]
    assert all(harness.robots[i].counts["world_returns"] == 1 for i in (2, 3))
    assert all(node.stop_reason.startswith("stopped by the world") for node in harness.robots.values())


# --- sensing and actuation faults --------------------------------------------------------------------


async def test_alterations_wrap_the_control_law_exactly():
    sc = scenario(horizon=5.0)
    stuck, bias, offset = (0.5, -0.25), (0.3, 0.1), (40.0, 0.0)
    events = [
        event("pose_noise", 0.5, 1.5, [1], PoseNoiseParams(sigma_m=2.0), entry=0),
        event("stuck_velocity", 2.0, 2.5, [2], StuckVelocityParams(velocity=stuck), entry=1),
        event("bias_velocity", 3.0, 3.5, [3], BiasVelocityParams(bias=bias), entry=2),
        event("lie", 4.0, None, [0], LieParams(offset=offset), entry=3),
    ]
    result = await Harness(sc, events, seed=3).play()
    run = result.run
    for k in range(run.steps):
        plain = recomputed(sc, run.positions[k])
        got = run.velocities[k]
        if 5 <= k < 15:  # robot 1 believes (and tells) a noisy position
            assert not np.array_equal(got[1], plain[1])
        elif k >= 40:  # robot 0 lies: the others act on its false pose, it acts on the truth
            told = run.positions[k].copy()
            told[0] += offset
            assert np.array_equal(got[1:], recomputed(sc, told)[1:])
            assert np.array_equal(got[0], plain[0])
        else:
            expected = plain.copy()
            if 20 <= k < 25:
                expected[2] = stuck
            if 30 <= k < 35:
                expected[3] = plain[3] + np.array(bias)
            assert np.array_equal(got, expected), k
    counters = result.robot_counters
    assert counters[1]["fault.0-pose_noise.altered"] == 10
    assert counters[2]["fault.1-stuck_velocity.altered"] == 5
    assert counters[3]["fault.2-bias_velocity.altered"] == 5
    assert counters[0]["fault.3-lie.altered"] == 10


async def test_the_same_seed_draws_the_same_noise():
    sc = scenario(horizon=2.0)
    noise = [event("pose_noise", 0.0, None, range(ROBOTS), PoseNoiseParams(sigma_m=1.0))]
    runs = [(await Harness(sc, noise, seed=seed).play()).run.positions for seed in (5, 5, 6)]
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


# --- membership: a robot that rejoins, a world that resumes ------------------------------------------


def test_membership_lets_a_robot_go_at_once_and_come_back_at_the_next_tick():
    members = Membership(3)
    members.apply(0, True, 0)
    members.apply(1, True, 0)
    assert members.admit().tolist() == [0, 1]
    assert members.apply(1, False, 4)["event"] == "left" and not members.live[1]
    assert members.apply(1, True, 6)["event"] == "joined"
    assert not members.live[1] and members.present[1]
    assert members.apply(1, True, 6) is None
    assert members.admit().tolist() == [1] and members.live[1]


async def test_a_robot_that_restarts_rejoins_where_its_body_stood(tmp_path):
    sc = scenario(horizon=4.0)
    harness = Harness(sc)
    victim, down, back = 2, 10, 20

    def nemesis(tick: int, t: float) -> None:
        if tick == down and victim in harness.robots:
            harness.kill_robot(victim)
        elif tick == back and victim not in harness.robots:
            harness.start_robot(victim)

    with RunRecorder(tmp_path / "run.mcap", sc.to_dict(), sc.params.stack) as recorder:
        result = await harness.play(harness.world(sinks=(recorder,), tick_listeners=[nemesis]))
    run, live = result.run, result.run.extras["live"]
    gone = np.flatnonzero(~live[:, victim])
    assert gone.tolist() == list(range(down, back + 1))  # it came back during tick 20: live from 21
    assert live[back + 1 :].all() and not run.extras["deadline_miss"].any()
    assert np.all(run.positions[down : back + 2, victim] == run.positions[down, victim])
    assert not np.array_equal(run.positions[-1, victim], run.positions[down, victim])
    assert [e["event"] for e in result.membership if e["robot"] == victim][:3] == ["joined", "left", "joined"]
    assert run.extras["neighbours_heard"][down + 1, 0] == ROBOTS - 2
    assert run.extras["neighbours_heard"][-1, 0] == ROBOTS - 1
    # its body was an obstacle for the others from the tick it went, and no more from the tick it came
    sets = read_recording(tmp_path / "run.mcap").obstacles
    assert [(o.tick, len(o.centres)) for o in sets] == [(0, 8), (down, 9), (back + 1, 8)]
    assert np.array_equal(sets[1].centres[-1], run.positions[down, victim])


async def test_a_world_whose_robots_have_all_gone_still_hears_a_stop():
    """With nobody to wait for, a lockstep tick never awaits: the world must still give the event loop a
    turn each tick, or a signal (here its handler's call, scheduled as a signal's is) waits for the end."""
    harness = Harness(scenario(horizon=60.0))
    gone, asked = 10, 12

    def nemesis(tick: int, t: float) -> None:
        if tick == gone:
            for i in list(harness.robots):
                harness.kill_robot(i)
        elif tick == asked:
            asyncio.get_running_loop().call_soon(world.request_stop, "SIGTERM")

    world = harness.world(tick_listeners=[nemesis])
    result = await harness.play(world)
    assert result.stop_reason == "SIGTERM"
    assert asked <= result.run.steps <= asked + 2  # not the horizon's 600
    assert not result.run.extras["live"][gone + 1 :].any()


async def test_a_world_whose_robots_have_all_gone_keeps_the_usual_pace_and_a_restarted_robot_rejoins():
    """Ticks with nobody to wait for last as long as the usual tick (they took no time at all before, so
    the run raced to its horizon), and a robot started again meanwhile takes part again."""
    harness = Harness(scenario(horizon=60.0))
    gone, back, asked = 10, 20, 40
    started: dict[int, float] = {}
    usual: dict[int, float] = {}  # the usual tick as each tick starts (idle ticks do not teach it)

    def nemesis(tick: int, t: float) -> None:
        loop = asyncio.get_running_loop()
        started.setdefault(tick, loop.time())
        usual.setdefault(tick, world.usual_tick.period)
        if tick == gone:
            for i in list(harness.robots):
                harness.kill_robot(i)
        elif tick == back and 0 not in harness.robots:
            harness.start_robot(0)
        elif tick == asked:
            loop.call_soon(world.request_stop, "SIGTERM")

    world = harness.world(tick_listeners=[nemesis])
    result = await harness.play(world)
    assert result.stop_reason == "SIGTERM"
    live = result.run.extras["live"]
    idle = [k for k in range(gone + 1, back) if not live[k].any()]
    assert len(idle) >= back - gone - 2
    for k in idle:
        assert usual[k] > 0.0
        assert started[k + 1] - started[k] >= 0.99 * usual[k], f"tick {k} took no time"
    rejoined = np.flatnonzero(live[:, 0] & ~result.run.extras["deadline_miss"][:, 0])
    assert rejoined.size and rejoined.max() > back, "robot 0, started again, never commanded again"


async def test_a_tick_that_outlasts_its_deadline_with_nothing_re_sent_does_not_teach_the_usual_tick():
    """The world held up past a tick's deadline (a paused or starved process: here its loop blocked, and
    the robots' commands, sent once it ran again, came at once) re-sent nothing: that tick is not a usual
    one. Taught, it made the usual tick a fifth of the pause, and every later tick without robots that
    long."""
    harness = Harness(scenario(horizon=2.0))
    blocked, pause_s = 5, 0.5
    usual: dict[int, float] = {}

    def nemesis(tick: int, t: float) -> None:
        usual.setdefault(tick, world.usual_tick.period)
        if tick == blocked and len(usual) == blocked + 1:
            asyncio.get_running_loop().call_soon(time.sleep, pause_s)  # once the tick's wait has begun

    options = WorldOptions(**{**WORLD.__dict__, "command_deadline_s": 0.3})
    world = harness.world(options, tick_listeners=[nemesis])
    await harness.play(world)
    assert world.tick_started[blocked + 1] - world.tick_started[blocked] >= pause_s  # it did hold it up
    assert 0.0 < usual[blocked + 1] < 0.05, usual  # 0.8 u + 0.2 x 0.5 s >= 0.1 s had it been taught


async def test_a_signal_after_the_last_tick_leaves_the_run_whole():
    """The world stopping its swarm after the last tick (here held up by a token that stays) and signalled
    meanwhile: every tick was played, so the run is whole ('horizon reached', which the launcher takes for
    a finished run), not 'SIGINT'; and its rate is of the ticks, not of the wait after them."""
    sc = scenario(horizon=1.0)
    harness = Harness(sc)
    lingering = MemoryTransport(harness.bus)
    lingering.declare_token(KEYS.alive(0))  # a second token on robot 0's key: the stop waits it out
    world = harness.world(WorldOptions(**{**WORLD.__dict__, "stop_timeout_s": 1.0}))

    async def signal_after_the_last_tick() -> None:
        while world.tick < sc.steps:
            await asyncio.sleep(0.005)
        await asyncio.sleep(0.2)
        world.request_stop("SIGINT")

    signalled = asyncio.create_task(signal_after_the_last_tick())
    try:
        result = await harness.play(world)
    finally:
        lingering.close()
        await signalled
    assert result.run.steps == sc.steps and result.stop_reason == "horizon reached"
    assert result.ticks_per_s > sc.steps / 0.2  # ten ticks on the bus take far less than the wait


async def test_a_robot_whose_id_is_not_in_the_run_says_so_and_the_run_goes_on():
    harness = Harness(scenario(horizon=1.0))
    played = asyncio.create_task(harness.play())
    stray = RobotNode(MemoryTransport(harness.bus), KEYS, AgentOptions(9, retransmit_s=0.01), RobotFaults())
    try:
        with pytest.raises(NotInThisRunError, match=r"id 9 is outside this run's robots 0\.\.3"):
            await stray.run()
    finally:
        stray.transport.close()
    result = await played
    assert result.run.steps == 10 and not result.run.extras["deadline_miss"].any()


class CommandsWithheld(TransportWrapper):
    """A robot's transport that sends no command from tick ``tick`` on; its token stays."""

    def __init__(self, inner, tick: int) -> None:
        super().__init__(inner)
        self.tick = tick

    def put(self, key, payload, stream):
        if stream != "command" or decode(payload).tick < self.tick:
            self.inner.put(key, payload, stream)


async def test_a_world_stopped_while_it_waits_for_commands_does_not_play_that_tick():
    """A stop (Ctrl-C, SIGTERM) during a lockstep tick whose commands are not all in ends the run before
    that tick: the old world integrated it, holding still the robots not heard yet and counting each as a
    deadline miss (a whole swarm's worth when the signal came early in the tick)."""
    harness = Harness(scenario(horizon=6.0))
    stuck, asked = 20, []
    made = harness.transport

    def transport(robot_id, faulty):
        inner = made(robot_id, faulty)
        return CommandsWithheld(inner, stuck) if robot_id == 0 else inner

    harness.transport = transport

    def nemesis(tick: int, t: float) -> None:
        if tick == stuck and not asked:
            asked.append(tick)
            asyncio.get_running_loop().call_later(0.2, world.request_stop, "SIGINT")

    world = harness.world(tick_listeners=[nemesis])
    result = await harness.play(world)
    assert result.stop_reason == "SIGINT"
    assert result.run.steps == stuck
    assert len(result.run.positions) == stuck + 1
    assert not result.run.extras["deadline_miss"].any()


class Crashable(TransportWrapper):
    """A transport that can die on the spot: its tokens vanish and everything it sends goes nowhere."""

    dead = False

    def crash(self) -> None:
        self.dead = True
        self.inner.close()

    def put(self, key, payload, stream):
        if not self.dead:
            self.inner.put(key, payload, stream)


class CrashableSink:
    """A recorder whose process dies: nothing written after ``crash`` reaches the file."""

    def __init__(self, recorder: RunRecorder) -> None:
        self.recorder, self.dead = recorder, False

    def write_tick(self, *args, **kwargs) -> None:
        if not self.dead:
            self.recorder.write_tick(*args, **kwargs)

    def log(self, *args, **kwargs) -> None:
        if not self.dead:
            self.recorder.log(*args, **kwargs)


async def crash_a_world(harness: Harness, path, crash_at: int, record_until: int | None = None) -> None:
    """Play the harness's robots under a world recording to ``path`` that dies as it announces tick
    ``crash_at`` (its process killed: tokens gone, nothing more sent or written); its recorder dies
    earlier, as it announces tick ``record_until``, if given (a file behind the swarm)."""
    crashed = Crashable(MemoryTransport(harness.bus))
    transport = crashed
    if world_events(harness.events):
        transport = FaultyTransport(crashed, None, np.random.default_rng([harness.seed]))
    sc = harness.scenario
    recorder = RunRecorder(path, sc.to_dict(), sc.params.stack, flush_interval_s=0.0)
    sink = CrashableSink(recorder)

    def crash(tick: int, t: float) -> None:
        if tick == (crash_at if record_until is None else record_until):
            sink.dead = True
        if tick == crash_at and not crashed.dead:
            crashed.crash()
            world.request_stop("crashed")

    options = WorldOptions(retransmit_s=0.01, stop_timeout_s=0.1)
    world = harness.world(options, transport=transport, sinks=(sink,), tick_listeners=(crash,))
    for i in range(ROBOTS):
        harness.start_robot(i)
    await world.run()
    recorder.close()
    await asyncio.sleep(0.05)


async def resume_a_world(harness: Harness, recording, sinks=()):
    """A new world that takes up ``recording`` and plays on with the harness's robots; its result, once
    the robots have ended too."""
    world = harness.world(sinks=sinks)
    world.restore(recording)
    result = await world.run()
    world.transport.close()
    await asyncio.gather(*harness.tasks.values())
    return result


async def test_a_crashed_world_resumes_from_its_recording_and_the_run_is_unchanged(tmp_path):
    sc = scenario(horizon=4.0)
    events = [event("drop", 1.0, 3.0, [], DropSpec(p=0.1, streams="command"), world=True)]
    harness = Harness(sc, events)
    await crash_a_world(harness, tmp_path / "run.mcap", crash_at=25)

    # The crash comes as tick 25 is announced: tick 24 was integrated, but a tick's record is written
    # once the next tick's states are out, so the file ends with tick 23 and the run resumes at 24.
    recording = resume_recording(tmp_path)
    keep_crashed_recording(tmp_path)
    assert (tmp_path / "run.1.mcap").exists() and recording.ticks.tolist() == list(range(24))
    with RunRecorder(tmp_path / "run.mcap", sc.to_dict(), sc.params.stack) as again:
        copy_recording(recording, again)
        result = await resume_a_world(harness, recording, sinks=(again,))

    assert result.resumed_from == 24
    assert np.array_equal(result.run.positions, simulate(sc).positions)
    final = read_recording(tmp_path / "run.mcap")
    assert final.ticks.tolist() == list(range(sc.steps))
    assert np.array_equal(final.positions, result.run.positions[:-1])
    assert [(f["event"], f["tick"]) for f in result.faults] == [("start", 10), ("end", 30)]
    assert [e["event"] for e in result.membership] == ["joined"] * ROBOTS * 2 + ["left"] * ROBOTS
    assert all(node.counts["world_returns"] == 1 for node in harness.robots.values())


async def test_restore_refuses_a_recording_of_another_scenario(tmp_path):
    result = await Harness(scenario(horizon=0.5)).play()
    path = tmp_path / "other.mcap"
    record_run(result.run, path)
    other = Harness(scenario(horizon=0.5, **{"run.seed": 9})).world()
    with pytest.raises(ValueError, match="not this scenario's"):
        other.restore(read_recording(path))
    other.transport.close()


# --- realtime -----------------------------------------------------------------------------------------


async def test_realtime_under_loss_holds_the_last_command_and_records_the_ages():
    sc = scenario(horizon=3.0)
    events = [event("drop", 0.5, None, range(ROBOTS), DropSpec(p=0.5, streams=["pose", "state"]))]
    harness = Harness(sc, events, mode="realtime")
    result = await harness.play(harness.world(WorldOptions(realtime_factor=10.0, stop_timeout_s=2.0)))
    extras = result.run.extras
    assert result.run.steps == sc.steps
    held = extras["command_age"][10:]
    assert np.nanmax(held) >= 1  # a lost state leaves the robot's previous command in force
    assert np.nanmax(extras["data_age"][10:]) > 0  # a lost pose leaves an older one in use
    assert np.all(np.isfinite(extras["command_age"][5:]))


class BurstyStates(TransportWrapper):
    """A robot's transport that hands its states over five at a time, as a robot far behind the world's
    clock finds them queued."""

    def subscribe_callback(self, keyexpr, callback):
        if not keyexpr.endswith("/state"):
            return self.inner.subscribe_callback(keyexpr, callback)
        held = []

        def hold(sample) -> None:
            held.append(sample)
            if len(held) == 5:
                for queued in held:
                    callback(queued)
                held.clear()

        return self.inner.subscribe_callback(keyexpr, hold)


async def test_a_realtime_robot_counts_every_state_it_never_took_up_as_dropped():
    """Robots behind the world's clock: a robot answers only the newest state it holds, and each state it
    received is answered, or counted dropped (superseded, or old), but for at most the one it held when
    the world stopped."""
    harness = Harness(scenario(horizon=6.0), mode="realtime")
    made = harness.transport
    harness.transport = lambda i, faulty: made(i, faulty) if i is None else BurstyStates(made(i, faulty))
    result = await harness.play(harness.world(WorldOptions(realtime_factor=20.0, stop_timeout_s=2.0)))
    superseded = 0
    for counters in result.robot_counters.values():
        answered = counters["command.sent"] - counters.get("node.commands_resent", 0)
        unaccounted = counters["state.received"] - answered - counters["state.dropped"]
        assert 0 <= unaccounted <= 1, counters
        superseded += counters["state.received"] - answered
    assert superseded > 10  # the case of interest did occur


class FirstStatesLost(TransportWrapper):
    """A world's transport that loses the first state it sends each robot, as links still forming do."""

    def __init__(self, inner) -> None:
        super().__init__(inner)
        self.lost: set[str] = set()

    def put(self, key, payload, stream):
        if stream == "state" and key not in self.lost:
            self.lost.add(key)
            return
        self.inner.put(key, payload, stream)


async def test_a_realtime_clock_starts_once_every_robot_has_answered_the_first_tick():
    """The first tick is played as in lockstep on both sides: the states lost at the start are sent again
    and every robot's command, computed from all its neighbours' poses of that tick, is applied (the old
    world's clock ran on and counted every robot as missing, and a robot answered with what it had)."""
    sc = scenario(horizon=2.0)
    harness = Harness(sc, mode="realtime")
    options = WorldOptions(retransmit_s=0.01, realtime_factor=10.0, stop_timeout_s=2.0)
    world = harness.world(options, transport=FirstStatesLost(harness.transport(None, False)))
    result = await harness.play(world)
    extras = result.run.extras
    assert result.run.steps == sc.steps and world.states_resent >= ROBOTS
    assert not extras["deadline_miss"][0].any()
    assert np.all(extras["command_age"][0] == 0)
    assert np.all(extras["data_age"][0] == 0)  # in ticks, as at every other tick
    assert np.all(extras["neighbours_heard"][0] == ROBOTS - 1)
    assert np.array_equal(result.run.velocities[0], recomputed(sc, sc.initial_positions))


async def test_a_realtime_world_behind_its_clock_still_takes_in_the_newest_commands():
    """A world asked for more ticks per second than it can play (here 10 000) is always behind its clock.
    It used to integrate tick after tick without reading its inbox, so every robot's tick-0 command was
    applied to the end (command age == tick, velocities frozen); it now folds in what came each tick."""
    sc = scenario(horizon=6.0)
    harness = Harness(sc, mode="realtime")
    options = WorldOptions(retransmit_s=0.01, realtime_factor=1000.0, stop_timeout_s=2.0)
    result = await harness.play(harness.world(options))
    ages = result.run.extras["command_age"]
    answered = np.arange(sc.steps)[:, None] - ages  # the tick each applied command answered
    assert result.run.steps == sc.steps
    assert (answered[-1] > 0).all(), answered[-1]  # every robot's later commands were applied
    assert np.all(np.diff(answered, axis=0) >= 0)  # never an older command after a newer one


async def test_realtime_progress_says_how_late_the_commands_are_and_lockstep_progress_does_not(capsys):
    for mode in ("realtime", "lockstep"):
        sc = scenario(horizon=1.0)
        harness = Harness(sc, mode=mode)
        options = WorldOptions(realtime_factor=10.0, stop_timeout_s=2.0, progress=True)
        await harness.play(harness.world(options))
        lines = capsys.readouterr().err.splitlines()  # a log, not a terminal: whole lines
        last = [line for line in lines if line.startswith("tick ")][-1]
        assert last.startswith(f"tick {sc.steps}/{sc.steps}") and f"live {ROBOTS}/{ROBOTS}" in last
        assert ("commands up to" in last) == (mode == "realtime"), last


# --- the process shells' helpers ---------------------------------------------------------------------


def test_the_tick_file_is_replaced_whole_and_at_most_every_period(tmp_path):
    clock = iter([0.0, 0.005, 0.005, 0.03, 0.031])
    path = tmp_path / "tick.json"
    tick_file = TickFile(path, min_period_s=0.02, clock=lambda: next(clock))
    tick_file(0, 0.0)
    tick_file(1, 0.1)  # 5 ms later: skipped
    tick_file(1, 0.1)
    assert json.loads(path.read_text())["tick"] == 0
    tick_file(2, 0.2)  # 30 ms after the last write
    tick_file(2, 0.2)  # the same tick is not written again
    written = json.loads(path.read_text())
    assert (written["tick"], written["t"]) == (2, 0.2) and math.isfinite(written["wall"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tick.json"]


def test_the_tick_file_ends_on_the_last_tick_and_never_shows_an_earlier_runs(tmp_path):
    """The run's last ticks came within the period of the write before: ``flush`` (the world's, at its
    end) writes the last one (the file stayed a few ticks short, and a tool waiting for it never acted);
    a file an earlier run left is gone before this run's first tick."""
    path = tmp_path / "tick.json"
    path.write_text(json.dumps({"tick": 199, "t": 19.9, "wall": 0.0}))
    clock = iter([0.0, 0.001, 0.002, 0.003])
    tick_file = TickFile(path, min_period_s=0.02, clock=lambda: next(clock))
    assert not path.exists()
    tick_file(0, 0.0)
    tick_file(1, 0.1)
    tick_file(2, 0.2)  # the last: within 20 ms of the write of tick 0
    assert json.loads(path.read_text())["tick"] == 0
    tick_file.flush()
    assert json.loads(path.read_text())["tick"] == 2


def test_resume_recording_keeps_each_crashed_file_under_the_next_free_name(tmp_path):
    sc = scenario(horizon=0.3)
    for k in (1, 2):
        with RunRecorder(tmp_path / "run.mcap", sc.to_dict(), sc.params.stack) as recorder:
            recorder.log(0.0, f"crash {k}")
        assert resume_recording(tmp_path).logs[0].text == f"crash {k}"
        assert keep_crashed_recording(tmp_path) == tmp_path / f"run.{k}.mcap"
        assert (tmp_path / f"run.{k}.mcap").exists() and not (tmp_path / "run.mcap").exists()
    with pytest.raises(FileNotFoundError):
        resume_recording(tmp_path)


async def test_a_robot_says_once_it_has_sent_its_first_command():
    """``commanding`` (the cue for a robot process to give back its start-up memory) is set by the
    first command, not before: a robot with no world sends none."""
    harness = Harness(scenario(horizon=0.5))
    alone = harness.start_robot(0)
    await asyncio.sleep(0.05)
    assert not alone.commanding.is_set()
    harness.kill_robot(0)
    await harness.play()
    assert len(harness.robots) == ROBOTS and all(r.commanding.is_set() for r in harness.robots.values())


async def test_a_lockstep_world_warns_once_about_a_robot_on_the_realtime_clock(caplog):
    """Robot 2 runs --clock realtime against a lockstep world: its data ages come in seconds (fractions of
    ticks), the world says so once, names it, and plays on; robots on the lockstep clock never warn."""
    sc = scenario(horizon=2.0)
    with caplog.at_level("WARNING", logger="nsb_swarm.world"):
        result = await Harness(sc).play(options={2: {"mode": "realtime"}})
    warned = [r.getMessage() for r in caplog.records if "not whole ticks" in r.getMessage()]
    assert len(warned) == 1 and warned[0].startswith("robot 2 gives its data's age as"), warned
    assert result.run.steps == sc.steps
    caplog.clear()
    with caplog.at_level("WARNING", logger="nsb_swarm.world"):
        await Harness(sc).play()
    assert not [r for r in caplog.records if "not whole ticks" in r.getMessage()]


async def test_a_missed_deadline_is_counted_and_named_per_robot(caplog):
    """Robot 2's commands are all lost for a few ticks: it holds still at each, and the world's log
    names it (a miss said only '1 deadline misses', which told the writer of a robot nothing)."""
    sc = scenario(horizon=2.0)
    events = [event("drop", 1.0, 1.3, [2], DropSpec(p=1.0, streams=["command"], direction="out"))]
    harness = Harness(sc, events)
    options = WorldOptions(**{**WORLD.__dict__, "command_deadline_s": 0.3})
    with caplog.at_level("WARNING", logger="nsb_swarm.world"):
        result = await harness.play(harness.world(options))
    missed = result.run.extras["deadline_miss"]
    assert np.flatnonzero(missed.any(axis=0)).tolist() == [2] and missed.sum() >= 1
    named = [r.getMessage() for r in caplog.records if "by the deadline" in r.getMessage()]
    assert len(named) == int(missed.any(axis=1).sum()) and all("robot(s) [2]" in m for m in named), named


async def test_a_realtime_world_that_stalls_keeps_its_pace_after_instead_of_a_burst(caplog):
    """A realtime world stopped for a while (SIGSTOP, a starved process; here a listener that blocks the
    loop for 0.6 s at tick 8) used to play every tick it had lost back to back on the commands held
    since: 3 s of simulated time in 73 ms after a 3 s stop. It now goes on at its pace, says so, and
    counts the time it did not play."""
    import time as clock

    sc = scenario(horizon=3.0)
    harness = Harness(sc, mode="realtime")

    def stall(tick: int, t: float) -> None:
        if tick == 8:
            clock.sleep(0.6)

    options = WorldOptions(**{**WORLD.__dict__, "mode": "realtime", "realtime_factor": 1.0})
    with caplog.at_level("WARNING", logger="nsb_swarm.world"):
        result = await harness.play(harness.world(options, tick_listeners=[stall]))
    gaps = np.diff(result.tick_wall_s)
    assert result.run.steps == sc.steps
    assert 0.4 < result.clock_slipped_s < 0.8, result.clock_slipped_s
    assert np.all(gaps[9:] > 0.5 * sc.dt), gaps  # no burst after the stall: every tick its period
    said = [r.getMessage() for r in caplog.records if "realtime clock was" in r.getMessage()]
    assert len(said) == 1 and said[0].startswith("tick "), said
    assert re.search(r"clock was \d+\.\d ms behind, more than a tick", said[0]), said  # a stall of 0.6 s


async def test_after_a_world_resumes_from_an_earlier_tick_no_robot_serves_a_pose_of_the_old_ticks(tmp_path):
    # The recording stops at tick 19 while the robots go on to tick 24: the world resumes at 20, behind
    # every robot's last pose. Robot 1 takes up its states 50 ms late in ticks 20-29, so the others ask
    # for its latched pose before it has sent that tick's: they must not be answered with its tick-24
    # pose (which they would take for tick 20's, newer, and then drop its genuine poses as older).
    sc = scenario(horizon=4.0)
    late = event("delay", 2.0, 3.0, [1], DelaySpec(mean_s=0.05, streams="state"))
    harness = Harness(sc, [late])
    await crash_a_world(harness, tmp_path / "run.mcap", crash_at=25, record_until=21)

    recording = resume_recording(tmp_path)
    assert recording.ticks.tolist() == list(range(20))
    result = await resume_a_world(harness, recording)

    assert result.resumed_from == 20
    assert np.array_equal(result.run.positions, simulate(sc).positions)
    assert all(node.counts["world_returns"] == 1 for node in harness.robots.values())


@pytest.mark.parametrize(("first_s", "deadline_s"), [(0.6, 0.1), (0.1, 0.3)])
async def test_the_first_tick_waits_its_own_deadline_and_never_less_than_the_others(first_s, deadline_s):
    # Robot 3 joins (its token) but never answers: every tick runs to its deadline.
    harness = Harness(scenario(horizon=0.3))
    silent = MemoryTransport(harness.bus)
    silent.declare_token(KEYS.alive(3))
    options = WorldOptions(
        retransmit_s=0.01, command_deadline_s=deadline_s, first_tick_deadline_s=first_s, stop_timeout_s=0.1
    )
    world = harness.world(options)
    for i in range(3):
        harness.start_robot(i)
    try:
        result = await world.run()
    finally:
        world.transport.close()
        silent.close()
    await asyncio.gather(*harness.tasks.values())
    durations = np.diff(result.tick_wall_s)  # ticks 0 and 1, start to start
    first = max(first_s, deadline_s)
    assert first <= durations[0] < first + 0.4 and deadline_s <= durations[1] < deadline_s + 0.4, durations


@pytest.mark.parametrize("rule", ["half", "equal"])
async def test_a_stalled_robot_misses_the_deadline_alone_when_the_pose_deadline_is_half_the_worlds(rule):
    # Robot 2 takes up its tick-10 state a whole second late (a stall, its token still there); the
    # others wait for its pose of tick 10 until their pose deadline, then answer with its freshest.
    deadline_s = 0.4
    pose_deadline_s = pose_deadline_for(deadline_s) if rule == "half" else deadline_s
    stall = event("delay", 1.0, 1.1, [2], DelaySpec(mean_s=1.0, streams="state"))
    harness = Harness(scenario(horizon=2.0), [stall])
    world = harness.world(WorldOptions(retransmit_s=0.01, command_deadline_s=deadline_s))
    options = {i: {"pose_deadline_s": pose_deadline_s} for i in range(ROBOTS)}
    result = await harness.play(world, options)
    missed = result.run.extras["deadline_miss"]
    by_robot = {i: int(n) for i, n in enumerate(missed.sum(axis=0).tolist()) if n}
    if rule == "half":
        assert set(by_robot) == {2}, by_robot
    else:  # the others' waits end with the world's: they miss the tick with the stalled robot
        assert set(by_robot) > {2}, by_robot


async def test_a_robot_offered_a_scenario_it_cannot_run_keeps_asking_and_never_crashes(caplog):
    """A foreign world's scenario that decodes but names an unknown task: the robot refuses it (it used
    to take it and die of a ValueError in the controller at its first command), keeps asking, and
    ends at its startup timeout saying there was no scenario."""
    bus = MemoryBus()
    bad = scenario().to_dict()
    bad["controller"]["stack"] = ["goal", "nope"]
    with MemoryTransport(bus) as world, MemoryTransport(bus) as transport:
        world.serve(KEYS.scenario, lambda: encode_scenario(bad))
        node = RobotNode(transport, KEYS, AgentOptions(0, startup_timeout_s=0.3))
        with caplog.at_level("WARNING", logger="nsb_swarm.agent"), pytest.raises(TimeoutError):
            await node.run()
    said = [r.getMessage() for r in caplog.records if "unusable scenario reply" in r.getMessage()]
    assert said and "controller.stack: unknown tasks ['nope']" in said[0], said


@pytest.mark.parametrize("first_s", [1.0, 0.05])
async def test_the_first_tick_waits_its_own_pose_deadline_while_the_links_form(first_s):
    # Every pose of tick 0 takes 0.3 s to arrive (links still forming, say), against a pose deadline of
    # 0.05 s: with the first tick's own deadline the robots still hear every neighbour in it.
    slow = event("delay", 0.0, 0.1, range(ROBOTS), DelaySpec(mean_s=0.3, streams="pose"))
    harness = Harness(scenario(horizon=1.0), [slow])
    options = {i: {"pose_deadline_s": 0.05, "first_pose_deadline_s": first_s} for i in range(ROBOTS)}
    result = await harness.play(None, options)
    heard = result.run.extras["neighbours_heard"][0]
    if first_s > 0.3:
        assert np.all(heard == ROBOTS - 1) and np.array_equal(
            result.run.positions, simulate(result.run.scenario).positions
        )
    else:  # at the usual deadline they give up on the poses still on their way
        assert np.any(heard < ROBOTS - 1), heard
