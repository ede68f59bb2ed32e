"""The seeded fault layer: every fault type on the in-memory bus with exact or statistically bounded
assertions, determinism for a fixed seed, run-time switching, composition, and one run over real Zenoh."""

from __future__ import annotations

import asyncio
import math
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from netutil import free_port, peer_config, unique_run_id

from nsb_swarm.protocol.faults import (
    COMPOSITION_ORDER,
    COUNTERS,
    CorruptSpec,
    DelaySpec,
    DropSpec,
    DuplicateSpec,
    FaultSpecError,
    FaultyTransport,
    PartitionSpec,
    ReorderSpec,
    robot_in_key,
    stream_of_key,
)
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.memory_transport import MemoryBus, MemoryTransport
from nsb_swarm.protocol.messages import Pose, Tick, decode, encode
from nsb_swarm.protocol.stats import StreamStats
from nsb_swarm.protocol.transport import LivelinessEvent
from nsb_swarm.protocol.zenoh_transport import ZenohTransport

KEYS = Keys("faults")


class Net:
    """Memory transports on one bus, faulty ones seeded, all closed at the end."""

    def __init__(self) -> None:
        self.bus = MemoryBus()
        self.opened = []

    def plain(self) -> MemoryTransport:
        transport = MemoryTransport(self.bus)
        self.opened.append(transport)
        return transport

    def faulty(self, robot_id: int | None = None, seed: int = 0) -> FaultyTransport:
        transport = FaultyTransport(MemoryTransport(self.bus), robot_id, np.random.default_rng(seed))
        self.opened.append(transport)
        return transport

    def close(self) -> None:
        for transport in self.opened:
            transport.close()


@pytest.fixture
def net():
    group = Net()
    try:
        yield group
    finally:
        group.close()


def pose(i: int, tick: int) -> bytes:
    return encode(Pose(robot_id=i, tick=tick, t=tick * 0.1, position=[float(i), float(tick)], stamp=1.0))


def ticks_heard(samples) -> list[int]:
    return [decode(s.payload).tick for s in samples]


def send_poses(sender, n: int, robot: int = 1) -> None:
    for k in range(n):
        sender.put(KEYS.pose(robot), pose(robot, k), "pose")


def collect(transport, keyexpr: str) -> list:
    """Every sample ``transport`` delivers on ``keyexpr``, appended from whatever thread delivers it."""
    heard = []
    transport.subscribe_callback(keyexpr, heard.append)
    return heard


def wait_for(condition, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


# --- specifications ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, param",
    [
        (lambda: DropSpec(p=1.5), "p"),
        (lambda: DropSpec(p=-0.1), "p"),
        (lambda: DropSpec(p=True), "p"),
        (lambda: DropSpec(p="0.2"), "p"),
        (lambda: DropSpec(p=math.nan), "p"),
        (lambda: DropSpec(p=0.1, streams="poses"), "streams"),
        (lambda: DropSpec(p=0.1, streams=[]), "streams"),
        (lambda: DropSpec(p=0.1, direction="sideways"), "direction"),
        (lambda: DelaySpec(mean_s=-0.01), "mean_s"),
        (lambda: DelaySpec(mean_s=0.1, jitter_s=-1.0), "jitter_s"),
        (lambda: DelaySpec(mean_s=0.1, distribution="pareto"), "distribution"),
        (lambda: DelaySpec(mean_s=0.1, fifo=1), "fifo"),
        (lambda: DuplicateSpec(p=2), "p"),
        (lambda: ReorderSpec(window=0), "window"),
        (lambda: ReorderSpec(window=1.5), "window"),
        (lambda: ReorderSpec(max_hold_s=0.0), "max_hold_s"),
        (lambda: CorruptSpec(p=0.5, bytes=0), "bytes"),
        (lambda: CorruptSpec(p=0.5, mode="scramble"), "mode"),
        (lambda: PartitionSpec(groups=[[0, 1]]), "groups"),
        (lambda: PartitionSpec(groups=[[0, 1], []]), "groups"),
        (lambda: PartitionSpec(groups=[[0, 1], [1, 2]]), "groups"),
        (lambda: PartitionSpec(groups=[[0], [-1]]), "groups"),
        (lambda: PartitionSpec(groups=[[0], [1]], world_group=2), "world_group"),
    ],
)
def test_invalid_specs_are_refused_naming_the_parameter(make, param):
    with pytest.raises(FaultSpecError) as caught:
        make()
    assert caught.value.param == param
    assert str(caught.value).startswith(f"{param}: ")


