"""The ``Transport`` over a Zenoh session.

One session per transport. Publishers are declared once per (key, stream) with the stream's QoS from
``config.QOS`` and cached. Zenoh callbacks only convert the sample and push it into an ``Inbox``; they run
on a Python thread of their own per subscriber (Zenoh's default), which measured cheaper than running
them on Zenoh's receiving threads (``indirect=False``) or pumping a FIFO channel a burst at a time: a
callback on a Zenoh thread must create a Python thread state and take the GIL for every sample. Query
replies are collected by a callback whose drop (the query's end) resolves a future on the loop, so
nothing here blocks the event loop. A callback subscriber keeps a non-daemon thread alive: close the
transport on every path out (``with``/``finally``), never from a callback.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import threading
import time
from collections.abc import Callable

import zenoh

from nsb_swarm.protocol.bridge import call_soon_safe
from nsb_swarm.protocol.config import (
    StreamQoS,
    ZenohSetupError,
    check_qos_mode,
    session_endpoints,
    stream_qos,
    zenoh_setup_error,
)
from nsb_swarm.protocol.keys import concrete_key, selector_key, validate_keyexpr
from nsb_swarm.protocol.transport import Handle, LivelinessEvent, Sample, Transport

_LOG = logging.getLogger("nsb_swarm.protocol")

CLIENT_WAIT_S = 30.0
"""How long a client session keeps trying to reach what it connects to, s. Zenoh's client mode tries
once and fails, so a world or robot started before its router (on another host, say) would exit at once;
peers keep trying in the background by themselves."""

_RETRY_S = 0.25

_GRACE_S = 1.0
"""How long past its own timeout a query may take before we stop waiting for Zenoh to end it."""


def qos_options(qos: StreamQoS) -> dict:
    """Keyword arguments of ``Session.get`` (and the common part of ``declare_publisher``) for ``qos``."""
    return {
        "congestion_control": getattr(zenoh.CongestionControl, qos.congestion.upper()),
        "priority": getattr(zenoh.Priority, qos.priority.upper()),
        "express": qos.express,
    }


def publisher_options(qos: StreamQoS) -> dict:
    """Keyword arguments of ``Session.declare_publisher`` for ``qos``."""
    reliability = zenoh.Reliability.RELIABLE if qos.reliable else zenoh.Reliability.BEST_EFFORT
    return {**qos_options(qos), "reliability": reliability}


def open_session(
    config: zenoh.Config, what: str = "the Zenoh session", client_wait_s: float = CLIENT_WAIT_S
) -> zenoh.Session:
    """``zenoh.open(config)``; a client session with endpoints to connect to that cannot connect yet is
    tried again every ``_RETRY_S`` for ``client_wait_s`` seconds (saying so once; Ctrl-C ends the wait).

    Raises:
        ZenohSetupError: it could not open (an endpoint in use, nothing to connect to, ...), naming
            ``what`` could not.
    """
    endpoints = ", ".join(session_endpoints(config, "connect"))
    try:
        return zenoh.open(config)
    except zenoh.ZError as error:
        if json.loads(config.get_json("mode")) != "client" or not endpoints or client_wait_s <= 0:
            raise zenoh_setup_error(error, f"cannot open {what}") from None
    _LOG.warning("nothing to connect to at %s yet: trying for %g s", endpoints, client_wait_s)
    give_up = time.monotonic() + client_wait_s
    with _interruptible():
        try:
            while True:
                time.sleep(_RETRY_S)
                try:
                    return zenoh.open(config)
                except zenoh.ZError as error:
                    if time.monotonic() >= give_up:
                        raise zenoh_setup_error(error, f"cannot open {what}") from None
        except KeyboardInterrupt:
            raise ZenohSetupError(f"cannot open {what}: interrupted while waiting for {endpoints}") from None


@contextlib.contextmanager
def _interruptible():
    """The first Ctrl-C raises KeyboardInterrupt at once (asyncio's own handler would only cancel the
    main task, which a blocking wait never sees); the handler before is restored on the way out."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)


