"""The event loops a node process can run on (``processes.run_event_loop``): each runs the node's
coroutine to its end, and the asyncio bridge wakes it from a foreign thread on either; and the
process's memory hand-back after start-up."""

from __future__ import annotations

import asyncio
import sys
import threading

import pytest

from nsb_swarm.deploy.processes import DEFAULT_EVENT_LOOP, EVENT_LOOPS, release_free_memory, run_event_loop
from nsb_swarm.protocol.bridge import Inbox

pytestmark = pytest.mark.timeout(30)


def test_uvloop_is_the_default_where_it_is_installed() -> None:
    pytest.importorskip("uvloop")
    assert DEFAULT_EVENT_LOOP == "uvloop"


@pytest.mark.parametrize("event_loop", EVENT_LOOPS)
def test_the_coroutine_runs_on_the_loop_asked_for_and_its_result_comes_back(event_loop: str) -> None:
    async def main() -> int:
        module = type(asyncio.get_running_loop()).__module__
        return 7 if module.startswith(event_loop) else 0

    assert run_event_loop(main, event_loop) == 7


@pytest.mark.parametrize("event_loop", EVENT_LOOPS)
def test_a_foreign_thread_wakes_a_quorum_wait_once(event_loop: str) -> None:
    """Items pushed batched from another thread (as Zenoh's callbacks do) wake the waiter once its
    quorum is in, and every item arrives in order."""
    n = 500

    async def main() -> int:
        inbox: Inbox[int] = Inbox()
        waiting = asyncio.Event()

        def produce() -> None:
            for k in range(n):
                inbox.push_batched(k)

        async def consume() -> list[int]:
            waiting.set()
            assert await inbox.wait(10.0, quorum=n)
            return inbox.drain()

        consumer = asyncio.ensure_future(consume())
        await waiting.wait()
        thread = threading.Thread(target=produce)
        thread.start()
        items = await consumer
        thread.join()
        assert items == list(range(n))
        return inbox.wakeups

    assert run_event_loop(main, event_loop) == 1


def test_an_unknown_event_loop_is_refused() -> None:
    async def main() -> int:
        return 0

    with pytest.raises(ValueError, match="event loop must be one of"):
        run_event_loop(main, "tornado")


@pytest.mark.skipif(sys.platform != "linux", reason="glibc's malloc_trim")
def test_free_memory_is_given_back_on_linux() -> None:
    assert release_free_memory() is True