def test_specs_are_normalised():
    assert DropSpec(p=1).p == 1.0 and isinstance(DropSpec(p=1).p, float)
    assert DropSpec(p=0.1, streams="pose").streams == ("pose",)
    assert DropSpec(p=0.1, streams=["pose", "state"]).streams == ("pose", "state")
    assert DropSpec(p=0.1).streams == "all"
    assert PartitionSpec(groups=[[0, 1], [2]]).groups == ((0, 1), (2,))
    assert PartitionSpec(groups=[[0], [1]]).direction == "both"
    assert DropSpec(p=0.1).direction == "in"


def test_applies_selects_direction_and_streams():
    spec = DropSpec(p=0.1, streams=["pose", "command"], direction="out")
    assert spec.applies("out", "pose") and spec.applies("out", "command")
    assert not spec.applies("in", "pose")
    assert not spec.applies("out", "state")
    both = DropSpec(p=0.1, direction="both")
    assert both.applies("in", "tick") and both.applies("out", "telemetry")


def test_partition_groups_and_cuts():
    spec = PartitionSpec(groups=[[0, 1], [2, 3]], world_group=0)
    assert [spec.group_of(i) for i in (0, 1, 2, 3, 4, None)] == [0, 0, 1, 1, None, 0]
    assert spec.cuts(0, 2) and spec.cuts(None, 3) and spec.cuts(3, None)
    assert not spec.cuts(0, 1) and not spec.cuts(None, 1) and not spec.cuts(4, 0)
    assert not PartitionSpec(groups=[[0], [1]]).cuts(None, 1)


def test_keys_name_their_robot_and_stream():
    assert robot_in_key(KEYS.pose(7)) == 7
    assert robot_in_key(KEYS.alive(12)) == 12
    assert robot_in_key(KEYS.tick) is None
    assert robot_in_key(KEYS.world_alive) is None
    assert robot_in_key("nsb/run/robot/07/pose") is None
    assert [stream_of_key(k) for k in (KEYS.state(1), KEYS.command(2), KEYS.tick)] == [
        "state",
        "command",
        "tick",
    ]


def test_composition_order_is_the_one_documented():
    """docs/FAULTS.md and the fault layer's docstring both spell the order out."""
    from nsb_swarm.protocol import faults

    order = [spec.__name__.removesuffix("Spec").lower() for spec in COMPOSITION_ORDER]
    assert order == ["partition", "drop", "corrupt", "duplicate", "reorder", "delay"]
    docs = (Path(__file__).parents[1] / "docs" / "FAULTS.md").read_text()
    for text in (docs, faults.__doc__):
        listed = re.search(r"within a kind:\s+([a-z,\s]+)\.", text)
        assert listed, "the composition order is not spelt out"
        assert [word.strip() for word in listed.group(1).split(",")] == order


# --- drop and determinism ------------------------------------------------------------------------------


def test_drop_rate_is_within_a_binomial_bound_and_counted(net):
    n, p = 4000, 0.3
    receiver = net.faulty(robot_id=0, seed=11)
    receiver.activate("loss", DropSpec(p=p))
    heard = collect(receiver, KEYS.poses)
    send_poses(net.plain(), n)
    dropped = n - len(heard)
    assert abs(dropped - n * p) <= 4 * math.sqrt(n * p * (1 - p))
    assert receiver.counters() == {
        "loss": {"pose": {**dict.fromkeys(COUNTERS, 0), "seen": n, "dropped": dropped}}
    }
    assert ticks_heard(heard) == sorted(ticks_heard(heard))


def delivered_ticks(seed: int, specs: dict) -> list[int]:
    group = Net()
    try:
        receiver = group.faulty(robot_id=0, seed=seed)
        for fault_id, spec in specs.items():
            receiver.activate(fault_id, spec)
        heard = collect(receiver, KEYS.poses)
        send_poses(group.plain(), 300)
        return ticks_heard(heard)
    finally:
        group.close()


