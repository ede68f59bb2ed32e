"""The small interface node logic uses to talk to the swarm, whatever carries the bytes.

A ``Transport`` publishes payloads on keys, delivers matching samples into ``Inbox``es, holds liveliness
tokens, watches other tokens, serves latched data and queries it. ``ZenohTransport`` carries it over
Zenoh, ``MemoryTransport`` inside one process. Implementations provide a few primitives (callback
based: ``subscribe_callback``, ``liveliness_callback``); the inbox-returning methods are built on them
here, so a wrapper that overrides ``put`` and the callback primitives (``TransportWrapper``) sees every
message in and out, which is where faults can be injected.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import NamedTuple

from nsb_swarm.protocol.bridge import Inbox

_LOG = logging.getLogger("nsb_swarm.protocol")


class Sample(NamedTuple):
    """One publication (or query reply) as received; a named tuple, the cheapest record to build for
    every sample a process hears.

    Attributes:
        key: the concrete key it was published on.
        payload: its bytes.
    """

    key: str
    payload: bytes


@dataclass(frozen=True)
class LivelinessEvent:
    """A liveliness token appearing (``alive``) or disappearing.

    Attributes:
        key: the token's key.
        alive: True when it appeared (or was already there when watching began), False when it went.
    """

    key: str
    alive: bool


class TransportClosedError(RuntimeError):
    """An operation on a transport that has been closed."""


class Handle:
    """Something declared on a transport (subscription, token, queryable); ``undeclare`` is idempotent."""

    def __init__(self, undeclare: Callable[[], None]) -> None:
        """Wrap the function that releases the declaration."""
        self._finalizers = [undeclare]
        self._done = False

    @property
    def undeclared(self) -> bool:
        """Whether ``undeclare`` has run."""
        return self._done

    def also(self, callback: Callable[[], None]) -> None:
        """Run ``callback`` too when this is undeclared (after the release itself)."""
        self._finalizers.append(callback)

    def undeclare(self) -> None:
        """Release the declaration; later calls do nothing.

        Every finalizer runs even if an earlier one fails; the first failure is then re-raised.
        """
        if self._done:
            return
        self._done = True
        failure: Exception | None = None
        for finalizer in self._finalizers:
            try:
                finalizer()
            except Exception as error:
                failure = failure or error
        if failure is not None:
            raise failure


class Transport(ABC):
    """The node's view of the swarm. Use it from one event loop; close it on every path out.

    Closing undeclares everything declared through the transport and closes its inboxes (a task
    waiting in ``Inbox.get`` gets ``InboxClosedError``). It is also a context manager, sync and async.
    """

    def __init__(self) -> None:
        self._handles: dict[int, Handle] = {}
        self._closed = False

    @property
    def closed(self) -> bool:
        """Whether ``close`` has been called."""
        return self._closed

    def reaches_anyone(self) -> bool | None:
        """Whether the transport is connected to any other session now; None where that is not known
        (a medium with no connections, like the memory bus)."""
        return None

    @abstractmethod
    def put(self, key: str, payload: bytes, stream: str) -> None:
        """Publish ``payload`` on the concrete ``key`` with the QoS of ``stream`` (see config.STREAMS).

        Call it from the event loop: it does not wait for delivery, only (BLOCK streams, congested
        network) for queue space.

        Raises:
            TransportClosedError: after ``close``.
            ValueError: unknown stream or invalid key.
        """

    @abstractmethod
    def subscribe_callback(self, keyexpr: str, callback: Callable[[Sample], None]) -> Handle:
        """Call ``callback(sample)`` for every publication matching ``keyexpr``.

        The callback may run on a transport thread: it must be fast, must not block and must not close
        the transport. Prefer ``subscribe``.
        """

    @abstractmethod
    def liveliness_callback(self, keyexpr: str, callback: Callable[[LivelinessEvent], None]) -> Handle:
        """Call ``callback(event)`` for liveliness tokens matching ``keyexpr``, current ones first (as
        alive). Same threading rules as ``subscribe_callback``; prefer ``watch_liveliness``."""

    @abstractmethod
    def declare_token(self, key: str) -> Handle:
        """Hold a liveliness token on ``key`` until undeclared, the transport closed or the process gone."""

    @abstractmethod
    def serve(self, key: str, handler: Callable[[], bytes | None]) -> Handle:
        """Answer queries matching ``key`` with ``handler()`` (latched data such as the scenario); a
        handler that returns None has nothing to say yet and sends no answer.

        ``handler`` may run on a transport thread: it should return prepared bytes, not compute. An
        exception in it is logged and the query gets no answer from this transport.
        """

    @abstractmethod
    async def query(self, selector: str, timeout: float) -> list[Sample]:
        """Every answer to ``selector`` from the matching ``serve``rs within ``timeout`` seconds."""

    @abstractmethod
    async def alive_keys(self, keyexpr: str, timeout: float) -> list[str]:
        """The keys of the liveliness tokens matching ``keyexpr`` now (gathered within ``timeout`` s)."""

    @abstractmethod
    def _shutdown(self) -> None:
        """Release the backend once every declaration is undeclared (called once, by ``close``)."""

    def subscribe(self, keyexpr: str, maxlen: int | None = None) -> Inbox[Sample]:
        """An inbox of every ``Sample`` published on keys matching ``keyexpr``.

        Args:
            keyexpr: key expression, wildcards ``*`` and ``**`` allowed.
            maxlen: keep only the latest ``maxlen`` samples (freshest-wins streams); None for all.

        Closing the inbox unsubscribes.
        """
        inbox: Inbox[Sample] = Inbox(maxlen=maxlen)
        return self._tie(inbox, self.subscribe_callback(keyexpr, inbox.push))

    def watch_liveliness(self, keyexpr: str) -> Inbox[LivelinessEvent]:
        """An inbox of ``LivelinessEvent``s for tokens matching ``keyexpr``; current tokens come first."""
        inbox: Inbox[LivelinessEvent] = Inbox()
        return self._tie(inbox, self.liveliness_callback(keyexpr, inbox.push))

    def close(self) -> None:
        """Undeclare everything, close every inbox and release the backend. Idempotent, never raises
        for a declaration that fails to undeclare (it is logged). Never call it from a callback."""
        if self._closed:
            return
        self._closed = True
        try:
            for handle in reversed(list(self._handles.values())):
                try:
                    handle.undeclare()
                except Exception:
                    _LOG.warning("failed to undeclare during close", exc_info=True)
        finally:
            self._shutdown()

    def _own(self, handle: Handle) -> Handle:
        """Track ``handle`` so that ``close`` undeclares it (for implementations)."""
        self._check_open()
        self._handles[id(handle)] = handle
        handle.also(lambda: self._handles.pop(id(handle), None))
        return handle

    def _check_open(self) -> None:
        if self._closed:
            raise TransportClosedError(f"{type(self).__name__} is closed")

    @staticmethod
    def _tie(inbox: Inbox, handle: Handle) -> Inbox:
        """Closing the inbox undeclares ``handle``; undeclaring ``handle`` closes the inbox."""
        inbox.on_close(handle.undeclare)
        handle.also(inbox.close)
        return inbox

    def __enter__(self) -> Transport:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    async def __aenter__(self) -> Transport:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class TransportWrapper(Transport):
    """A transport that forwards everything to ``inner``: subclass it and override ``put``,
    ``subscribe_callback`` or ``liveliness_callback`` to observe, delay, drop or alter traffic.

    Inboxes made by the wrapper are fed through its (overridden) callback primitives. Closing the
    wrapper closes ``inner``.
    """

    def __init__(self, inner: Transport) -> None:
        """Wrap ``inner``, which the wrapper now owns."""
        super().__init__()
        self.inner = inner

    def put(self, key: str, payload: bytes, stream: str) -> None:
        self._check_open()
        self.inner.put(key, payload, stream)

    def subscribe_callback(self, keyexpr: str, callback: Callable[[Sample], None]) -> Handle:
        self._check_open()
        return self.inner.subscribe_callback(keyexpr, callback)

    def liveliness_callback(self, keyexpr: str, callback: Callable[[LivelinessEvent], None]) -> Handle:
        self._check_open()
        return self.inner.liveliness_callback(keyexpr, callback)

    def declare_token(self, key: str) -> Handle:
        self._check_open()
        return self.inner.declare_token(key)

    def serve(self, key: str, handler: Callable[[], bytes | None]) -> Handle:
        self._check_open()
        return self.inner.serve(key, handler)

    async def query(self, selector: str, timeout: float) -> list[Sample]:
        self._check_open()
        return await self.inner.query(selector, timeout)

    async def alive_keys(self, keyexpr: str, timeout: float) -> list[str]:
        self._check_open()
        return await self.inner.alive_keys(keyexpr, timeout)

    def reaches_anyone(self) -> bool | None:
        return self.inner.reaches_anyone()

    def _shutdown(self) -> None:
        self.inner.close()
