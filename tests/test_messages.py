"""Messages round-trip bit for bit; every class of malformed payload is refused with a clear reason;
the stream counters count what they refuse."""

from __future__ import annotations

import dataclasses
import logging
import math
import re
import struct
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nsb_swarm.protocol.codec import MAX_PAYLOAD_BYTES
from nsb_swarm.protocol.messages import (
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    Command,
    Control,
    Pose,
    ProtocolError,
    SensedState,
    Telemetry,
    Tick,
    decode,
    decode_scenario,
    encode,
    encode_scenario,
    encode_sensed_states,
    pose_fields,
)
from nsb_swarm.protocol.stats import StreamStats

finite = st.floats(allow_nan=False, allow_infinity=False)
index = st.integers(min_value=0, max_value=2**63 - 1)
vec2 = st.lists(finite, min_size=2, max_size=2)
flags = st.lists(st.booleans(), max_size=8)


@st.composite
def sensed_states(draw):
    k = draw(st.integers(0, 6))
    robot_id = draw(index)
    return SensedState(
        tick=draw(index),
        t=draw(finite),
        robot_id=robot_id,
        position=draw(vec2),
        obstacles=draw(st.lists(vec2, min_size=k, max_size=k)),
        d_o=draw(st.lists(finite, min_size=k, max_size=k)),
        goal=draw(vec2),
        neighbours=sorted(draw(st.sets(st.integers(0, 40), max_size=8)) - {robot_id}),
    )


poses = st.builds(Pose, robot_id=index, tick=index, t=finite, position=vec2, stamp=finite)
commands = st.builds(
    Command,
    robot_id=index,
    tick=index,
    velocity=vec2,
    active=flags,
    V=finite,
    independence=finite,
    singular=st.booleans(),
    stalled=st.booleans(),
    neighbours_heard=index,
    max_age=finite,
    saturated=st.booleans(),
    sigma_o=st.one_of(st.none(), finite),
    stamp=finite,
)
ticks = st.builds(Tick, tick=index, t=finite, live=flags, stamp=finite)
controls = st.builds(
    Control, kind=st.sampled_from(["start", "stop", "pause", "resume"]), reason=st.text(), stamp=finite
)
telemetries = st.builds(
    Telemetry, robot_id=index, fields=st.dictionaries(st.text(min_size=1), finite, max_size=5)
)
messages = st.one_of(sensed_states(), poses, commands, ticks, controls, telemetries)


def bits(value):
    """A value's exact representation: float64 bit patterns for floats and float arrays."""
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, float):
        return struct.pack("<d", value)
    if isinstance(value, dict):
        return {key: bits(item) for key, item in value.items()}
    return (type(value), value)


def assert_bit_identical(a, b):
    assert type(a) is type(b)
    for spec in dataclasses.fields(a):
        assert bits(getattr(a, spec.name)) == bits(getattr(b, spec.name)), spec.name


@given(messages)
def test_every_message_round_trips_bit_for_bit(msg):
    back = decode(encode(msg))
    assert back == msg
    assert_bit_identical(back, msg)


@given(messages)
def test_wire_map_is_the_envelope_plus_exactly_the_fields(msg):
    data = msgpack.unpackb(encode(msg))
    assert data["v"] == PROTOCOL_VERSION
    assert data["type"] == msg.TYPE
    assert set(data) == {"v", "type"} | {f.name for f in dataclasses.fields(msg)}


def test_floats_travel_as_float64_even_when_integral_or_negative_zero():
    msg = Pose(robot_id=1, tick=2, t=3, position=[-0.0, 5e-324], stamp=1.0)
    payload = encode(msg)
    assert payload.count(b"\xcb") == 4  # msgpack float 64 marker: t, both coordinates, stamp
    back = decode(payload)
    assert back.t == 3.0 and isinstance(back.t, float)
    assert struct.pack("<d", back.position[0]) == struct.pack("<d", -0.0)
    assert back.position[1] == 5e-324


def test_arrays_are_read_only_float64_copies():
    source = np.array([1.0, 2.0])
    msg = Pose(robot_id=0, tick=0, t=0.0, position=source, stamp=0.0)
    source[0] = 99.0
    assert msg.position.tolist() == [1.0, 2.0]
    assert msg.position.dtype == np.float64
    with pytest.raises(ValueError):
        msg.position[0] = 5.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.tick = 3