def test_same_seed_same_decisions_other_seed_other_decisions():
    specs = {"loss": DropSpec(p=0.4), "copy": DuplicateSpec(p=0.3), "swap": ReorderSpec(p=0.2, window=2)}
    first = delivered_ticks(5, specs)
    assert first == delivered_ticks(5, specs)
    assert first != delivered_ticks(6, specs)


def test_a_faults_decisions_do_not_depend_on_another_fault_activated_after_it():
    alone = delivered_ticks(9, {"loss": DropSpec(p=0.5)})
    with_other = delivered_ticks(9, {"loss": DropSpec(p=0.5), "copy": DuplicateSpec(p=0.5, streams="state")})
    assert alone == with_other


def test_streams_and_direction_select_what_is_hit(net):
    sender = net.faulty(robot_id=1, seed=1)
    sender.activate("mute-pose", DropSpec(p=1.0, streams="pose", direction="out"))
    poses, commands = collect(net.plain(), KEYS.poses), collect(net.plain(), KEYS.commands)
    own = collect(sender, KEYS.poses)
    send_poses(sender, 5)
    for _ in range(5):
        sender.put(KEYS.command(1), b"c", "command")
    assert poses == [] and own == []
    assert len(commands) == 5
    assert sender.counters()["mute-pose"] == {"pose": {**dict.fromkeys(COUNTERS, 0), "seen": 5, "dropped": 5}}


def test_deactivate_restores_clean_delivery_and_keeps_the_counters(net):
    receiver = net.faulty(seed=2)
    heard = collect(receiver, KEYS.poses)
    sender = net.plain()
    receiver.activate("loss", DropSpec(p=1.0))
    send_poses(sender, 10)
    assert receiver.deactivate("loss") is True
    assert receiver.deactivate("loss") is False
    assert receiver.active == {}
    send_poses(sender, 10)
    assert ticks_heard(heard) == list(range(10))
    assert receiver.counters()["loss"]["pose"]["dropped"] == 10


def test_activation_errors(net):
    transport = net.faulty()
    transport.activate("x", DropSpec(p=0.1))
    with pytest.raises(ValueError, match="already active"):
        transport.activate("x", DropSpec(p=0.2))
    with pytest.raises(TypeError, match="not a fault specification"):
        transport.activate("y", object())


# --- delay -------------------------------------------------------------------------------------------


def test_delay_is_measured_fifo_and_never_blocks_the_sender(net):
    receiver = net.faulty(seed=3)
    receiver.activate("slow", DelaySpec(mean_s=0.08, jitter_s=0.03))
    arrivals: list[tuple[int, float, int]] = []
    receiver.subscribe_callback(
        KEYS.poses,
        lambda s: arrivals.append((decode(s.payload).tick, time.monotonic(), threading.get_ident())),
    )
    sender = net.plain()
    sent = {}
    began = time.monotonic()
    for k in range(40):
        sent[k] = time.monotonic()
        sender.put(KEYS.pose(1), pose(1, k), "pose")
    assert time.monotonic() - began < 0.5, "put waited for the delay"
    wait_for(lambda: len(arrivals) == 40)
    assert [tick for tick, _, _ in arrivals] == list(range(40))
    delays = [at - sent[tick] for tick, at, _ in arrivals]
    assert min(delays) >= 0.05 - 1e-3
    assert 0.07 <= float(np.mean(delays)) <= 0.15
    assert threading.get_ident() not in {thread for _, _, thread in arrivals}
    counts = receiver.counters()["slow"]["pose"]
    assert counts["seen"] == counts["delayed"] == 40


def test_delay_without_fifo_lets_messages_overtake(net):
    receiver = net.faulty(seed=4)
    receiver.activate("jitter", DelaySpec(mean_s=0.05, jitter_s=0.04, fifo=False))
    heard = collect(receiver, KEYS.poses)
    send_poses(net.plain(), 30)
    wait_for(lambda: len(heard) == 30)
    order = ticks_heard(heard)
    assert sorted(order) == list(range(30)) and order != list(range(30))


def test_messages_after_a_delay_is_switched_off_still_wait_their_turn(net):
    receiver = net.faulty(seed=5)
    heard = collect(receiver, KEYS.poses)
    sender = net.plain()
    receiver.activate("slow", DelaySpec(mean_s=0.1, distribution="normal"))
    send_poses(sender, 3)
    receiver.deactivate("slow")
    sender.put(KEYS.pose(1), pose(1, 3), "pose")
    assert heard == []
    wait_for(lambda: len(heard) == 4)
    assert ticks_heard(heard) == [0, 1, 2, 3]


