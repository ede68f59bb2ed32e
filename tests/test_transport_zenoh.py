"""The Zenoh transport over real sessions and real processes on 127.0.0.1, and the session configuration.

Every session listens or connects on explicit loopback endpoints with multicast scouting off; every
test has its own run id; every child process is reaped by ``child_process``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import socket
import struct
import threading
import time

import pytest
import zenoh
from netutil import TEST_LEASE_S, child_process, endpoint, expect_line, free_port, peer_config, unique_run_id

from nsb_swarm.protocol.bridge import InboxClosedError
from nsb_swarm.protocol.config import (
    QOS,
    STREAMS,
    SWARM_SETTINGS,
    ZenohSetupError,
    add_zenoh_arguments,
    parse_override,
    session_endpoints,
    stream_qos,
    zenoh_config,
    zenoh_config_from_args,
)
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.messages import (
    Control,
    Pose,
    SensedState,
    decode,
    decode_scenario,
    encode,
    encode_scenario,
)
from nsb_swarm.protocol.transport import LivelinessEvent, Sample, TransportClosedError
from nsb_swarm.protocol.zenoh_transport import ZenohTransport, open_session

network = pytest.mark.network


def _json(config: zenoh.Config, key: str):
    return json.loads(config.get_json(key))


# --- configuration (no session) -------------------------------------------------------------------


def test_default_config_is_loopback_without_multicast_and_with_a_short_lease():
    config = zenoh_config()
    assert _json(config, "mode") == "peer"
    assert _json(config, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _json(config, "connect/endpoints") == []
    assert _json(config, "scouting/multicast/enabled") is False
    assert _json(config, "transport/link/tx/lease") == 1500


def test_swarm_settings_apply_without_a_file_and_overrides_win(tmp_path):
    """Shared memory off and 16 KB batches by default; a file is taken as it is; --cfg wins."""
    default = zenoh_config(overrides=["transport/link/rx/buffer_size:32768"])
    for key, value in SWARM_SETTINGS.items():
        assert _json(default, key) == (32768 if key == "transport/link/rx/buffer_size" else value)
    path = tmp_path / "z.json5"
    path.write_text('{mode: "peer"}')
    from_file = zenoh_config(config_file=path)
    for key in SWARM_SETTINGS:
        assert from_file.get_json(key) == zenoh.Config().get_json(key)


def test_config_arguments_are_applied():
    config = zenoh_config(
        mode="router",
        connect=["tcp/127.0.0.1:7001"],
        listen=["tcp/127.0.0.1:7002", "tcp/127.0.0.1:7003"],
        overrides=["transport/unicast/max_links:2", ("scouting/gossip/enabled", "false")],
        multicast=True,
        lease_s=0.25,
    )
    assert _json(config, "mode") == "router"
    assert _json(config, "connect/endpoints") == ["tcp/127.0.0.1:7001"]
    assert _json(config, "listen/endpoints") == ["tcp/127.0.0.1:7002", "tcp/127.0.0.1:7003"]
    assert _json(config, "scouting/multicast/enabled") is True
    assert _json(config, "transport/link/tx/lease") == 250
    assert _json(config, "transport/unicast/max_links") == 2
    assert _json(config, "scouting/gossip/enabled") is False


def test_overrides_win_and_values_may_contain_colons():
    config = zenoh_config(
        overrides=['listen/endpoints:["tcp/127.0.0.1:7447"]', "transport/link/tx/lease:3000"]
    )
    assert _json(config, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _json(config, "transport/link/tx/lease") == 3000
    assert parse_override("a/b:c:d") == ("a/b", "c:d")
    for bad in ("no-colon", ":value"):
        with pytest.raises(ValueError, match="KEY:VALUE"):
            parse_override(bad)
    with pytest.raises(ValueError, match="override no/such/key:1: unknown key"):
        zenoh_config(overrides=["no/such/key:1"])


def test_a_config_file_keeps_its_own_listen_endpoints_and_mode(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{mode: "client", listen: {endpoints: ["tcp/127.0.0.1:7999"]}}')
    config = zenoh_config(mode=None, config_file=path)
    assert _json(config, "mode") == "client"
    assert _json(config, "listen/endpoints") == ["tcp/127.0.0.1:7999"]


def test_a_config_file_keeps_its_own_lease_and_scouting_unless_the_flags_are_given(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text("{scouting: {multicast: {enabled: true}}, transport: {link: {tx: {lease: 6000}}}}")
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    from_file = zenoh_config_from_args(parser.parse_args(["--config", str(path)]))
    assert _json(from_file, "scouting/multicast/enabled") is True
    assert _json(from_file, "transport/link/tx/lease") == 6000
    flags = parser.parse_args(["--config", str(path), "--no-multicast-scouting", "--lease", "2"])
    assert _json(zenoh_config_from_args(flags), "scouting/multicast/enabled") is False
    assert _json(zenoh_config_from_args(flags), "transport/link/tx/lease") == 2000
    # Without a file: off and 1.5 s (the defaults of the flags).
    plain = zenoh_config_from_args(parser.parse_args([]))
    assert _json(plain, "scouting/multicast/enabled") is False
    assert _json(plain, "transport/link/tx/lease") == 1500


@pytest.mark.parametrize("kwargs, message", [({"mode": "server"}, "mode"), ({"lease_s": 0.0}, "lease")])
def test_bad_config_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        zenoh_config(**kwargs)


def test_command_line_flags_match_zenohs_examples():
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    defaults = parser.parse_args([])
    assert (defaults.mode, defaults.connect, defaults.listen, defaults.config, defaults.cfg) == (
        None,
        [],
        [],
        None,
        [],
    )
    assert defaults.multicast_scouting is None and defaults.lease is None  # zenoh_config's defaults
    argv = ["-m", "client", "-e", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2", "-l", "tcp/127.0.0.1:3"]
    argv += ["--cfg", "transport/unicast/max_links:3", "--multicast-scouting", "--lease", "0.5"]
    args = parser.parse_args(argv)
    config = zenoh_config_from_args(args)
    assert _json(config, "mode") == "client"
    assert _json(config, "connect/endpoints") == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert _json(config, "listen/endpoints") == ["tcp/127.0.0.1:3"]
    assert _json(config, "transport/unicast/max_links") == 3
    assert _json(config, "scouting/multicast/enabled") is True
    assert _json(config, "transport/link/tx/lease") == 500
    assert parser.parse_args(["--no-multicast-scouting"]).multicast_scouting is False
    with pytest.raises(SystemExit):
        parser.parse_args(["--multicast-scouting", "--no-multicast-scouting"])


def test_qos_table_blocks_in_lockstep_and_drops_stale_poses_in_realtime():
    assert set(QOS) == {"lockstep", "realtime"}
    for mode in QOS:
        assert set(QOS[mode]) == set(STREAMS)
    assert all(qos.congestion == "block" and qos.reliable for qos in QOS["lockstep"].values())
    pose = stream_qos("realtime", "pose")
    assert (pose.congestion, pose.express) == ("drop", True)
    for mode in QOS:
        control, data = stream_qos(mode, "control"), stream_qos(mode, "pose")
        assert control.congestion == "block" and control.priority != data.priority
        assert stream_qos(mode, "scenario") == control
    with pytest.raises(ValueError, match="unknown stream"):
        stream_qos("lockstep", "gossip")
    with pytest.raises(ValueError, match="QoS mode"):
        stream_qos("turbo", "pose")


# --- real sessions ----------------------------------------------------------------------------------


class Swarm:
    """Transports opened for one test, all closed at the end."""

    def __init__(self):
        self.port = free_port()
        self.keys = Keys(unique_run_id())
        self.opened: list[ZenohTransport] = []

    def listener(self, qos_mode: str = "lockstep") -> ZenohTransport:
        return self._open(peer_config(listen_port=self.port), qos_mode)

    def connector(self, qos_mode: str = "lockstep") -> ZenohTransport:
        return self._open(peer_config(connect_ports=[self.port]), qos_mode)

    def _open(self, config: zenoh.Config, qos_mode: str) -> ZenohTransport:
        transport = ZenohTransport(config, qos_mode)
        self.opened.append(transport)
        return transport

    def close(self):
        for transport in self.opened:
            transport.close()


@pytest.fixture
def swarm():
    group = Swarm()
    try:
        yield group
    finally:
        group.close()


async def until_heard(sender, key: str, stream: str, inbox, timeout: float = 10.0) -> list[Sample]:
    """Publish a probe every 50 ms until ``inbox`` hears one (subscriptions take a moment to propagate);
    then let any probe still in flight land and return everything heard."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sender.put(key, b"probe", stream)
        if await inbox.wait(0.05):
            await asyncio.sleep(0.2)
            return inbox.drain()
    raise AssertionError(f"nothing heard on {key} within {timeout} s")


