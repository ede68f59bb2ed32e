"""The live view: the running swarm served to the Foxglove app over the SDK's WebSocket server.

The same messages as a recording (see :mod:`nsb_swarm.world.recording`), on the same topics, so the
layout ``deploy/layouts/nsb-swarm.json`` serves both. Open ``ws://127.0.0.1:<port>`` as a Foxglove
WebSocket data source (the SDK speaks the ``foxglove.sdk.v1`` subprotocol).

The tick loop pays little: a message is built only while a client subscribes to its topic, and at most
``max_rate_hz`` ticks per second of wall time are published (the trails still get every tick).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

import foxglove
from foxglove.websocket import ChannelView, Client, ServerListener

from nsb_swarm.world.recording import TOPIC_OBSTACLES, SwarmPublisher

LIVE_HOST = "127.0.0.1"
"""Loopback only: the view is for the machine running the swarm."""
DEFAULT_PORT = 8765
DEFAULT_MAX_RATE_HZ = 30.0


class _ObstacleSubscriptions(ServerListener):
    """Notes a client's subscription to the obstacle set, which is published only when it changes: the
    view sends it again for the newcomer (the SDK calls this from its own thread)."""

    def __init__(self) -> None:
        self.new = threading.Event()

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        if channel.topic == TOPIC_OBSTACLES:
            self.new.set()


class LiveView(SwarmPublisher):
    """Serves ticks and logs live; ``write_tick`` and ``log`` as in :class:`SwarmPublisher`.

    Args:
        scenario: the scenario (see :class:`~nsb_swarm.world.recording.RunRecorder`).
        task_names: names of the columns of ``active``, in order.
        port: TCP port on 127.0.0.1; 0 picks a free one (see :attr:`port`).
        max_rate_hz: most ticks published per second of wall time.
    """

    def __init__(
        self,
        scenario: Mapping[str, Any],
        task_names: tuple[str, ...],
        port: int = DEFAULT_PORT,
        max_rate_hz: float = DEFAULT_MAX_RATE_HZ,
    ) -> None:
        """Serve on ``LIVE_HOST``:``port`` (0: any free port).

        Raises:
            OSError: the server cannot listen there (the port is taken, say).
        """
        context = foxglove.Context()
        self._subscriptions = _ObstacleSubscriptions()
        try:
            self._server = foxglove.start_server(
                name="nsb-swarm",
                host=LIVE_HOST,
                port=port,
                context=context,
                server_listener=self._subscriptions,
            )
        except RuntimeError as error:  # the SDK raises FoxgloveError as a RuntimeError
            raise OSError(f"cannot serve the live view on {LIVE_HOST}:{port}: {error}") from None
        super().__init__(context, scenario, task_names, min_period_s=1.0 / max_rate_hz)
        self._closed = False

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return self._server.port

    def _announce_obstacles(self, t: float, log_time: int) -> None:
        """The obstacle set, also again whenever a client has subscribed to it since it was sent."""
        if self._subscriptions.new.is_set():
            self._subscriptions.new.clear()
            self._obstacles_announced = False
        super()._announce_obstacles(t, log_time)

    @property
    def url(self) -> str:
        """The WebSocket address to open in Foxglove."""
        return f"ws://{LIVE_HOST}:{self.port}"

    def close(self) -> None:
        """Stop serving. Idempotent."""
        if self._closed:
            return
        self._closed = True
        super().close()
        self._server.stop()
