"""``launch`` picks the topology and timing by swarm size unless told otherwise."""

from __future__ import annotations

import pytest

from nsb_swarm.deploy.cli import build_parser
from nsb_swarm.deploy.cmd_swarm import _fill_by_size
from nsb_swarm.deploy.launch import BIG_SWARM_TIMING, DEFAULT_TIMING, PEER_MESH_MAX, Timing

pytestmark = pytest.mark.timeout(30)


def resolved(n: int, *flags: str):
    args = build_parser().parse_args(["launch", "--case", "a", "--out", "run", *flags])
    _fill_by_size(args, n)
    timing = Timing(args.lease, args.retransmit, args.deadline)
    return args.topology, timing, args.pose_deadline


@pytest.mark.parametrize(
    ("n", "topology", "timing"),
    [
        (21, "peer", DEFAULT_TIMING),
        (PEER_MESH_MAX, "peer", DEFAULT_TIMING),
        (100, "router", BIG_SWARM_TIMING),
    ],
)
def test_unset_flags_follow_the_swarm_size(n: int, topology: str, timing: Timing) -> None:
    assert resolved(n) == (topology, timing, timing.deadline_s / 2)  # the robots' wait: half the world's


def test_explicit_flags_win_over_the_size() -> None:
    flags = ["--topology", "peer", "--lease", "2", "--retransmit", "0.2", "--deadline", "3"]
    assert resolved(100, *flags, "--pose-deadline", "4") == ("peer", Timing(2.0, 0.2, 3.0), 4.0)
    assert resolved(21, "--topology", "router", "--deadline", "7") == (
        "router",
        Timing(DEFAULT_TIMING.lease_s, DEFAULT_TIMING.retransmit_s, 7.0),
        3.5,  # a --deadline given: the pose deadline still half of it
    )


def test_the_world_and_agent_commands_keep_fixed_defaults() -> None:
    parser = build_parser()
    world = parser.parse_args(["world", "--case", "a", "--out", "run", "--run", "r1"])
    agent = parser.parse_args(["agent", "--id", "0", "--run", "r1"])
    assert (world.deadline, world.retransmit) == (DEFAULT_TIMING.deadline_s, DEFAULT_TIMING.retransmit_s)
    assert (agent.pose_deadline, agent.retransmit) == (
        DEFAULT_TIMING.deadline_s / 2,
        DEFAULT_TIMING.retransmit_s,
    )
