"""The bridge from Zenoh's callback threads to asyncio: a deque that wakes the loop only when it must.

Zenoh has no asyncio API; its callbacks run on its own threads and must not block. One
``call_soon_threadsafe`` per sample caps a process at a fraction of what Zenoh delivers, so the callback
only appends to a deque, and the loop is woken only when a waiter has reason to run: an *urgent* item came
(the default), or as many *batched* items as the waiter asked for (its quorum) are queued. A robot that
waits for the poses of its M neighbours asks for a quorum of M and is woken once, not once per pose.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class InboxClosedError(Exception):
    """``Inbox.get`` on a closed inbox with nothing left in it."""


class Inbox(Generic[T]):
    """A thread-safe queue filled from any thread and consumed from one asyncio event loop.

    Items pushed before ``close`` can still be read after it; ``get`` raises ``InboxClosedError`` only once
    the inbox is closed and empty.

    Attributes:
        wakeups: how many times a push (or ``close``) woke a waiter.
        overflowed: items discarded because ``maxlen`` items were already queued (oldest first).
        discarded: items pushed after ``close`` (ignored).
    """

    def __init__(self, maxlen: int | None = None, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Create an empty inbox.

        Args:
            maxlen: keep at most this many items, dropping the oldest (freshest-wins streams); None for
                no limit.
            loop: the consuming event loop; default the running loop if there is one, else the loop of
                the first ``get``/``wait``.
        """
        self._items: deque[T] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._loop = loop if loop is not None else _running_loop()
        self._waiter: asyncio.Future | None = None
        self._quorum = 1
        self._urgent = False
        self._wake_pending = False
        self._closed = False
        self._close_callbacks: list[Callable[[], None]] = []
        self.wakeups = 0
        self.overflowed = 0
        self.discarded = 0

    def __len__(self) -> int:
        return len(self._items)

    @property
    def closed(self) -> bool:
        """Whether ``close`` has been called."""
        return self._closed

    def push(self, item: T, urgent: bool = True) -> None:
        """Queue ``item``; safe from any thread, never blocks, never raises (even if the loop is closed).

        Args:
            urgent: wake a waiter at once; False: only once its quorum of items is queued.
        """
        with self._lock:
            if self._closed:
                self.discarded += 1
                return
            if len(self._items) == self._items.maxlen:
                self.overflowed += 1
            self._items.append(item)
            self._urgent = self._urgent or urgent
            loop = self._claim_wake() if self._satisfied() else None
        if loop is not None:
            call_soon_safe(loop, self._wake)

    def push_batched(self, item: T) -> None:
        """``push(item, urgent=False)``, as a one-argument callback."""
        self.push(item, urgent=False)

    def drain(self) -> list[T]:
        """Everything queued, oldest first, without waiting."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self._urgent = False
        return items

    async def get(self) -> T:
        """The oldest item, waiting for one.

        Raises:
            InboxClosedError: the inbox is closed and empty.
        """
        while True:
            with self._lock:
                if self._items:
                    item = self._items.popleft()
                    self._urgent = self._urgent and bool(self._items)
                    return item
                if self._closed:
                    raise InboxClosedError
            await self.wait(None)

    async def wait(self, timeout: float | None, quorum: int = 1) -> bool:
        """Wait until an urgent item or ``quorum`` items are queued, at most ``timeout`` s (None: no limit).

        Returns:
            True if that many items (or an urgent one) are queued, or the inbox is closed with items
            left; False on timeout (fewer items may be queued: ``drain`` them), or if the inbox is closed
            and empty.
        """
        loop = asyncio.get_running_loop()
        deadline = None if timeout is None else loop.time() + timeout
        while True:
            with self._lock:
                self._bind(loop)
                self._quorum = max(quorum, 1)
                if self._satisfied():
                    return bool(self._items)
                remaining = None if deadline is None else deadline - loop.time()
                if remaining is not None and remaining <= 0:
                    return False
                waiter = self._waiter = loop.create_future()
            expiry = None if remaining is None else loop.call_later(remaining, _settle, waiter)
            try:
                await waiter
            finally:
                if expiry is not None:
                    expiry.cancel()
                with self._lock:
                    if self._waiter is waiter:
                        self._waiter = None

    def on_close(self, callback: Callable[[], None]) -> None:
        """Run ``callback`` (once) when the inbox is closed, e.g. to undeclare its subscription."""
        self._close_callbacks.append(callback)

    def close(self) -> None:
        """Stop accepting items and wake any waiter; idempotent, callable from any thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            loop = self._claim_wake()
        if loop is not None:
            call_soon_safe(loop, self._wake)
        callbacks, self._close_callbacks = self._close_callbacks, []
        for callback in callbacks:
            callback()

    def __aiter__(self) -> Inbox[T]:
        return self

    async def __anext__(self) -> T:
        try:
            return await self.get()
        except InboxClosedError:
            raise StopAsyncIteration from None

    def _satisfied(self) -> bool:
        """Whether a waiter would have reason to run now (lock held)."""
        return self._urgent or len(self._items) >= self._quorum or self._closed

    def _claim_wake(self) -> asyncio.AbstractEventLoop | None:
        """The loop to wake, or None if nobody waits or a wake-up is already pending (lock held)."""
        if self._loop is None or self._waiter is None or self._wake_pending:
            return None
        self._wake_pending = True
        return self._loop

    def _bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """Bind to the running loop on first use (lock held)."""
        if self._loop is None:
            self._loop = loop
        elif self._loop is not loop:
            raise RuntimeError("an Inbox is consumed from one event loop only")

    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
            self.wakeups += 1
            waiter = self._waiter
        _settle(waiter)


def _settle(waiter: asyncio.Future | None) -> None:
    """End a wait (woken or timed out); the waiter re-checks what is queued."""
    if waiter is not None and not waiter.done():
        waiter.set_result(None)


def _running_loop() -> asyncio.AbstractEventLoop | None:
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        return None


def call_soon_safe(loop: asyncio.AbstractEventLoop, callback: Callable[[], None]) -> None:
    """Schedule ``callback`` on ``loop`` from any thread; a loop already closed (the process is shutting
    down) is ignored instead of raising in the caller's thread."""
    with contextlib.suppress(RuntimeError):
        loop.call_soon_threadsafe(callback)