def test_closing_discards_pending_deliveries(net):
    receiver = net.faulty(seed=6)
    heard = collect(receiver, KEYS.poses)
    receiver.activate("slow", DelaySpec(mean_s=0.2))
    send_poses(net.plain(), 5)
    receiver.close()
    time.sleep(0.3)
    assert heard == []


# --- duplicate, reorder, corrupt -------------------------------------------------------------------


def test_duplicates_are_counted_and_delivered_right_after_the_original(net):
    receiver = net.faulty(seed=7)
    receiver.activate("copy", DuplicateSpec(p=0.5))
    heard = collect(receiver, KEYS.poses)
    send_poses(net.plain(), 400)
    order = ticks_heard(heard)
    duplicated = receiver.counters()["copy"]["pose"]["duplicated"]
    assert len(order) == 400 + duplicated
    assert abs(duplicated - 200) <= 4 * math.sqrt(100)
    assert sorted(set(order)) == list(range(400)) and order == sorted(order)
    assert sum(1 for a, b in zip(order, order[1:], strict=False) if a == b) == duplicated


def test_reorder_swaps_with_the_next_message(net):
    receiver = net.faulty(seed=8)
    receiver.activate("swap", ReorderSpec(window=1))
    heard = collect(receiver, KEYS.poses)
    send_poses(net.plain(), 10)
    assert ticks_heard(heard) == [1, 0, 3, 2, 5, 4, 7, 6, 9, 8]
    assert receiver.counters()["swap"]["pose"]["reordered"] == 5


def test_reorder_window_lets_several_overtake(net):
    receiver = net.faulty(seed=8)
    receiver.activate("late", ReorderSpec(window=2))
    heard = collect(receiver, KEYS.poses)
    send_poses(net.plain(), 9)
    assert ticks_heard(heard) == [1, 2, 0, 4, 5, 3, 7, 8, 6]


def test_reorder_is_per_key(net):
    receiver = net.faulty(seed=8)
    receiver.activate("swap", ReorderSpec(window=1))
    heard = collect(receiver, KEYS.poses)
    sender = net.plain()
    for k in range(2):
        for i in (1, 2):
            sender.put(KEYS.pose(i), pose(i, k), "pose")
    assert [(decode(s.payload).robot_id, decode(s.payload).tick) for s in heard] == [
        (1, 1),
        (1, 0),
        (2, 1),
        (2, 0),
    ]


def test_a_held_message_is_released_after_max_hold_or_on_deactivate(net):
    receiver = net.faulty(seed=8)
    heard = collect(receiver, KEYS.poses)
    sender = net.plain()
    receiver.activate("swap", ReorderSpec(max_hold_s=0.05))
    sender.put(KEYS.pose(1), pose(1, 0), "pose")
    assert heard == []
    wait_for(lambda: len(heard) == 1, timeout=1.0)
    sender.put(KEYS.pose(1), pose(1, 1), "pose")
    receiver.deactivate("swap")
    assert ticks_heard(heard) == [0, 1]


def test_truncated_payloads_fail_decode_and_are_counted_invalid(net):
    receiver = net.faulty(seed=9)
    receiver.activate("bad", CorruptSpec(p=1.0, mode="truncate"))
    heard = collect(receiver, KEYS.poses)
    send_poses(net.plain(), 200)
    stats = StreamStats("pose")
    assert all(stats.decode_or_count(s.payload, Pose, key=s.key) is None for s in heard)
    assert stats.invalid == 200 and stats.received == 0
    assert set(stats.invalid_by_kind) == {"encoding"}
    assert receiver.counters()["bad"]["pose"]["corrupted"] == 200


