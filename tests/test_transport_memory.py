"""The in-memory transport behaves like the network one (matching, liveliness, queryables, closing), the
Inbox wakes its loop once per burst, and a wrapper sees every message in and out."""

from __future__ import annotations

import asyncio
import logging
import threading

import pytest

from nsb_swarm.protocol.bridge import Inbox, InboxClosedError
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.memory_transport import MemoryBus, MemoryTransport
from nsb_swarm.protocol.transport import LivelinessEvent, Sample, TransportClosedError, TransportWrapper

KEYS = Keys("mem")


@pytest.fixture
def bus():
    return MemoryBus()


@pytest.fixture
def pair(bus):
    a, b = MemoryTransport(bus), MemoryTransport(bus)
    try:
        yield a, b
    finally:
        a.close()
        b.close()


async def test_publications_reach_matching_subscriptions_in_order(pair):
    a, b = pair
    poses = a.subscribe(KEYS.poses)
    robot7 = a.subscribe(KEYS.robot(7))
    own = b.subscribe(KEYS.command(7))
    b.put(KEYS.pose(7), b"p7", "pose")
    b.put(KEYS.pose(2), b"p2", "pose")
    b.put(KEYS.command(7), b"c7", "command")
    b.put(KEYS.tick, b"t", "tick")
    assert poses.drain() == [Sample(KEYS.pose(7), b"p7"), Sample(KEYS.pose(2), b"p2")]
    assert robot7.drain() == [Sample(KEYS.pose(7), b"p7"), Sample(KEYS.command(7), b"c7")]
    assert await own.get() == Sample(KEYS.command(7), b"c7")


def test_subscriptions_made_or_removed_after_a_publication_are_honoured(pair):
    a, b = pair
    first = a.subscribe(KEYS.poses)
    b.put(KEYS.pose(1), b"1", "pose")
    second = a.subscribe(KEYS.robot(1))
    b.put(KEYS.pose(1), b"2", "pose")
    first.close()
    b.put(KEYS.pose(1), b"3", "pose")
    assert [s.payload for s in first.drain()] == [b"1", b"2"]
    assert [s.payload for s in second.drain()] == [b"2", b"3"]


async def test_buses_are_isolated(bus):
    with MemoryTransport(bus) as a, MemoryTransport(MemoryBus()) as other:
        inbox = a.subscribe("**")
        other.put(KEYS.tick, b"x", "tick")
        assert inbox.drain() == []


def test_put_refuses_unknown_streams_and_wildcard_keys(pair):
    a, _ = pair
    with pytest.raises(ValueError, match="unknown stream 'gossip'"):
        a.put(KEYS.tick, b"x", "gossip")
    with pytest.raises(ValueError, match="wildcards"):
        a.put(KEYS.poses, b"x", "pose")
    with pytest.raises(ValueError, match="empty chunk"):
        a.subscribe("nsb//x")
    with pytest.raises(ValueError, match="QoS mode"):
        MemoryTransport(MemoryBus(), qos_mode="turbo")


def test_closing_an_inbox_unsubscribes(pair):
    a, b = pair
    inbox = a.subscribe(KEYS.poses)
    inbox.close()
    b.put(KEYS.pose(1), b"x", "pose")
    assert inbox.drain() == [] and inbox.discarded == 0


async def test_liveliness_reports_current_tokens_first_then_changes(pair, bus):
    a, b = pair
    b.declare_token(KEYS.alive(1))
    watch = a.watch_liveliness(KEYS.robots_alive)
    assert watch.drain() == [LivelinessEvent(KEYS.alive(1), True)]
    token = b.declare_token(KEYS.alive(2))
    a.declare_token(KEYS.world_alive)
    assert await a.alive_keys(KEYS.robots_alive, timeout=0.1) == [KEYS.alive(1), KEYS.alive(2)]
    token.undeclare()
    token.undeclare()
    assert watch.drain() == [LivelinessEvent(KEYS.alive(2), True), LivelinessEvent(KEYS.alive(2), False)]
    with MemoryTransport(bus) as c:
        c.declare_token(KEYS.alive(1))  # a second holder of the same key: no event
    assert watch.drain() == []
    b.close()  # what a crash looks like to the others
    assert watch.drain() == [LivelinessEvent(KEYS.alive(1), False)]
    assert await a.alive_keys(KEYS.root + "/alive/**", timeout=0.1) == [KEYS.world_alive]