def test_empty_obstacle_list_keeps_its_shape():
    msg = decode(encode(SensedState(0, 0.0, 0, [0, 0], [], [], [1, 1], [])))
    assert msg.obstacles.shape == (0, 2)
    assert msg.d_o.shape == (0,)


def test_equality_sees_one_changed_coordinate():
    a = Pose(robot_id=0, tick=0, t=0.0, position=[1.0, 2.0], stamp=0.0)
    assert a == Pose(robot_id=0, tick=0, t=0.0, position=[1.0, 2.0], stamp=0.0)
    assert a != Pose(robot_id=0, tick=0, t=0.0, position=[1.0, 2.0000000000000004], stamp=0.0)
    assert a != Tick(tick=0, t=0.0, live=[], stamp=0.0)


def _pose_map(**changes):
    data = {"v": 1, "type": "pose", "robot_id": 1, "tick": 2, "t": 0.1, "position": [1.0, 2.0], "stamp": 5.0}
    data.update(changes)
    return {key: value for key, value in data.items() if value is not _DELETE}


def _state_map(**changes):
    data = {
        "v": 1,
        "type": "sensed_state",
        "tick": 0,
        "t": 0.0,
        "robot_id": 0,
        "position": [0.0, 0.0],
        "obstacles": [[1.0, 1.0]],
        "d_o": [2.0],
        "goal": [5.0, 5.0],
        "neighbours": [1, 2],
    }
    data.update(changes)
    return data


_DELETE = object()
_GOOD_COMMAND = msgpack.unpackb(
    encode(Command(0, 0, [0.0, 0.0], [True], 0.0, 1.0, False, False, 0, 0.0, False, None, 0.0)), raw=False
)
_GOOD_POSE = msgpack.packb(_pose_map())