def pose(i: int, tick: int) -> Pose:
    return Pose(robot_id=i, tick=tick, t=tick * 0.05, position=[i / 3, -tick / 7], stamp=time.time())


@network
async def test_pub_sub_across_two_sessions_is_exact_and_ordered(swarm):
    a, b = swarm.listener(), swarm.connector()
    keys = swarm.keys
    inbox = a.subscribe(keys.poses)
    await until_heard(b, keys.pose(9), "pose", inbox)
    sent = [pose(i % 5, i) for i in range(200)]
    for msg in sent:
        b.put(keys.pose(msg.robot_id), encode(msg), "pose")
    received = []
    while len(received) < len(sent) and await inbox.wait(5.0):
        received += inbox.drain()
    assert [s.key for s in received] == [keys.pose(m.robot_id) for m in sent]
    assert [decode(s.payload) for s in received] == sent
    assert [s.payload for s in received] == [encode(m) for m in sent]


@network
async def test_peers_that_connect_to_one_endpoint_form_a_mesh(swarm):
    swarm.listener()
    b, c = swarm.connector(), swarm.connector()
    inbox = b.subscribe(swarm.keys.tick)
    heard = await until_heard(c, swarm.keys.tick, "tick", inbox)
    assert heard[0] == Sample(swarm.keys.tick, b"probe")