async def test_queryables_answer_matching_queries(pair, caplog):
    a, b = pair
    a.serve(KEYS.scenario, lambda: b"scenario-bytes")
    assert await b.query(KEYS.scenario, timeout=1.0) == [Sample(KEYS.scenario, b"scenario-bytes")]
    assert await b.query(KEYS.root + "/**?detail=full", timeout=1.0) == [
        Sample(KEYS.scenario, b"scenario-bytes")
    ]
    assert await b.query(KEYS.tick, timeout=1.0) == []

    def broken() -> bytes:
        raise RuntimeError("no scenario yet")

    b.serve(KEYS.root + "/broken", broken)
    with caplog.at_level(logging.WARNING, logger="nsb_swarm.protocol"):
        assert await a.query(KEYS.root + "/*", timeout=1.0) == [Sample(KEYS.scenario, b"scenario-bytes")]
    assert "queryable nsb/mem/broken failed" in caplog.text


async def test_close_is_idempotent_undeclares_everything_and_wakes_waiters(bus):
    observer = MemoryTransport(bus)
    node = MemoryTransport(bus)
    watch = observer.watch_liveliness(KEYS.robots_alive)
    inbox = node.subscribe(KEYS.tick)
    node.declare_token(KEYS.alive(4))
    node.serve(KEYS.scenario, lambda: b"s")
    observer.put(KEYS.tick, b"before", "tick")
    waiter = asyncio.create_task(_get_all(inbox))
    await asyncio.sleep(0)
    node.close()
    node.close()
    assert await waiter == [Sample(KEYS.tick, b"before")]
    assert watch.drain() == [LivelinessEvent(KEYS.alive(4), True), LivelinessEvent(KEYS.alive(4), False)]
    assert await observer.query(KEYS.scenario, timeout=0.1) == []
    for operation in (
        lambda: node.put(KEYS.tick, b"x", "tick"),
        lambda: node.subscribe(KEYS.tick),
        lambda: node.declare_token(KEYS.alive(4)),
        lambda: node.serve(KEYS.scenario, lambda: b""),
    ):
        with pytest.raises(TransportClosedError):
            operation()
    with pytest.raises(TransportClosedError):
        await node.query(KEYS.scenario, timeout=0.1)
    observer.close()


async def _get_all(inbox: Inbox) -> list:
    return [item async for item in inbox]


async def test_async_context_manager_closes(bus):
    async with MemoryTransport(bus) as transport:
        transport.declare_token(KEYS.world_alive)
    assert transport.closed
    assert bus.tokens("**") == []


def test_a_failing_undeclare_does_not_stop_close(bus, caplog):
    transport = MemoryTransport(bus)
    broken = transport.declare_token(KEYS.alive(1))
    transport.declare_token(KEYS.alive(2))

    def fail() -> None:
        raise RuntimeError("backend gone")

    broken.also(fail)
    with caplog.at_level(logging.WARNING, logger="nsb_swarm.protocol"):
        transport.close()
    assert "failed to undeclare during close" in caplog.text
    assert bus.tokens("**") == []


class Recorder(TransportWrapper):
    """Records every put and delivers only every other incoming sample."""

    def __init__(self, inner):
        super().__init__(inner)
        self.sent = []

    def put(self, key, payload, stream):
        self.sent.append((key, stream))
        super().put(key, payload, stream)

    def subscribe_callback(self, keyexpr, callback):
        seen = []

        def every_other(sample):
            seen.append(sample)
            if len(seen) % 2:
                callback(sample)

        return super().subscribe_callback(keyexpr, every_other)