@pytest.mark.parametrize(
    "payload, kind, reason",
    [
        (b"\xc1", "encoding", "not valid msgpack"),
        (_GOOD_POSE[:-3], "encoding", "not valid msgpack"),
        (_GOOD_POSE + b"\x00", "encoding", "not valid msgpack"),
        (b"", "encoding", "not valid msgpack"),
        (msgpack.packb({1: 2}), "encoding", "not valid msgpack"),
        (msgpack.packb([1, 2]), "envelope", "is a msgpack list, not a map"),
        (msgpack.packb(_pose_map(v=_DELETE)), "envelope", "missing protocol version field 'v'"),
        (msgpack.packb(_pose_map(v=2)), "version", "protocol version 2, this receiver speaks 1"),
        (msgpack.packb(_pose_map(v=1.0)), "version", "protocol version 1.0"),
        (msgpack.packb(_pose_map(v=True)), "version", "protocol version True"),
        (msgpack.packb(_pose_map(v="1")), "version", "protocol version '1'"),
        (msgpack.packb(_pose_map(type=_DELETE)), "envelope", "missing or non-string message 'type'"),
        (msgpack.packb(_pose_map(type=3)), "envelope", "missing or non-string message 'type'"),
        # The envelope is checked whole before the version (PROTOCOL.md section 4's order).
        (msgpack.packb(_pose_map(v=2, type=_DELETE)), "envelope", "missing or non-string message 'type'"),
        (msgpack.packb(_pose_map(v=2, type=5)), "envelope", "missing or non-string message 'type'"),
        (msgpack.packb(_pose_map(type="teleport")), "type", "unknown message type 'teleport'"),
        (msgpack.packb(_pose_map(position=_DELETE)), "fields", "pose: missing field(s) position"),
        (msgpack.packb(_pose_map(colour="red")), "fields", "pose: unknown field(s) 'colour'"),
        (msgpack.packb(_pose_map(tick="3")), "value", "field 'tick': expected an integer, got str"),
        (msgpack.packb(_pose_map(tick=3.0)), "value", "field 'tick': expected an integer, got float"),
        (msgpack.packb(_pose_map(tick=True)), "value", "field 'tick': expected an integer, got bool"),
        (msgpack.packb(_pose_map(tick=-1)), "value", "field 'tick': -1 is outside [0, 2**63)"),
        (msgpack.packb(_pose_map(tick=2**63)), "value", "field 'tick': 9223372036854775808 is outside"),
        (
            msgpack.packb(_pose_map(robot_id=None)),
            "value",
            "field 'robot_id': expected an integer, got NoneType",
        ),
        (msgpack.packb(_pose_map(t="0.1")), "value", "field 't': expected a number, got str"),
        (msgpack.packb(_pose_map(t=False)), "value", "field 't': expected a number, got bool"),
        (msgpack.packb(_pose_map(t=float("nan"))), "value", "field 't': nan is not finite"),
        (msgpack.packb(_pose_map(stamp=float("-inf"))), "value", "field 'stamp': -inf is not finite"),
        (msgpack.packb(_pose_map(t=msgpack.ExtType(5, b"x"))), "value", "expected a number, got ExtType"),
        (
            msgpack.packb(_pose_map(position=[1.0, float("inf")])),
            "value",
            "'position': contains a non-finite",
        ),
        (
            msgpack.packb(_pose_map(position=[1.0, 2.0, 3.0])),
            "value",
            "'position': expected shape (2,), got length 3",
        ),
        (msgpack.packb(_pose_map(position=[1.0])), "value", "'position': expected shape (2,), got length 1"),
        (
            msgpack.packb(_pose_map(position=1.0)),
            "value",
            "'position': expected an array of shape (2,), got float",
        ),
        (msgpack.packb(_pose_map(position=[1.0, "2"])), "value", "'position': expected numbers, got str"),
        (
            msgpack.packb(_pose_map(position=[1.0, None])),
            "value",
            "'position': expected numbers, got NoneType",
        ),
        (
            msgpack.packb(_pose_map(position=[[1.0], [2.0]])),
            "value",
            "'position': expected numbers, got list",
        ),
        (
            msgpack.packb(_state_map(obstacles=[1.0, 2.0])),
            "value",
            "'obstacles': expected an array of shape (n, 2)",
        ),
        (
            msgpack.packb(_state_map(obstacles=[[1.0, 2.0, 3.0]])),
            "value",
            "'obstacles': expected shape (n, 2)",
        ),
        (
            msgpack.packb(_state_map(d_o=[1.0, 2.0])),
            "value",
            "'obstacles' and 'd_o' disagree: 1 obstacles, 2",
        ),
        (
            msgpack.packb(_state_map(neighbours=[2**64 - 1])),  # msgpack's largest integer
            "value",
            "'neighbours': integers must be in [0, 2**63)",
        ),
        (
            msgpack.packb(_state_map(neighbours=[-1, 2])),
            "value",
            "'neighbours': integers must be in [0, 2**63)",
        ),
        *(
            (msgpack.packb(_state_map(neighbours=ids)), "value", "'neighbours' must be ascending ids other")
            for ids in ([0, 1], [1, 0], [2, 1], [1, 1], [1, 2, 2], [3, 2, 5])  # own id 0, not ascending
        ),
        (
            msgpack.packb(_state_map(obstacles=[[1.0, float("nan")]])),
            "value",
            "'obstacles': contains a non-finite",
        ),
        (msgpack.packb({**_GOOD_COMMAND, "active": [1, 0]}), "value", "'active': expected booleans, got int"),
        (msgpack.packb({**_GOOD_COMMAND, "singular": 0}), "value", "'singular': expected a boolean, got int"),
        (
            msgpack.packb({"v": 1, "type": "control", "kind": "explode", "reason": "", "stamp": 0.0}),
            "value",
            "field 'kind': 'explode' is not one of start, stop, pause, resume",
        ),
        (
            msgpack.packb({"v": 1, "type": "control", "kind": "stop", "reason": b"bytes", "stamp": 0.0}),
            "value",
            "field 'reason': expected a string, got bytes",
        ),
        (
            msgpack.packb({"v": 1, "type": "telemetry", "robot_id": 0, "fields": {"cpu_s": "high"}}),
            "value",
            "field 'fields.cpu_s': expected a number, got str",
        ),
        (
            msgpack.packb({"v": 1, "type": "telemetry", "robot_id": 0, "fields": {"": 1.0}}),
            "value",
            "field 'fields': keys must be non-empty strings",
        ),
        (
            msgpack.packb({"v": 1, "type": "telemetry", "robot_id": 0, "fields": [1.0]}),
            "value",
            "field 'fields': expected a map, got list",
        ),
    ],
)
def test_every_decode_error_class_raises_with_a_clear_reason(payload, kind, reason):
    with pytest.raises(ProtocolError) as caught:
        decode(payload)
    assert caught.value.kind == kind
    assert reason in caught.value.reason
    assert str(caught.value) == caught.value.reason


