"""The live view over the Foxglove SDK's WebSocket server, checked with a standard-library client.

The client speaks just enough RFC 6455 (client frames masked, server frames read whole) and the
``foxglove.sdk.v1`` subprotocol: JSON text frames for control, binary ``messageData`` frames
(opcode 1, subscription id u32, log time u64 ns, payload) for messages.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from nsb_swarm.world.live import LiveView
from nsb_swarm.world.recording import (
    TOPIC_LOG,
    TOPIC_OBSTACLES,
    TOPIC_ROBOTS,
    TOPIC_SCENE,
    TOPIC_SWARM,
    nanoseconds,
)

SUBPROTOCOL = "foxglove.sdk.v1"
TASKS = ("obstacle", "goal", "swarm")
N = 5
SCENARIO = {
    "obstacles": {"centres": [[100.0, 100.0]], "radii": [10.0], "d_o": [15.0]},
    "goal": {"position": [450.0, 450.0], "radius": 5.0},
    "arena": {"size": [500.0, 500.0]},
    "robots": {"count": N},
}
MESSAGE_DATA = 0x01
TEXT, BINARY, CLOSE = 0x1, 0x2, 0x8


class FoxgloveClient:
    """A minimal Foxglove WebSocket client on the standard library."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        key = base64.b64encode(os.urandom(16)).decode()
        request = (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
        )
        self.sock.sendall(request.encode())
        response = b""
        while b"\r\n\r\n" not in response:
            response += self._exactly(1)
        self.handshake = response.decode().lower()

    def _exactly(self, size: int) -> bytes:
        data = b""
        while len(data) < size:
            chunk = self.sock.recv(size - len(data))
            if not chunk:
                raise ConnectionError("server closed the connection")
            data += chunk
        return data

    def frame(self, timeout: float = 5.0) -> tuple[int, bytes]:
        """The next whole frame: (opcode, payload)."""
        self.sock.settimeout(timeout)
        first, second = self._exactly(2)
        assert first & 0x80, "fragmented frames are not expected from the server"
        size = second & 0x7F
        if size == 126:
            (size,) = struct.unpack(">H", self._exactly(2))
        elif size == 127:
            (size,) = struct.unpack(">Q", self._exactly(8))
        return first & 0x0F, self._exactly(size)

    def send_json(self, message: dict) -> None:
        data = json.dumps(message).encode()
        mask = os.urandom(4)
        if len(data) < 126:
            header = bytes([0x80 | TEXT, 0x80 | len(data)])
        else:
            header = bytes([0x80 | TEXT, 0x80 | 126]) + struct.pack(">H", len(data))
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        self.sock.sendall(header + mask + masked)

    def control_messages(self) -> Iterator[dict]:
        while True:
            opcode, payload = self.frame()
            if opcode == TEXT:
                yield json.loads(payload)

    def advertised(self, topics: set[str]) -> dict[str, dict]:
        """Channels by topic, once every one of ``topics`` has been advertised."""
        channels: dict[str, dict] = {}
        for message in self.control_messages():
            if message["op"] == "advertise":
                channels.update({c["topic"]: c for c in message["channels"]})
            if topics <= channels.keys():
                return channels
        raise AssertionError("unreachable")

    def subscribe(self, channels: list[dict]) -> None:
        subscriptions = [{"id": i, "channelId": c["id"]} for i, c in enumerate(channels)]
        self.send_json({"op": "subscribe", "subscriptions": subscriptions})

    def message(self, timeout: float) -> tuple[int, int, bytes] | None:
        """The next messageData as (subscription id, log time ns, payload), or None after ``timeout``."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                opcode, payload = self.frame(timeout=left)
            except TimeoutError:
                return None
            if opcode == BINARY and payload[0] == MESSAGE_DATA:
                subscription, log_time = struct.unpack("<IQ", payload[1:13])
                return subscription, log_time, payload[13:]
        return None

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def live() -> Iterator[LiveView]:
    view = LiveView(SCENARIO, TASKS, port=0, max_rate_hz=1000.0)
    yield view
    view.close()


@pytest.fixture
def client(live: LiveView) -> Iterator[FoxgloveClient]:
    connection = FoxgloveClient(live.port)
    yield connection
    connection.close()


def tick(k: int) -> dict:
    rng = np.random.default_rng([7, k])
    return {
        "tick": k,
        "t": 0.05 * k,
        "positions": rng.uniform(0.0, 500.0, (N, 2)) / 7.0,
        "velocities": rng.normal(size=(N, 2)),
        "active": rng.uniform(size=(N, len(TASKS))) < 0.5,
        "monitor": {"V": rng.normal(size=N), "stalled": rng.uniform(size=N) < 0.5},
    }


def publish_until_received(publish: Callable[[int], None], client: FoxgloveClient) -> tuple[int, int, bytes]:
    """Publish k = 0, 1, ... until the subscription (set up asynchronously by the server) delivers."""
    for k in range(500):
        publish(k)
        received = client.message(timeout=0.02)
        if received is not None:
            return received
    raise AssertionError("no message reached the subscribed client")


def test_server_speaks_the_sdk_subprotocol_and_advertises_the_swarm_topics(client: FoxgloveClient) -> None:
    assert "101 switching protocols" in client.handshake
    assert f"sec-websocket-protocol: {SUBPROTOCOL}" in client.handshake
    server_info = next(client.control_messages())
    assert (server_info["op"], server_info["name"]) == ("serverInfo", "nsb-swarm")
    topics = {TOPIC_SCENE, TOPIC_ROBOTS, TOPIC_SWARM, TOPIC_OBSTACLES, TOPIC_LOG}
    channels = client.advertised(topics)
    assert channels[TOPIC_SCENE]["schemaName"] == "foxglove.SceneUpdate"
    assert channels[TOPIC_LOG]["schemaName"] == "foxglove.Log"
    assert channels[TOPIC_ROBOTS]["encoding"] == "json"


def test_subscribed_client_receives_exact_positions_at_simulation_time(
    live: LiveView, client: FoxgloveClient
) -> None:
    client.subscribe([client.advertised({TOPIC_ROBOTS})[TOPIC_ROBOTS]])
    written: dict[int, dict] = {}

    def publish(k: int) -> None:
        written[k] = tick(k)
        live.write_tick(**written[k])

    _, log_time, payload = publish_until_received(publish, client)
    message = json.loads(payload)
    expected = written[message["tick"]]
    assert log_time == nanoseconds(expected["t"])
    assert np.array_equal(np.stack([message["x"], message["y"]], axis=-1), expected["positions"])
    assert message["monitor"]["stalled"] == expected["monitor"]["stalled"].tolist()


def test_logs_reach_a_log_subscriber(live: LiveView, client: FoxgloveClient) -> None:
    client.subscribe([client.advertised({TOPIC_LOG})[TOPIC_LOG]])
    _, log_time, payload = publish_until_received(
        lambda k: live.log(0.5 * k, f"robot {k} lost", level="warning", name="launcher"), client
    )
    message = json.loads(payload)
    k = int(message["message"].split()[1])
    assert message["message"] == f"robot {k} lost"
    assert (message["level"], message["name"], log_time) == (3, "launcher", nanoseconds(0.5 * k))


def test_publishing_is_rate_limited() -> None:
    view = LiveView(SCENARIO, TASKS, port=0, max_rate_hz=0.01)
    connection = FoxgloveClient(view.port)
    try:
        connection.subscribe([connection.advertised({TOPIC_ROBOTS})[TOPIC_ROBOTS]])
        publish_until_received(lambda k: view.write_tick(**tick(k)), connection)
        for k in range(20):
            view.write_tick(**tick(1000 + k))
        assert connection.message(timeout=0.3) is None
    finally:
        connection.close()
        view.close()


def hung_up(connection: FoxgloveClient, timeout: float = 5.0) -> bool:
    """True when the server ends the connection (close frame or EOF) within ``timeout`` seconds."""
    try:
        while connection.frame(timeout=timeout)[0] != CLOSE:
            pass
    except TimeoutError:
        return False
    except ConnectionError:
        pass
    return True


def test_close_is_idempotent_and_ends_the_connections() -> None:
    view = LiveView(SCENARIO, TASKS, port=0)
    assert view.url == f"ws://127.0.0.1:{view.port}"
    connection = FoxgloveClient(view.port)
    try:
        next(connection.control_messages())
        view.close()
        view.close()
        assert hung_up(connection)
    finally:
        connection.close()


def test_a_client_that_subscribes_late_still_gets_the_obstacle_set(live: LiveView) -> None:
    """The obstacle set is published when it changes; a second client subscribing later, while the first
    still watches, gets it too (it got nothing, the other topics at full rate)."""
    first = FoxgloveClient(live.port)
    first.subscribe([first.advertised({TOPIC_OBSTACLES})[TOPIC_OBSTACLES]])
    _, _, sent = publish_until_received(lambda k: live.write_tick(**tick(k)), first)
    second = FoxgloveClient(live.port)
    try:
        second.subscribe([second.advertised({TOPIC_OBSTACLES})[TOPIC_OBSTACLES]])
        _, _, late = publish_until_received(lambda k: live.write_tick(**tick(100 + k)), second)
    finally:
        second.close()
        first.close()
    assert json.loads(sent)["x"] == json.loads(late)["x"] == [100.0]
    assert json.loads(late)["d_o"] == [15.0]