@network
@pytest.mark.parametrize(
    "qos_mode, stream, congestion, priority, express",
    [
        ("lockstep", "pose", zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA, False),
        ("lockstep", "control", zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH, False),
        ("realtime", "pose", zenoh.CongestionControl.DROP, zenoh.Priority.DATA, True),
        ("realtime", "control", zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH, False),
    ],
)
def test_publishers_carry_the_streams_qos(swarm, qos_mode, stream, congestion, priority, express):
    seen = []
    with zenoh.open(peer_config(listen_port=swarm.port)) as raw:
        raw.declare_subscriber(swarm.keys.tick, seen.append)
        sender = swarm.connector(qos_mode)
        deadline = time.monotonic() + 10
        while not seen and time.monotonic() < deadline:
            sender.put(swarm.keys.tick, b"x", stream)
            time.sleep(0.05)
        assert seen, "nothing heard"
        sample = seen[0]
        assert (sample.congestion_control, sample.priority, sample.express) == (congestion, priority, express)


@network
async def test_liveliness_tokens_appear_and_disappear(swarm):
    keys = swarm.keys
    world, robot = swarm.listener(), swarm.connector()
    first = robot.declare_token(keys.alive(3))
    watch = None
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not await world.alive_keys(keys.robots_alive, timeout=0.5):
        await asyncio.sleep(0.05)
    assert await world.alive_keys(keys.robots_alive, timeout=1.0) == [keys.alive(3)]
    watch = world.watch_liveliness(keys.robots_alive)
    assert await asyncio.wait_for(watch.get(), 5) == LivelinessEvent(keys.alive(3), True)
    robot.declare_token(keys.alive(4))
    assert await asyncio.wait_for(watch.get(), 5) == LivelinessEvent(keys.alive(4), True)
    first.undeclare()
    assert await asyncio.wait_for(watch.get(), 5) == LivelinessEvent(keys.alive(3), False)
    robot.close()
    assert await asyncio.wait_for(watch.get(), 5) == LivelinessEvent(keys.alive(4), False)
    assert await world.alive_keys(keys.robots_alive, timeout=0.5) == []