def test_flipped_bytes_change_exactly_k_bytes_and_validation_catches_many(net):
    receiver = net.faulty(seed=10)
    receiver.activate("bad", CorruptSpec(p=0.5, bytes=3))
    heard = collect(receiver, KEYS.poses)
    send_poses(net.plain(), 400)
    changed = [s for k, s in enumerate(heard) if s.payload != pose(1, k)]
    corrupted = receiver.counters()["bad"]["pose"]["corrupted"]
    assert len(heard) == 400 and len(changed) == corrupted and abs(corrupted - 200) <= 40
    for k, sample in enumerate(heard):
        original = pose(1, k)
        differing = sum(a != b for a, b in zip(sample.payload, original, strict=True))
        assert differing in (0, 3) and len(sample.payload) == len(original)
    stats = StreamStats("pose")
    for sample in heard:
        stats.decode_or_count(sample.payload, Pose, n_robots=4, key=sample.key, robot_id=1)
    assert stats.invalid + stats.received == 400
    # Three flipped bytes rarely all land inside numbers: about 95 % of such payloads are refused.
    assert 0.85 * corrupted <= stats.invalid <= corrupted


def test_corruption_happens_before_duplication(net):
    receiver = net.faulty(seed=12)
    receiver.activate("copy", DuplicateSpec(p=1.0))
    receiver.activate("bad", CorruptSpec(p=1.0, bytes=2))
    assert list(receiver.active) == ["bad", "copy"]
    heard = collect(receiver, KEYS.poses)
    send_poses(net.plain(), 20)
    assert len(heard) == 40
    for first, second in zip(heard[::2], heard[1::2], strict=True):
        assert first.payload == second.payload
    assert all(s.payload != pose(1, k // 2) for k, s in enumerate(heard))


# --- partition ---------------------------------------------------------------------------------------


class Swarm:
    """A world and four robots, every process faulty; the ears record what each hears."""

    def __init__(self, net: Net) -> None:
        self.world = net.faulty(None, seed=20)
        self.robots = [net.faulty(i, seed=21 + i) for i in range(4)]
        self.world_ears = {"commands": collect(self.world, KEYS.commands)}
        self.robot_ears = [
            {
                "poses": collect(r, KEYS.poses),
                "state": collect(r, KEYS.state(i)),
                "tick": collect(r, KEYS.tick),
            }
            for i, r in enumerate(self.robots)
        ]

    def everyone(self) -> list[FaultyTransport]:
        return [self.world, *self.robots]

    def round(self) -> None:
        live = np.ones(4, dtype=bool)
        self.world.put(KEYS.tick, encode(Tick(tick=0, t=0.0, live=live, stamp=1.0)), "tick")
        for i, robot in enumerate(self.robots):
            self.world.put(KEYS.state(i), b"state", "state")
            robot.put(KEYS.pose(i), pose(i, 0), "pose")
            robot.put(KEYS.command(i), b"command", "command")

    def clear(self) -> None:
        for ears in [self.world_ears, *self.robot_ears]:
            for heard in ears.values():
                heard.clear()


def senders(samples) -> list[int]:
    return sorted(robot_in_key(s.key) for s in samples)


def test_partition_blocks_exactly_the_cross_group_traffic(net):
    swarm = Swarm(net)
    spec = PartitionSpec(groups=[[0, 1], [2, 3]])
    for transport in swarm.everyone():
        transport.activate("split", spec)
    swarm.round()
    assert senders(swarm.world_ears["commands"]) == [0, 1, 2, 3]
    for i, ears in enumerate(swarm.robot_ears):
        assert senders(ears["poses"]) == ([0, 1] if i < 2 else [2, 3])
        assert len(ears["state"]) == len(ears["tick"]) == 1
    assert swarm.robots[0].counters()["split"]["pose"]["dropped"] == 2
    world_counts = swarm.world.counters()["split"]
    assert {stream: c["seen"] for stream, c in world_counts.items()} == {"tick": 1, "state": 4, "command": 4}
    assert all(c["dropped"] == 0 for c in world_counts.values())
    for transport in swarm.everyone():
        transport.deactivate("split")
    swarm.clear()
    swarm.round()
    assert all(senders(ears["poses"]) == [0, 1, 2, 3] for ears in swarm.robot_ears)


def test_a_partition_with_the_world_cuts_the_other_side_off_the_world(net):
    swarm = Swarm(net)
    for transport in swarm.everyone():
        transport.activate("split", PartitionSpec(groups=[[0, 1], [2, 3]], world_group=0))
    swarm.round()
    assert senders(swarm.world_ears["commands"]) == [0, 1]
    assert [len(ears["state"]) for ears in swarm.robot_ears] == [1, 1, 0, 0]
    assert [len(ears["tick"]) for ears in swarm.robot_ears] == [1, 1, 0, 0]
    assert swarm.world.counters()["split"]["state"]["dropped"] == 2


def test_a_partition_applied_by_one_side_alone_cuts_its_puts(net):
    world = net.faulty(None)
    heard = [collect(net.plain(), KEYS.state(i)) for i in range(3)]
    world.activate("split", PartitionSpec(groups=[[0], [1, 2]], world_group=1, direction="out"))
    for i in range(3):
        world.put(KEYS.state(i), b"s", "state")
    assert [len(h) for h in heard] == [0, 1, 1]


def test_a_partition_hides_the_other_sides_tokens_until_it_heals(net):
    world = net.faulty(None)
    events: list[LivelinessEvent] = []
    world.liveliness_callback(KEYS.robots_alive, events.append)
    robots = [net.plain() for _ in range(3)]
    for i, robot in enumerate(robots):
        robot.declare_token(KEYS.alive(i))
    assert events == [LivelinessEvent(KEYS.alive(i), True) for i in range(3)]
    events.clear()
    world.activate("split", PartitionSpec(groups=[[0], [1, 2]], world_group=0))
    assert events == [LivelinessEvent(KEYS.alive(1), False), LivelinessEvent(KEYS.alive(2), False)]
    events.clear()
    robots[2].close()
    late = net.plain()
    late.declare_token(KEYS.alive(1))  # a second holder: the key stays alive, the bus says nothing
    assert events == []
    world.deactivate("split")
    assert events == [LivelinessEvent(KEYS.alive(1), True)]


# --- over real Zenoh ---------------------------------------------------------------------------------


def landed(transport: FaultyTransport, fault_id: str, stream: str, n: int) -> int:
    """How many deliveries ``n`` messages make through drop and duplicate faults (once all are seen)."""
    counts = transport.counters()
    seen = counts[fault_id][stream]["seen"]
    if seen < n:
        return -1
    return seen - counts[fault_id][stream]["dropped"] + sum(c[stream]["duplicated"] for c in counts.values())


def replay(seed: int, specs: dict, payloads: list[bytes], key: str) -> list[bytes]:
    group = Net()
    try:
        receiver = group.faulty(robot_id=0, seed=seed)
        for fault_id, spec in specs.items():
            receiver.activate(fault_id, spec)
        heard = collect(receiver, key)
        sender = group.plain()
        for payload in payloads:
            sender.put(key, payload, "pose")
        wait_for(lambda: len(heard) == landed(receiver, "loss", "pose", len(payloads)))
        return [s.payload for s in heard]
    finally:
        group.close()


@pytest.mark.network
async def test_over_zenoh_the_same_seed_makes_the_same_decisions_as_in_memory():
    port, keys = free_port(), Keys(unique_run_id())
    specs = {
        "loss": DropSpec(p=0.3),
        "copy": DuplicateSpec(p=0.2),
        "slow": DelaySpec(mean_s=0.01, jitter_s=0.005),
    }
    payloads = [pose(1, k) for k in range(300)]
    with (
        FaultyTransport(
            ZenohTransport(peer_config(listen_port=port)), 0, np.random.default_rng(3)
        ) as receiver,
        ZenohTransport(peer_config(connect_ports=[port])) as sender,
    ):
        inbox = receiver.subscribe(keys.poses)
        deadline = time.monotonic() + 10
        while not await inbox.wait(0.05):
            assert time.monotonic() < deadline, "the sessions never connected"
            sender.put(keys.pose(1), b"probe", "pose")
        await asyncio.sleep(0.2)
        inbox.drain()
        for fault_id, spec in specs.items():
            receiver.activate(fault_id, spec)
        for payload in payloads:
            sender.put(keys.pose(1), payload, "pose")
        expected = replay(3, specs, payloads, keys.pose(1))
        heard = []
        while len(heard) != landed(receiver, "loss", "pose", 300) and await inbox.wait(5.0):
            heard += [s.payload for s in inbox.drain()]
        counts = receiver.counters()
    assert heard == expected
    assert 0 < counts["loss"]["pose"]["dropped"] < 300 and counts["copy"]["pose"]["duplicated"] > 0