async def test_a_wrapper_sees_every_message_in_and_out(bus):
    plain = MemoryTransport(bus)
    wrapped = Recorder(MemoryTransport(bus))
    inbox = wrapped.subscribe(KEYS.poses)
    for i in range(4):
        plain.put(KEYS.pose(i), b"x", "pose")
    wrapped.put(KEYS.command(0), b"u", "command")
    assert [s.key for s in inbox.drain()] == [KEYS.pose(0), KEYS.pose(2)]
    assert wrapped.sent == [(KEYS.command(0), "command")]
    wrapped.declare_token(KEYS.alive(0))
    wrapped.close()
    assert wrapped.inner.closed and inbox.closed
    assert bus.tokens("**") == []
    with pytest.raises(TransportClosedError):
        wrapped.put(KEYS.command(0), b"u", "command")
    plain.close()


async def test_inbox_wakes_the_loop_once_per_burst():
    inbox: Inbox[int] = Inbox()
    waiter = asyncio.create_task(inbox.wait(5.0))
    await asyncio.sleep(0)  # the waiter is armed
    pusher = threading.Thread(target=lambda: [inbox.push(i) for i in range(1000)])
    pusher.start()
    pusher.join()  # the loop is blocked meanwhile: every push lands in one burst
    assert await waiter is True
    assert inbox.drain() == list(range(1000))
    assert inbox.wakeups == 1
    inbox.push(1000)  # nobody waits: nothing to wake
    await asyncio.sleep(0)
    assert inbox.wakeups == 1
    assert [await inbox.get()] == [1000]


async def test_inbox_wakes_for_a_quorum_of_batched_items_or_one_urgent_item():
    inbox: Inbox[int] = Inbox()
    waiter = asyncio.create_task(inbox.wait(5.0, quorum=3))
    await asyncio.sleep(0)
    for i in range(2):
        threading.Thread(target=inbox.push_batched, args=(i,)).start()
    await asyncio.sleep(0.05)
    assert not waiter.done() and inbox.wakeups == 0  # two of three: still asleep
    threading.Thread(target=inbox.push_batched, args=(2,)).start()
    assert await asyncio.wait_for(waiter, 5.0) is True
    assert inbox.drain() == [0, 1, 2] and inbox.wakeups == 1

    waiter = asyncio.create_task(inbox.wait(5.0, quorum=10))
    await asyncio.sleep(0)
    threading.Thread(target=inbox.push, args=(3,)).start()  # urgent
    assert await asyncio.wait_for(waiter, 5.0) is True
    assert inbox.drain() == [3] and inbox.wakeups == 2


async def test_inbox_wait_for_a_quorum_times_out_with_fewer_items_queued():
    inbox: Inbox[int] = Inbox()
    inbox.push_batched(1)
    assert await inbox.wait(0.02, quorum=2) is False
    assert inbox.drain() == [1]
    inbox.push_batched(2)
    inbox.push_batched(3)
    assert await inbox.wait(0.02, quorum=2) is True  # already there: no sleep
    assert inbox.wakeups == 0


async def test_inbox_wait_times_out_and_returns_true_when_items_arrive():
    inbox: Inbox[str] = Inbox()
    assert await inbox.wait(0.01) is False
    loop = asyncio.get_running_loop()
    loop.call_later(0.01, lambda: threading.Thread(target=inbox.push, args=("late",)).start())
    assert await inbox.wait(5.0) is True
    assert inbox.drain() == ["late"]
    inbox.close()
    assert await inbox.wait(5.0) is False
    with pytest.raises(InboxClosedError):
        await inbox.get()


def test_inbox_keeps_the_latest_when_bounded():
    inbox: Inbox[int] = Inbox(maxlen=3)
    for i in range(5):
        inbox.push(i)
    assert inbox.drain() == [2, 3, 4]
    assert inbox.overflowed == 2


def test_inbox_push_is_safe_after_the_loop_closed():
    loop = asyncio.new_event_loop()
    inbox: Inbox[int] = Inbox(loop=loop)
    loop.close()
    errors = []

    def push() -> None:
        try:
            inbox.push(1)
            inbox.close()
            inbox.push(2)
        except Exception as error:
            errors.append(error)

    thread = threading.Thread(target=push)
    thread.start()
    thread.join()
    assert errors == []
    assert inbox.drain() == [1] and inbox.discarded == 1


def test_inbox_belongs_to_one_loop():
    inbox: Inbox[int] = Inbox()
    asyncio.run(inbox.wait(0))
    with pytest.raises(RuntimeError, match="one event loop"):
        asyncio.run(inbox.wait(0))