@network
async def test_queryable_serves_the_latched_scenario(swarm):
    keys = swarm.keys
    world, robot = swarm.listener(), swarm.connector()
    scenario = {"name": "fig2a", "dt": 0.05, "n": 21, "obstacles": [[100.0, 1 / 3]]}
    world.serve(keys.scenario, lambda: encode_scenario(scenario))
    replies = []
    deadline = time.monotonic() + 10
    while not replies and time.monotonic() < deadline:
        replies = await robot.query(keys.scenario, timeout=1.0)
    assert [r.key for r in replies] == [keys.scenario]
    assert decode_scenario(replies[0].payload) == scenario
    started = time.monotonic()
    assert await robot.query(keys.root + "/nothing-here", timeout=1.0) == []
    assert time.monotonic() - started < 1.0 + 1.0  # the query's own timeout plus the grace


@network
async def test_inbox_wakes_the_loop_once_per_burst_of_network_samples(swarm):
    a, b = swarm.listener(), swarm.connector()
    inbox = a.subscribe(swarm.keys.tick)
    await until_heard(b, swarm.keys.tick, "tick", inbox)
    inbox.drain()
    waiter = asyncio.create_task(inbox.wait(30.0))
    await asyncio.sleep(0)  # armed
    before = inbox.wakeups
    for i in range(2000):
        b.put(swarm.keys.tick, struct.pack("<I", i), "tick")
    deadline = time.monotonic() + 10
    while len(inbox) < 2000 and time.monotonic() < deadline:
        time.sleep(0.001)  # blocks the loop on purpose: the whole burst arrives meanwhile
    assert await asyncio.wait_for(waiter, 5.0) is True
    received = inbox.drain()
    assert [struct.unpack("<I", s.payload)[0] for s in received] == list(range(2000))
    assert inbox.wakeups - before == 1


@network
async def test_close_is_idempotent_and_final(swarm):
    transport = swarm.listener()
    inbox = transport.subscribe(swarm.keys.tick)
    waiter = asyncio.create_task(inbox.get())
    await asyncio.sleep(0)
    transport.close()
    transport.close()
    with pytest.raises(InboxClosedError):
        await asyncio.wait_for(waiter, 5)
    with pytest.raises(TransportClosedError):
        transport.put(swarm.keys.tick, b"x", "tick")
    with pytest.raises(TransportClosedError):
        transport.subscribe(swarm.keys.tick)
    with pytest.raises(TransportClosedError):
        await transport.query(swarm.keys.scenario, timeout=0.1)


@network
def test_opening_fails_fast_with_nothing_to_connect_to():
    with pytest.raises(ValueError, match="QoS mode"):
        ZenohTransport(peer_config(), qos_mode="turbo")
    config = zenoh_config(mode="client", connect=[endpoint(free_port())])
    started = time.monotonic()
    with pytest.raises(ZenohSetupError, match="cannot open the Zenoh session") as caught:
        ZenohTransport(config, client_wait_s=0.5)  # a client keeps trying that long, then gives up
    assert 0.5 <= time.monotonic() - started < 5.0
    assert ".rs:" not in str(caught.value)  # Zenoh's Rust source location is left out
    with socket.socket() as taken:  # a peer that cannot listen does not wait
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        started = time.monotonic()
        with pytest.raises(ZenohSetupError, match="Address already in use"):
            ZenohTransport(zenoh_config(listen=[endpoint(taken.getsockname()[1])]))
        assert time.monotonic() - started < 0.5