def _with_repeated(fields: dict, key: str, value) -> bytes:
    """A msgpack map of ``fields`` and then ``key`` once more, with ``value`` (bytes: already encoded)."""
    pairs = [*fields.items(), (key, value)]
    body = b"".join(msgpack.packb(k) + (v if isinstance(v, bytes) else msgpack.packb(v)) for k, v in pairs)
    return bytes([0x80 | len(pairs)]) + body


@pytest.mark.parametrize(
    "payload",
    [
        _with_repeated(_pose_map(), "tick", 7),
        _with_repeated(_pose_map(v=2), "v", 1),
        _with_repeated(
            {"v": 1, "type": "telemetry", "robot_id": 0}, "fields", _with_repeated({"a": 1.0}, "a", 2.0)
        ),
    ],
    ids=["pose-tick", "version", "nested"],
)
def test_a_map_that_repeats_a_key_is_refused_by_every_reader(payload):
    """msgpack lets a map repeat a key; one reader keeps the last value, another the first: the same bytes
    are two messages. Refused (class encoding), by the full decode and by the poses' fast reader."""
    with pytest.raises(ProtocolError, match="a map repeats the key") as caught:
        decode(payload)
    assert caught.value.kind == "encoding"
    assert pose_fields(payload, 4, 0) is None