class ZenohTransport(Transport):
    """A ``Transport`` on its own Zenoh session."""

    def __init__(
        self, config: zenoh.Config, qos_mode: str = "lockstep", client_wait_s: float = CLIENT_WAIT_S
    ) -> None:
        """Open the session.

        Args:
            config: see ``config.zenoh_config``.
            qos_mode: ``"lockstep"`` or ``"realtime"``: which column of ``config.QOS`` publishers use.
            client_wait_s: a client session keeps trying to connect this long (``open_session``).

        Raises:
            ValueError: unknown ``qos_mode``.
            ZenohSetupError: the session could not open (endpoint in use, nothing to connect to, ...).
        """
        super().__init__()
        self.qos_mode = check_qos_mode(qos_mode)
        self._publishers: dict[tuple[str, str], zenoh.Publisher] = {}
        self._session = open_session(config, client_wait_s=client_wait_s)

    @property
    def zid(self) -> str:
        """The session's Zenoh id (hexadecimal)."""
        return str(self._session.zid())

    def reaches_anyone(self) -> bool | None:
        if self.closed:
            return None
        info = self._session.info
        return bool(info.peers_zid() or info.routers_zid())

    def put(self, key: str, payload: bytes, stream: str) -> None:
        publisher = self._publishers.get((key, stream))
        if publisher is None:
            publisher = self._declare_publisher(key, stream)
        publisher.put(payload)

    def _declare_publisher(self, key: str, stream: str) -> zenoh.Publisher:
        self._check_open()
        options = publisher_options(stream_qos(self.qos_mode, stream))
        publisher = self._session.declare_publisher(concrete_key(key), **options)
        self._publishers[(key, stream)] = publisher
        return publisher

    def subscribe_callback(self, keyexpr: str, callback: Callable[[Sample], None]) -> Handle:
        self._check_open()

        put = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == put:
                callback(Sample(str(sample.key_expr), sample.payload.to_bytes()))

        subscriber = self._session.declare_subscriber(validate_keyexpr(keyexpr), on_sample)
        return self._own(Handle(subscriber.undeclare))

    def liveliness_callback(self, keyexpr: str, callback: Callable[[LivelinessEvent], None]) -> Handle:
        self._check_open()

        def on_sample(sample: zenoh.Sample) -> None:
            callback(LivelinessEvent(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        liveliness = self._session.liveliness()
        subscriber = liveliness.declare_subscriber(validate_keyexpr(keyexpr), on_sample, history=True)
        return self._own(Handle(subscriber.undeclare))

    def declare_token(self, key: str) -> Handle:
        self._check_open()
        token = self._session.liveliness().declare_token(concrete_key(key))
        return self._own(Handle(token.undeclare))

    def serve(self, key: str, handler: Callable[[], bytes | None]) -> Handle:
        self._check_open()

        def on_query(query: zenoh.Query) -> None:
            with query:  # leaving it finalises the query, so the querier is not kept waiting
                try:
                    payload = handler()
                except Exception:
                    _LOG.warning("queryable %s failed", key, exc_info=True)
                    return
                if payload is not None:
                    query.reply(key, payload)

        queryable = self._session.declare_queryable(concrete_key(key), on_query, complete=True)
        return self._own(Handle(queryable.undeclare))

    async def query(self, selector: str, timeout: float) -> list[Sample]:
        self._check_open()
        selector_key(selector)  # refuse a malformed selector as the memory transport does
        options = qos_options(stream_qos(self.qos_mode, "scenario"))
        replies: list[Sample] = []

        def on_reply(reply: zenoh.Reply) -> None:
            sample = reply.ok
            if sample is None:
                # a queryable that has nothing yet, or answers after the timeout: the caller retries
                _LOG.debug("query %s: error reply %r", selector, reply.err.payload.to_bytes())
            else:
                replies.append(Sample(str(sample.key_expr), sample.payload.to_bytes()))

        await _collect(
            lambda handler: self._session.get(selector, handler, timeout=timeout, **options),
            on_reply,
            timeout,
        )
        return replies

    async def alive_keys(self, keyexpr: str, timeout: float) -> list[str]:
        self._check_open()
        keys: list[str] = []

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                keys.append(str(reply.ok.key_expr))

        liveliness = self._session.liveliness()
        await _collect(
            lambda handler: liveliness.get(validate_keyexpr(keyexpr), handler, timeout=timeout),
            on_reply,
            timeout,
        )
        return sorted(keys)

    def _shutdown(self) -> None:
        publishers, self._publishers = list(self._publishers.values()), {}
        for publisher in publishers:
            try:
                publisher.undeclare()
            except zenoh.ZError:
                _LOG.warning("failed to undeclare a publisher during close", exc_info=True)
        self._session.close()


async def _collect(
    start: Callable[[zenoh.handlers.Callback], None], on_reply: Callable[[zenoh.Reply], None], timeout: float
) -> None:
    """Run a Zenoh get with a callback handler and wait, without blocking the loop, until it ends."""
    loop = asyncio.get_running_loop()
    finished = loop.create_future()

    def resolve() -> None:
        if not finished.done():
            finished.set_result(None)

    start(zenoh.handlers.Callback(on_reply, lambda: call_soon_safe(loop, resolve)))
    await asyncio.wait([finished], timeout=timeout + _GRACE_S)