@network
def test_a_client_started_before_its_router_connects_once_the_router_is_up():
    port = free_port()
    client = zenoh_config(mode="client", connect=[endpoint(port)])
    router = zenoh_config(mode="router", listen=[endpoint(port)])
    opened: list[ZenohTransport] = []
    waiting = threading.Thread(target=lambda: opened.append(ZenohTransport(client, client_wait_s=20.0)))
    waiting.start()
    time.sleep(1.0)
    assert not opened  # still waiting: nothing listens yet
    with zenoh.open(router):
        waiting.join(timeout=15.0)
        assert opened, "the client did not connect once the router was up"
        opened[0].close()


# --- real processes -------------------------------------------------------------------------------

ROBOT_CHILD = """
import asyncio, sys, time
from nsb_swarm.protocol.config import zenoh_config
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.messages import Control, Pose, SensedState, decode, encode
from nsb_swarm.protocol.zenoh_transport import ZenohTransport

async def main(port, run_id):
    keys = Keys(run_id)
    config = zenoh_config(connect=[f"tcp/127.0.0.1:{port}"], lease_s=1.0)
    with ZenohTransport(config) as transport:
        states = transport.subscribe(keys.state(0))
        control = transport.subscribe(keys.control)
        transport.declare_token(keys.alive(0))
        while not any(decode(s.payload, Control).kind == "stop" for s in control.drain()):
            if await states.wait(0.02):
                for sample in states.drain():
                    state = decode(sample.payload, SensedState)
                    pose = Pose(0, state.tick, state.t, state.position, time.time())
                    transport.put(keys.pose(0), encode(pose), "pose")

asyncio.run(main(int(sys.argv[1]), sys.argv[2]))
"""


async def request(transport, key: str, payload: bytes, stream: str, inbox, timeout: float = 10.0) -> Sample:
    """Send ``payload`` until an answer lands in ``inbox`` (the peer's subscription may be on its way)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        transport.put(key, payload, stream)
        if await inbox.wait(0.1):
            return inbox.drain()[0]
    raise AssertionError(f"no answer to {key} within {timeout} s")


@network
async def test_two_processes_exchange_exact_messages(swarm):
    keys = swarm.keys
    world = swarm.listener()
    alive = world.watch_liveliness(keys.alive(0))
    poses = world.subscribe(keys.pose(0))
    with child_process(ROBOT_CHILD, str(swarm.port), keys.run_id) as child:
        assert await asyncio.wait_for(alive.get(), 15) == LivelinessEvent(keys.alive(0), True)
        state = SensedState(5, 0.1 + 0.2, 0, [1 / 3, -2.5e-308], [[1.0, 2.0]], [0.1], [500.0, 500.0], [1, 2])
        reply = await request(world, keys.state(0), encode(state), "state", poses)
        answer = decode(reply.payload, Pose)
        assert (answer.robot_id, answer.tick) == (0, 5)
        assert struct.pack("<d", answer.t) == struct.pack("<d", state.t)
        assert answer.position.tobytes() == state.position.tobytes()
        world.put(keys.control, encode(Control("stop", "test over", time.time())), "control")
        assert await asyncio.to_thread(child.wait, 10) == 0
        assert await asyncio.wait_for(alive.get(), 5) == LivelinessEvent(keys.alive(0), False)


TOKEN_CHILD = """
import sys, time
from nsb_swarm.protocol.config import zenoh_config
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.zenoh_transport import ZenohTransport