def test_a_payload_over_the_size_limit_is_refused_before_it_is_read():
    """A 50 MB array of floats took a receiver 1 GB to decode; payloads over 1 MiB are refused unread."""
    big = msgpack.packb(_pose_map(position=[1.0] * (MAX_PAYLOAD_BYTES // 9 + 1)))
    assert len(big) > MAX_PAYLOAD_BYTES
    with pytest.raises(ProtocolError, match=r"over the limit of 1048576") as caught:
        decode(big)
    assert caught.value.kind == "encoding"
    assert pose_fields(big, 4, 0) is None


def test_an_unexpected_type_is_refused_naming_what_was_expected():
    with pytest.raises(ProtocolError, match=r"unexpected message type 'pose' \(expected command\)") as caught:
        decode(_GOOD_POSE, expected=Command)
    assert caught.value.kind == "type"
    with pytest.raises(ProtocolError, match=r"\(expected command or tick\)"):
        decode(_GOOD_POSE, expected=(Command, Tick))
    assert isinstance(decode(_GOOD_POSE, expected=(Command, Pose)), Pose)


@pytest.mark.parametrize(
    "msg",
    [
        Pose(robot_id=3, tick=0, t=0.0, position=[0, 0], stamp=0.0),
        Command(3, 0, [0, 0], [], 0.0, 0.0, False, False, 0, 0.0, False, -1.5, 0.0),
        SensedState(0, 0.0, 3, [0, 0], [], [], [0, 0], [0, 1]),
        Telemetry(3, {}),
    ],
)
def test_robot_ids_outside_the_swarm_are_refused(msg):
    assert decode(encode(msg), n_robots=4) == msg
    with pytest.raises(ProtocolError, match=f"{msg.TYPE}: unknown robot id 3 \\(swarm of 3\\)") as caught:
        decode(encode(msg), n_robots=3)
    assert caught.value.kind == "robot_id"


def test_a_robot_cannot_speak_for_another():
    payload = encode(Pose(robot_id=2, tick=0, t=0.0, position=[0, 0], stamp=0.0))
    assert decode(payload, Pose, robot_id=2).robot_id == 2
    with pytest.raises(ProtocolError, match="pose: robot id 2 sent on the key of robot 1") as caught:
        decode(payload, Pose, robot_id=1)
    assert caught.value.kind == "robot_id"
    assert decode(encode(Control("stop", "", 0.0)), robot_id=1).kind == "stop"  # no robot id to check


def test_tick_live_mask_must_cover_the_swarm():
    payload = encode(Tick(tick=1, t=0.05, live=[True, False, True], stamp=0.0))
    assert decode(payload, n_robots=3).live.tolist() == [True, False, True]
    with pytest.raises(ProtocolError, match="'live' has 3 entries for a swarm of 4"):
        decode(payload, n_robots=4)


def test_integers_are_accepted_for_float_fields_as_other_encoders_write_them():
    msg = decode(msgpack.packb(_pose_map(t=0, position=[1, -2], stamp=1700000000)))
    assert msg.t == 0.0 and isinstance(msg.t, float)
    assert msg.position.dtype == np.float64 and msg.position.tolist() == [1.0, -2.0]


def test_local_construction_is_validated_like_decoding():
    with pytest.raises(ProtocolError, match="'position': expected shape"):
        Pose(robot_id=0, tick=0, t=0.0, position=np.zeros(3), stamp=0.0)
    with pytest.raises(ProtocolError, match="expected an array of numbers, got dtype <U1"):
        Pose(robot_id=0, tick=0, t=0.0, position=np.array(["a", "b"]), stamp=0.0)
    with pytest.raises(ProtocolError, match="'tick': -1 is outside"):
        Tick(tick=-1, t=0.0, live=[], stamp=0.0)
    with pytest.raises(ProtocolError, match="'stamp': nan is not finite"):
        Control(kind="stop", reason="", stamp=float("nan"))
    assert Pose(robot_id=np.int64(2), tick=0, t=np.float32(0.5), position=[0, 0], stamp=0.0).robot_id == 2


def test_scenario_round_trips_with_numpy_values_as_lists():
    scenario = {
        "name": "fig2a",
        "dt": 0.05,
        "arena": (500.0, 500.0),
        "obstacles": np.array([[100.0, 200.0], [300.0, 0.1]]),
        "n": np.int64(21),
        "gains": {"lambda_o": -1.5, "lambda_g": 0.05},
        "v_max": None,
    }
    back = decode_scenario(encode_scenario(scenario))
    assert back == {
        "name": "fig2a",
        "dt": 0.05,
        "arena": [500.0, 500.0],
        "obstacles": [[100.0, 200.0], [300.0, 0.1]],
        "n": 21,
        "gains": {"lambda_o": -1.5, "lambda_g": 0.05},
        "v_max": None,
    }


@pytest.mark.parametrize(
    "data, reason",
    [
        ({"v": 2, "type": "scenario", "scenario": {}}, "protocol version 2"),
        ({"type": "scenario", "scenario": {}}, "missing protocol version"),
        ({"v": 1, "type": "pose", "scenario": {}}, "unexpected message type 'pose' (expected scenario)"),
        ({"v": 1, "type": "scenario"}, "scenario: missing field(s) scenario"),
        ({"v": 1, "type": "scenario", "scenario": {}, "x": 1}, "scenario: unknown field(s) 'x'"),
        ({"v": 1, "type": "scenario", "scenario": [1]}, "scenario: expected a map, got list"),
    ],
)
def test_scenario_payload_errors(data, reason):
    with pytest.raises(ProtocolError) as caught:
        decode_scenario(msgpack.packb(data))
    assert reason in caught.value.reason


def test_scenario_must_be_a_mapping():
    with pytest.raises(TypeError, match="a scenario is a mapping"):
        encode_scenario([("dt", 0.05)])


def test_protocol_document_lists_every_message_and_field():
    text = (Path(__file__).resolve().parents[1] / "PROTOCOL.md").read_text()
    for tag, cls in MESSAGE_TYPES.items():
        section = re.search(rf"^### `{tag}`.*?(?=^### |\Z)", text, re.S | re.M)
        assert section is not None, f"PROTOCOL.md has no section for {tag}"
        for spec in dataclasses.fields(cls):
            assert f"| `{spec.name}` |" in section.group(0), f"{tag}.{spec.name} is not documented"


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_stats_count_received_and_invalid_and_rate_limit_warnings(caplog):
    clock = FakeClock()
    stats = StreamStats("pose", warn_interval_s=5.0, logger=logging.getLogger("test.stats"), clock=clock)
    good = encode(Pose(robot_id=1, tick=0, t=0.0, position=[0, 0], stamp=0.0))
    with caplog.at_level(logging.WARNING, logger="test.stats"):
        assert stats.decode_or_count(good, expected=Pose) == decode(good)
        assert stats.decode_or_count(b"\xc1", key="nsb/r/robot/1/pose") is None
        clock.now = 1.0
        assert stats.decode_or_count(msgpack.packb(_pose_map(v=9))) is None
        assert stats.decode_or_count(good, expected=Command) is None
        assert stats.decode_or_count(good, n_robots=1) is None
        clock.now = 6.0
        assert stats.decode_or_count(msgpack.packb(_pose_map(t=None))) is None
    assert stats.invalid_by_kind == {"encoding": 1, "version": 1, "type": 1, "robot_id": 1, "value": 1}
    by_class = {f"invalid.{kind}": 1 for kind in ("encoding", "robot_id", "type", "value", "version")}
    assert stats.as_dict() == {"sent": 0, "received": 1, "invalid": 5, "dropped": 0, **by_class}
    lines = [record.getMessage() for record in caplog.records]
    assert lines == [
        "pose: dropped invalid message on nsb/r/robot/1/pose: payload is not valid msgpack (FormatError)",
        "pose: dropped invalid message: field 't': expected a number, got NoneType "
        "(3 more invalid since the last warning)",
    ]


@st.composite
def swarm_ticks(draw):
    n, k = draw(st.integers(1, 8)), draw(st.integers(0, 5))
    positions = np.array(draw(st.lists(vec2, min_size=n, max_size=n)))
    obstacles = np.array(draw(st.lists(vec2, min_size=k, max_size=k))).reshape(k, 2)
    d_o = np.array(draw(st.lists(finite, min_size=k, max_size=k)))
    sensed = np.array(draw(st.lists(st.booleans(), min_size=n * k, max_size=n * k)), bool).reshape(n, k)
    neighbours = np.array(draw(st.lists(st.booleans(), min_size=n * n, max_size=n * n))).reshape(n, n)
    np.fill_diagonal(neighbours, False)
    robots = np.array(sorted(draw(st.sets(st.integers(0, n - 1)))), dtype=np.int64)
    goal = np.array(draw(vec2))
    return draw(index), draw(finite), robots, positions, obstacles, d_o, sensed, goal, neighbours


@given(swarm_ticks())
def test_a_swarm_of_states_encodes_to_the_bytes_of_each_state_alone(tick_inputs):
    tick, t, robots, positions, obstacles, d_o, sensed, goal, neighbours = tick_inputs
    states = encode_sensed_states(*tick_inputs)
    assert list(states) == robots.tolist()
    for i in robots.tolist():
        alone = SensedState(
            tick,
            t,
            i,
            positions[i],
            obstacles[sensed[i]],
            d_o[sensed[i]],
            goal,
            np.flatnonzero(neighbours[i]),
        )
        assert states[i] == encode(alone)


def test_a_swarm_of_states_is_refused_where_one_state_would_be():
    n = 3
    good = dict(
        tick=1,
        t=0.1,
        robots=np.arange(n),
        positions=np.zeros((n, 2)),
        obstacles=np.ones((1, 2)),
        d_o=np.ones(1),
        sensed=np.ones((n, 1), bool),
        goal=np.zeros(2),
        neighbours=~np.eye(n, dtype=bool),
    )
    encode_sensed_states(**good)
    bad = {
        "positions": np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, 0.0]]),
        "d_o": np.ones(2),
        "neighbours": np.ones((n, n), bool),
        "tick": -1,
        "goal": np.array([0.0, np.inf]),
    }
    for name, value in bad.items():
        with pytest.raises(ProtocolError):
            encode_sensed_states(**{**good, name: value})


