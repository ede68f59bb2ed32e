"""An in-process stand-in for a Zenoh network, so node logic can be tested fast and deterministically.

Several ``MemoryTransport``s share one ``MemoryBus`` the way several sessions share a network: the
same key-expression matching (``*`` one chunk, ``**`` any number), liveliness tokens counted per key
(a key is alive while any transport holds a token on it), and queryables. Delivery is synchronous and
in publication order, to every matching subscription including the publisher's own. Nothing is ever
lost or delayed: faults belong in a ``TransportWrapper``.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import threading
from collections import Counter
from collections.abc import Callable

from nsb_swarm.protocol.config import check_qos_mode, stream_qos
from nsb_swarm.protocol.keys import concrete_key, intersects, selector_key, validate_keyexpr
from nsb_swarm.protocol.transport import Handle, LivelinessEvent, Sample, Transport

_LOG = logging.getLogger("nsb_swarm.protocol")

Remover = Callable[[], None]


class MemoryBus:
    """The shared medium of a group of ``MemoryTransport``s. Thread-safe."""

    def __init__(self) -> None:
        # Re-entrant: a callback may publish or declare while the bus is delivering to it.
        self._lock = threading.RLock()
        self._ids = itertools.count()
        self._subscribers: dict[int, tuple[str, Callable[[Sample], None]]] = {}
        self._watchers: dict[int, tuple[str, Callable[[LivelinessEvent], None]]] = {}
        self._queryables: dict[int, tuple[str, Callable[[], bytes]]] = {}
        self._tokens: Counter[str] = Counter()
        # Matching subscriptions per published key: a swarm publishes the same keys every tick.
        self._routes: dict[str, list[Callable[[Sample], None]]] = {}

    def publish(self, key: str, payload: bytes) -> None:
        """Deliver ``payload`` to every subscription matching ``key``."""
        with self._lock:
            targets = self._routes.get(key)
            if targets is None:
                targets = [cb for keyexpr, cb in self._subscribers.values() if intersects(keyexpr, key)]
                self._routes[key] = targets
        sample = Sample(key, payload)
        for callback in targets:
            callback(sample)

    def subscribe(self, keyexpr: str, callback: Callable[[Sample], None]) -> Remover:
        """Register a subscription; returns the function that removes it."""
        return self._register(self._subscribers, (keyexpr, callback))

    def serve(self, key: str, handler: Callable[[], bytes | None]) -> Remover:
        """Register a queryable; returns the function that removes it."""
        return self._register(self._queryables, (key, handler))

    def answers(self, selector: str) -> list[Sample]:
        """Ask every queryable matching ``selector``; a failing handler is logged and skipped."""
        keyexpr = selector_key(selector)
        with self._lock:
            targets = [
                (key, handler) for key, handler in self._queryables.values() if intersects(key, keyexpr)
            ]
        replies = []
        for key, handler in targets:
            try:
                payload = handler()
            except Exception:
                _LOG.warning("queryable %s failed", key, exc_info=True)
                continue
            if payload is not None:
                replies.append(Sample(key, bytes(payload)))
        return replies

    def add_token(self, key: str) -> Remover:
        """Hold a liveliness token on ``key``; returns the function that releases it."""
        with self._lock:
            self._tokens[key] += 1
            if self._tokens[key] == 1:
                self._notify(key, alive=True)
        return _once(lambda: self._drop_token(key))

    def watch(self, keyexpr: str, callback: Callable[[LivelinessEvent], None]) -> Remover:
        """Report current tokens matching ``keyexpr`` as alive, then every change; returns the remover."""
        with self._lock:
            for key in self.tokens(keyexpr):
                callback(LivelinessEvent(key, alive=True))
            return self._register(self._watchers, (keyexpr, callback))

    def tokens(self, keyexpr: str) -> list[str]:
        """The keys of the tokens held now that match ``keyexpr``, sorted."""
        with self._lock:
            return sorted(key for key in self._tokens if intersects(keyexpr, key))

    def _drop_token(self, key: str) -> None:
        with self._lock:
            self._tokens[key] -= 1
            if self._tokens[key] == 0:
                del self._tokens[key]
                self._notify(key, alive=False)

    def _notify(self, key: str, alive: bool) -> None:
        """Tell matching watchers (lock held, so events keep the order of the changes)."""
        for keyexpr, callback in list(self._watchers.values()):
            if intersects(keyexpr, key):
                callback(LivelinessEvent(key, alive))

    def _register(self, table: dict, entry: tuple) -> Remover:
        with self._lock:
            entry_id = next(self._ids)
            table[entry_id] = entry
            self._routes.clear()

        def remove() -> None:
            with self._lock:
                table.pop(entry_id, None)
                self._routes.clear()

        return remove


def _once(function: Callable[[], None]) -> Remover:
    done = False

    def call() -> None:
        nonlocal done
        if not done:
            done = True
            function()

    return call


class MemoryTransport(Transport):
    """A ``Transport`` on a ``MemoryBus``. Closing it is what a crash looks like to the others: its
    tokens disappear and its subscriptions and queryables stop."""

    def __init__(self, bus: MemoryBus, qos_mode: str = "lockstep") -> None:
        """Attach to ``bus``.

        Args:
            bus: the shared medium.
            qos_mode: ``"lockstep"`` or ``"realtime"``; only used to check stream names, as the Zenoh
                transport would.
        """
        super().__init__()
        self.bus = bus
        self.qos_mode = check_qos_mode(qos_mode)

    def put(self, key: str, payload: bytes, stream: str) -> None:
        self._check_open()
        stream_qos(self.qos_mode, stream)
        self.bus.publish(concrete_key(key), bytes(payload))

    def subscribe_callback(self, keyexpr: str, callback: Callable[[Sample], None]) -> Handle:
        self._check_open()
        return self._own(Handle(self.bus.subscribe(validate_keyexpr(keyexpr), callback)))

    def liveliness_callback(self, keyexpr: str, callback: Callable[[LivelinessEvent], None]) -> Handle:
        self._check_open()
        return self._own(Handle(self.bus.watch(validate_keyexpr(keyexpr), callback)))

    def declare_token(self, key: str) -> Handle:
        self._check_open()
        return self._own(Handle(self.bus.add_token(concrete_key(key))))

    def serve(self, key: str, handler: Callable[[], bytes | None]) -> Handle:
        self._check_open()
        return self._own(Handle(self.bus.serve(concrete_key(key), handler)))

    async def query(self, selector: str, timeout: float) -> list[Sample]:
        self._check_open()
        await asyncio.sleep(0)  # a query is a suspension point on every transport
        return self.bus.answers(selector)

    async def alive_keys(self, keyexpr: str, timeout: float) -> list[str]:
        self._check_open()
        await asyncio.sleep(0)
        return self.bus.tokens(validate_keyexpr(keyexpr))

    def _shutdown(self) -> None:
        """Nothing beyond the undeclarations: the bus outlives its transports."""