port, run_id, lease = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
keys = Keys(run_id)
with ZenohTransport(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"], lease_s=lease)) as transport:
    transport.subscribe(keys.tick)
    transport.declare_token(keys.alive(5))
    print("ready", flush=True)
    while True:
        time.sleep(1)
"""


async def _token_child_gone_after(swarm, sig: signal.Signals, lease_s: float) -> float:
    """Start a child holding a token with lease ``lease_s``, send it ``sig`` and return how long (s) its
    token took to disappear."""
    keys = swarm.keys
    world = swarm.listener()
    watch = world.watch_liveliness(keys.alive(5))
    with child_process(TOKEN_CHILD, str(swarm.port), keys.run_id, str(lease_s)) as child:
        try:
            await asyncio.to_thread(expect_line, child, "ready", 15)
            assert await asyncio.wait_for(watch.get(), 10) == LivelinessEvent(keys.alive(5), True)
            sent = time.monotonic()
            child.send_signal(sig)
            assert await asyncio.wait_for(watch.get(), 10) == LivelinessEvent(keys.alive(5), False)
            return time.monotonic() - sent
        finally:
            child.send_signal(signal.SIGCONT)  # a stopped child must wake up to be killed and reaped


@network
async def test_a_killed_process_token_disappears_quickly(swarm):
    # A 10 s lease: the token can only vanish this fast because the closed socket is noticed.
    assert await _token_child_gone_after(swarm, signal.SIGKILL, lease_s=10.0) < 2.0


@network
async def test_a_hung_process_token_disappears_after_its_lease(swarm):
    elapsed = await _token_child_gone_after(swarm, signal.SIGSTOP, lease_s=TEST_LEASE_S)
    assert 0.5 * TEST_LEASE_S < elapsed < 3.0 * TEST_LEASE_S


EXITING_CHILD = """
import sys
from nsb_swarm.protocol.config import zenoh_config
from nsb_swarm.protocol.keys import Keys
from nsb_swarm.protocol.zenoh_transport import ZenohTransport

keys = Keys(sys.argv[1])
with ZenohTransport(zenoh_config()) as transport:
    transport.subscribe(keys.poses)
    transport.subscribe_callback(keys.tick, lambda sample: None)
    transport.watch_liveliness(keys.robots_alive)
    transport.serve(keys.scenario, lambda: b"")
    transport.declare_token(keys.world_alive)
    print("ready", flush=True)
    if sys.argv[2] == "raise":
        raise RuntimeError("the node failed")
"""


@network
@pytest.mark.parametrize("ending, returncode", [("return", 0), ("raise", 1)])
def test_a_process_exits_promptly_through_close(ending, returncode):
    with child_process(EXITING_CHILD, unique_run_id(), ending) as child:
        expect_line(child, "ready", 15)
        started = time.monotonic()
        assert child.wait(timeout=5) == returncode
        assert time.monotonic() - started < 3.0


@network
def test_a_client_session_reads_zenohs_per_mode_endpoints_for_its_own_mode(caplog):
    port = free_port()  # nobody listens there
    config = zenoh_config(mode="client", multicast=False)
    config.insert_json5("connect/endpoints", json.dumps({"client": [endpoint(port)]}))
    assert session_endpoints(config, "connect") == [endpoint(port)]
    with caplog.at_level("WARNING", logger="nsb_swarm.protocol"), pytest.raises(ZenohSetupError):
        open_session(config, client_wait_s=0.3)
    assert f"nothing to connect to at {endpoint(port)} yet" in caplog.text
    # A map with nothing for a client: nothing to wait for, it fails at once.
    config.insert_json5("connect/endpoints", json.dumps({"peer": [endpoint(port)]}))
    assert session_endpoints(config, "connect") == []
    caplog.clear()
    started = time.monotonic()
    with pytest.raises(ZenohSetupError):
        open_session(config, client_wait_s=30.0)
    assert time.monotonic() - started < 5.0 and "nothing to connect to" not in caplog.text