# --- the short path of pose decoding ---------------------------------------------------------------------

_EDGES = [-1, 0, 1, 5, 6, 2**63 - 1, 2**63, 2**64 - 1, True, False, None, 1.0, -0.0, 5e-324, 1e308]
_EDGES += [math.nan, math.inf, -math.inf, 1e9, -1e9, "1", "pose", [], [1.0], [1.0, 2.0], {}]
_ODD = st.one_of(
    st.sampled_from(_EDGES),
    st.floats(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.text(max_size=3),
)
_ODD_POSITIONS = st.one_of(
    st.lists(st.one_of(st.sampled_from(_EDGES), st.floats()), max_size=3),
    st.lists(st.lists(st.floats(), max_size=2), max_size=2),
    _ODD,
)


@st.composite
def _pose_maps(draw) -> dict:
    """Pose maps as any sender might write them: each field kept well-formed, dropped or given an odd
    value (edge numbers, other msgpack types), and sometimes a field too many."""
    well_formed = {
        "v": PROTOCOL_VERSION,
        "type": "pose",
        "robot_id": draw(st.integers(0, 5)),
        "tick": draw(st.sampled_from([0, 7, 2**63 - 1])),
        "t": draw(finite),
        "position": draw(vec2),
        "stamp": draw(finite),
    }
    data = {}
    for name, value in well_formed.items():
        change = draw(st.sampled_from(["keep"] * 4 + ["drop", "odd"]))
        if change == "keep":
            data[name] = value
        elif change == "odd":
            data[name] = draw(_ODD_POSITIONS if name == "position" else _ODD)
    if draw(st.booleans()) and draw(st.booleans()):
        data["extra"] = 1
    return data


def _outcome(decoder, payload: bytes):
    """What ``decoder`` makes of ``payload``: the message's canonical bytes and array flags, or the
    error's reason and kind."""
    try:
        msg = decoder(payload)
    except ProtocolError as error:
        return ("refused", error.reason, error.kind)
    return ("accepted", encode(msg), msg.position.dtype, msg.position.flags.writeable)


def _same_decision(data: dict, n_robots: int, robot_id: int) -> None:
    payload = msgpack.packb(data, use_bin_type=True)
    full = _outcome(lambda p: decode(p, Pose, n_robots, robot_id), payload)
    fields = pose_fields(payload, n_robots, robot_id)
    if fields is not None:  # only for a pose the full path accepts, and then its very values
        tick, t, x, y, stamp = fields
        read = Pose(robot_id=robot_id, tick=tick, t=t, position=np.array([x, y]), stamp=stamp)
        assert full[0] == "accepted" and encode(read) == full[1]


_WELL_FORMED_POSE = {"v": PROTOCOL_VERSION, "type": "pose", "robot_id": 2, "tick": 7, "t": 0.7}
_WELL_FORMED_POSE |= {"position": [1.5, -0.0], "stamp": 1.7e9}


@pytest.mark.parametrize("field", [*_WELL_FORMED_POSE, "extra"])
def test_the_short_pose_path_decides_as_the_full_path_does_for_each_odd_field(field):
    """``pose_fields`` is the robots' short path for well-formed poses: with any one field dropped or odd
    (every edge value, in the position too), it reads only poses ``decode`` accepts, and then exactly
    decode's values (bit for bit), whatever the swarm size and the key's robot id; the rest it leaves
    to ``decode``."""
    spoiled = [{k: v for k, v in _WELL_FORMED_POSE.items() if k != field}]
    for value in _EDGES:
        spoiled.append({**_WELL_FORMED_POSE, field: value})
        if field == "position":
            spoiled += [
                {**_WELL_FORMED_POSE, field: [value, 2.0]},
                {**_WELL_FORMED_POSE, field: [1.0, value]},
            ]
    for data in spoiled:
        rid = data.get("robot_id")
        for robot_id in {-1, 2, rid if type(rid) is int else 0}:
            for n_robots in (1, 3, 2**63):
                _same_decision(data, n_robots, robot_id)


@settings(max_examples=500)
@given(data=_pose_maps(), n_robots=st.integers(1, 6), robot_id=st.integers(-1, 6))
def test_the_short_pose_path_decides_as_the_full_path_does(data, n_robots, robot_id):
    """The same for maps with several fields odd at once."""
    _same_decision(data, n_robots, robot_id)


def test_the_short_pose_path_takes_well_formed_poses():
    """The short path is the one taken for a pose as encode writes it (else it would save nothing)."""
    pose = Pose(robot_id=2, tick=7, t=0.7, position=np.array([1.5, -0.0]), stamp=1.7e9)
    assert pose_fields(encode(pose), 3, 2) == (7, 0.7, 1.5, -0.0, 1.7e9)
    assert pose_fields(b"\xc1", 3, 2) is None  # not msgpack: the full path says so
