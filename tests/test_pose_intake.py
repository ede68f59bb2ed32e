"""A robot takes in a run of poses at once (``RobotNode._handle_poses``) exactly as it would one by one:
the same table of neighbours, the same counters, whatever the run holds."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nsb_swarm.agent.node import AgentOptions, NeighbourTable, RobotNode
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.memory_transport import MemoryBus, MemoryTransport
from nsb_swarm.protocol.messages import POSITION_BOUND_M, PROTOCOL_VERSION, Pose, encode
from nsb_swarm.protocol.transport import Sample
from nsb_swarm.world.scenario import load_case

KEYS = Keys("intake")
N = 6
OWN = 0
SCENARIO = load_case("a", overrides={"robots.count": N})
DT = SCENARIO.dt


def node_with_table(known_ticks: list[int]) -> RobotNode:
    """Robot OWN with a table holding robot j's pose of tick ``known_ticks[j]`` (-1: none yet)."""
    node = RobotNode(MemoryTransport(MemoryBus()), KEYS, AgentOptions(OWN))
    node.scenario, node.n = SCENARIO, N
    node.table = NeighbourTable(N)
    for j, tick in enumerate(known_ticks):
        if tick >= 0:
            node.table.update(j, tick, tick * DT, float(j), -float(j))
    return node


@st.composite
def pose_samples(draw) -> Sample:
    """A pose sample as a robot may hear one: mostly well-formed for a robot of the run at a tick near
    the table's, else off its tick's clock, beyond any arena, with a changed byte, on a foreign or
    out-of-range key, or not msgpack."""
    j = draw(st.integers(1, N + 1))  # N and N + 1: ids the run does not have
    key = draw(st.sampled_from([KEYS.pose(j)] * 6 + [f"{KEYS.root}/robot/x/pose"]))
    tick = draw(st.integers(0, 8))
    t = tick * DT if draw(st.integers(0, 5)) else draw(st.sampled_from([tick * DT + DT, 1e9, float("nan")]))
    x = draw(st.sampled_from([0.5, -0.0, 1e8, POSITION_BOUND_M, float("inf")]))
    data = {"v": PROTOCOL_VERSION, "type": "pose", "robot_id": j, "tick": tick, "t": t}
    payload = bytearray(msgpack.packb(data | {"position": [x, 2.0], "stamp": 1.7e9}, use_bin_type=True))
    if draw(st.integers(0, 5)) == 0:
        payload[draw(st.integers(0, len(payload) - 1))] = draw(st.integers(0, 255))
    if draw(st.integers(0, 20)) == 0:
        payload = bytearray(b"\xc1")
    return Sample(key, bytes(payload))


def counters(node: RobotNode) -> tuple:
    stats = node.stats["pose"]
    return stats.as_dict(), dict(stats.invalid_by_kind)


def tables_equal(a: NeighbourTable, b: NeighbourTable) -> bool:
    return (
        np.array_equal(a.ticks, b.ticks)
        and np.array_equal(a.positions, b.positions, equal_nan=True)
        and np.array_equal(a.times, b.times, equal_nan=True)
    )


@settings(max_examples=300)
@given(
    samples=st.one_of(
        st.lists(pose_samples(), min_size=1, max_size=8, unique_by=lambda sample: sample.key),
        st.lists(pose_samples(), min_size=2, max_size=8),  # a robot twice: one by one after all
    ),
    known=st.lists(st.integers(-1, 6), min_size=N, max_size=N),
)
def test_a_run_of_poses_taken_in_at_once_leaves_what_one_by_one_leaves(samples, known):
    batched, one_by_one = node_with_table(known), node_with_table(known)
    batched._handle_poses(samples)
    for sample in samples:
        one_by_one._handle_pose(sample)
    assert tables_equal(batched.table, one_by_one.table)
    assert counters(batched) == counters(one_by_one)


def test_the_batch_is_what_takes_well_formed_poses_in():
    """The poses of a tick, as every robot writes them, are kept by the batch itself (none left over)."""
    node = node_with_table([-1] * N)
    samples = [
        Sample(KEYS.pose(j), encode(Pose(robot_id=j, tick=3, t=3 * DT, position=[j, 1.0], stamp=0.0)))
        for j in range(1, N)
    ]
    node._handle_pose = pytest.fail  # nothing may be left to the one-by-one path
    node._handle_poses(samples)
    assert node.table.ticks.tolist() == [-1] + [3] * (N - 1)
    assert node.stats["pose"].received == N - 1
