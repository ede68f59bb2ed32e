"""The protocol's messages: frozen dataclasses, validated on construction, and their msgpack codec.

Every message is a msgpack map ``{"v": PROTOCOL_VERSION, "type": TYPE, <field>: <value>, ...}`` with
exactly the fields of its dataclass (PROTOCOL.md is the normative description). Vectors are read-only
numpy arrays (float64 or bool). Constructing a message checks every field the same way ``decode``
does, so an invalid message can neither be received nor sent.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from nsb_swarm.protocol.codec import (
    _INT_LIMIT,
    MAX_SCENARIO_BYTES,
    Array,
    FieldKind,
    Flag,
    Integer,
    ProtocolError,
    Real,
    RealMap,
    Text,
    pack,
    peek_map,
    unpack_map,
)
from nsb_swarm.protocol.keys import PROTOCOL_VERSION

__all__ = [
    "POSITION_BOUND_M",
    "PROTOCOL_VERSION",
    "RANGE_CHECK",
    "Command",
    "Control",
    "CONTROL_KINDS",
    "Message",
    "MESSAGE_TYPES",
    "Pose",
    "ProtocolError",
    "SensedState",
    "Telemetry",
    "Tick",
    "decode",
    "decode_scenario",
    "encode",
    "encode_scenario",
    "encode_sensed_states",
    "plausible",
    "plausible_surroundings",
    "plausible_xy",
    "pose_fields",
    "PoseFields",
]

CONTROL_KINDS = ("start", "stop", "pause", "resume")
"""The values of ``Control.kind``."""

_ENVELOPE = ("v", "type")
_SCENARIO_TYPE = "scenario"


@functools.cache
def _kinds(cls: type[Message]) -> tuple[tuple[str, FieldKind], ...]:
    """Each field's name and kind, in declaration order."""
    return tuple((spec.name, spec.metadata["kind"]) for spec in dataclasses.fields(cls))


@functools.cache
def _names(cls: type[Message]) -> tuple[str, ...]:
    """Each field's name, in declaration order."""
    return tuple(name for name, _ in _kinds(cls))


@functools.cache
def _wire_keys(cls: type[Message]) -> frozenset[str]:
    """The keys of a well-formed message of ``cls`` on the wire: the envelope and every field."""
    return frozenset((*_ENVELOPE, *_names(cls)))


def _wire(kind: FieldKind, doc: str) -> Any:
    """A dataclass field checked by ``kind``; ``doc`` states its meaning and unit."""
    return field(metadata={"kind": kind, "doc": doc})


def _robot_id() -> Any:
    return _wire(Integer(), "robot id, 0 <= id < N")


def _tick() -> Any:
    return _wire(Integer(), "tick index k, counted from 0")


def _stamp() -> Any:
    return _wire(Real(), "sender's wall clock when sent, seconds since the Unix epoch")


class Message:
    """Base of every message: validation on construction, equality of values (arrays element-wise).

    Subclasses are frozen dataclasses with ``eq=False`` whose fields are declared with a ``FieldKind``;
    ``TYPE`` is the message's tag on the wire.
    """

    TYPE: ClassVar[str]

    def __post_init__(self) -> None:
        self._validate(self.__dict__)

    @classmethod
    def _from_fields(cls, values: Mapping[str, Any]) -> Message:
        """The message of ``values`` (a map holding every field), validated as the constructor does,
        without first storing the raw values as the dataclass constructor would."""
        msg = object.__new__(cls)
        msg._validate(values)
        return msg

    def _validate(self, values: Mapping[str, Any]) -> None:
        fields = self.__dict__  # frozen: the fields are set here, once, and never again
        for name, kind in _kinds(type(self)):
            fields[name] = kind.coerce(name, values[name])
        self._check()

    def _check(self) -> None:
        """Checks across fields; the default has none."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_same(getattr(self, name), getattr(other, name)) for name, _ in _kinds(type(self)))

    __hash__ = None  # equality compares array contents, which do not hash


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))
    return a == b


_NEIGHBOURS_RULE = "field 'neighbours' must be ascending ids other than the robot's own"


@dataclass(frozen=True, eq=False)
class SensedState(Message):
    """World -> robot i, once per tick: what robot i senses at tick k.

    Attributes:
        tick: tick index k.
        t: simulated time of tick k, seconds.
        robot_id: the robot this state is for.
        position: the robot's true position p_i, metres, shape (2,).
        obstacles: centres p_o of the K obstacles within sensing range, metres, shape (K, 2).
        d_o: safety distance of each of those obstacles, measured from its centre, metres, shape (K,).
        goal: the goal point p_g, metres, shape (2,).
        neighbours: ids of the robots whose tick-k poses this robot is to use: every other live robot
            that can interact with it this tick (all of them unless the interactions have compact
            support), ascending, shape (M,).
    """

    TYPE: ClassVar[str] = "sensed_state"
    tick: int = _tick()
    t: float = _wire(Real(), "simulated time of tick k, seconds")
    robot_id: int = _robot_id()
    position: np.ndarray = _wire(Array((2,)), "true position p_i, metres")
    obstacles: np.ndarray = _wire(Array((None, 2)), "obstacle centres within sensing range, metres")
    d_o: np.ndarray = _wire(Array((None,)), "safety distance of each obstacle from its centre, metres")
    goal: np.ndarray = _wire(Array((2,)), "goal point p_g, metres")
    neighbours: np.ndarray = _wire(Array((None,), np.int64), "ids of the neighbours to hear this tick")

    def _check(self) -> None:
        ids = self.neighbours.tolist()
        if self.robot_id in ids or ids != sorted(set(ids)):  # strictly ascending, own id absent
            raise ProtocolError(_NEIGHBOURS_RULE)
        self._check_sizes(self.obstacles, self.d_o)

    @staticmethod
    def _check_sizes(obstacles: np.ndarray, d_o: np.ndarray) -> None:
        if obstacles.shape[0] != d_o.shape[0]:
            raise ProtocolError(
                f"fields 'obstacles' and 'd_o' disagree: {obstacles.shape[0]} obstacles, "
                f"{d_o.shape[0]} safety distances"
            )


@dataclass(frozen=True, eq=False)
class Pose(Message):
    """Robot i -> swarm: its position at tick k.

    Attributes:
        robot_id: the sender.
        tick: the tick the position belongs to (realtime mode: the last state received).
        t: simulated time of that tick, seconds.
        position: p_i, metres, shape (2,).
        stamp: sender's wall clock when sent, seconds since the Unix epoch.
    """

    TYPE: ClassVar[str] = "pose"
    robot_id: int = _robot_id()
    tick: int = _tick()
    t: float = _wire(Real(), "simulated time of the tick, seconds")
    position: np.ndarray = _wire(Array((2,)), "position p_i, metres")
    stamp: float = _stamp()


@dataclass(frozen=True, eq=False)
class Command(Message):
    """Robot i -> world: its velocity for tick k and what the controller saw computing it.

    Attributes:
        robot_id: the sender.
        tick: the tick this command answers.
        velocity: u_i (eq. 18), metres per second, shape (2,).
        active: which of the robot's T stack tasks were active, highest priority first, shape (T,).
        V: 1/2 (sigma~_o^2 + sigma~_g^2), the cascade's Lyapunov value, square metres.
        independence: independence margin J_g N_o J_g^T (sin^2 of the obstacle/goal angle), no unit.
        singular: whether the obstacle and goal tasks were (nearly) dependent.
        stalled: whether the robot is stopped short of the goal.
        neighbours_heard: how many neighbour poses the command used.
        max_age: age of the oldest neighbour pose used: ticks (lockstep) or seconds (realtime); 0 when
            none was used.
        saturated: whether the speed limit v_max scaled the command.
        sigma_o: sigma_o - d_o of the nearest sensed obstacle, metres; absent (nil) when none is sensed.
        stamp: sender's wall clock when sent, seconds since the Unix epoch.
    """

    TYPE: ClassVar[str] = "command"
    robot_id: int = _robot_id()
    tick: int = _tick()
    velocity: np.ndarray = _wire(Array((2,)), "velocity u_i, metres per second")
    active: np.ndarray = _wire(Array((None,), np.bool_), "active flag of each stack task, highest first")
    V: float = _wire(Real(), "Lyapunov value 1/2 (sigma~_o^2 + sigma~_g^2), square metres")
    independence: float = _wire(Real(), "independence margin J_g N_o J_g^T, no unit")
    singular: bool = _wire(Flag(), "obstacle and goal tasks (nearly) dependent")
    stalled: bool = _wire(Flag(), "stopped short of the goal")
    neighbours_heard: int = _wire(Integer(), "number of neighbour poses used")
    max_age: float = _wire(Real(), "age of the oldest neighbour pose used: ticks (lockstep) or seconds")
    saturated: bool = _wire(Flag(), "the speed limit scaled the command")
    sigma_o: float | None = _wire(Real(optional=True), "nearest obstacle's sigma_o - d_o, metres, or nil")
    stamp: float = _stamp()


@dataclass(frozen=True, eq=False)
class Tick(Message):
    """World -> all: tick k has started; which robots are members.

    Attributes:
        tick: tick index k.
        t: simulated time of tick k, seconds.
        live: membership mask over robot ids 0..N-1, shape (N,).
        stamp: sender's wall clock when sent, seconds since the Unix epoch.
    """

    TYPE: ClassVar[str] = "tick"
    tick: int = _tick()
    t: float = _wire(Real(), "simulated time of tick k, seconds")
    live: np.ndarray = _wire(Array((None,), np.bool_), "live flag of each robot id 0..N-1")
    stamp: float = _stamp()


@dataclass(frozen=True, eq=False)
class Control(Message):
    """World -> all: a change of the run's state.

    Attributes:
        kind: one of ``CONTROL_KINDS``.
        reason: free text for people (may be empty).
        stamp: sender's wall clock when sent, seconds since the Unix epoch.
    """

    TYPE: ClassVar[str] = "control"
    kind: str = _wire(Text(CONTROL_KINDS), "start, stop, pause or resume")
    reason: str = _wire(Text(), "free text, may be empty")
    stamp: float = _stamp()


@dataclass(frozen=True, eq=False)
class Telemetry(Message):
    """Robot i -> anyone: named numbers for monitoring (free-form, not used by the control loop).

    Attributes:
        robot_id: the sender.
        fields: name -> finite number; units are part of the name by convention (``cpu_s``).
    """

    TYPE: ClassVar[str] = "telemetry"
    robot_id: int = _robot_id()
    fields: dict[str, float] = _wire(RealMap(), "name -> finite number")


MESSAGE_TYPES: Mapping[str, type[Message]] = {
    cls.TYPE: cls for cls in (SensedState, Pose, Command, Tick, Control, Telemetry)
}
"""Every message class by its wire tag."""


POSITION_BOUND_M = 1e9
"""Receivers refuse a position (and the world a command that would lead to one) this far from the
origin or further, in metres, on either axis: a million kilometres can only be damage that still
decodes, and a robot acting on it would overflow (its distances squared) or drive others there."""

RANGE_CHECK = "range"
"""``StreamStats.invalid_by_kind`` class of a message refused for a position beyond ``POSITION_BOUND_M``."""


_WITHIN_BOUND = float(POSITION_BOUND_M).__gt__
"""``v < POSITION_BOUND_M`` for a float v, as a one-argument function (False for a NaN)."""


def plausible(position: np.ndarray) -> bool:
    """Whether ``position`` (metres, shape (2,)) is within ``POSITION_BOUND_M`` of the origin on both
    axes (checked on Python floats: a robot checks every pose it hears)."""
    return plausible_xy(*position.tolist())


def plausible_xy(x: float, y: float) -> bool:
    """``plausible`` of the position (x, y), metres."""
    return abs(x) < POSITION_BOUND_M and abs(y) < POSITION_BOUND_M


def plausible_surroundings(state: SensedState) -> bool:
    """Whether a state's obstacle centres, safety distances and goal are all within ``POSITION_BOUND_M``
    (on each axis): beyond it they can only be damage, and the control law acting on them overflows.
    Checked on Python floats (a robot checks every state it takes up; a NaN is never within)."""
    values = [*state.obstacles.ravel().tolist(), *state.d_o.tolist(), *state.goal.tolist()]
    return all(map(_WITHIN_BOUND, map(abs, values)))


def encode(msg: Message) -> bytes:
    """Serialise a message to its msgpack map (see PROTOCOL.md)."""
    data: dict[str, Any] = {"v": PROTOCOL_VERSION, "type": msg.TYPE}
    for name, kind in _kinds(type(msg)):
        data[name] = kind.to_wire(getattr(msg, name))
    return pack(data)


def encode_sensed_states(
    tick: int,
    t: float,
    robots: np.ndarray,
    positions: np.ndarray,
    obstacles: np.ndarray,
    d_o: np.ndarray,
    sensed: np.ndarray,
    goal: np.ndarray,
    neighbours: np.ndarray,
) -> dict[int, bytes]:
    """The sensed states of one tick for a whole swarm, encoded: for each robot i in ``robots`` the bytes
    of ``encode(SensedState(tick, t, i, positions[i], obstacles[sensed[i]], d_o[sensed[i]], goal,
    flatnonzero(neighbours[i])))``, with the checks that constructor makes done once for the swarm
    rather than once per robot (the world sends N of these every tick).

    Args:
        tick: tick index k.
        t: simulated time of tick k, seconds.
        robots: ids of the robots to build states for.
        positions: (N, 2) true positions, metres.
        obstacles: (K, 2) centres of every obstacle, metres.
        d_o: (K,) their safety distances, metres.
        sensed: (N, K) bool, obstacle o is within robot i's sensing range.
        goal: (2,) the goal, metres.
        neighbours: (N, N) bool, robot j is listed to robot i; the diagonal must be False.

    Raises:
        ProtocolError: a value ``SensedState`` would refuse.
    """
    kinds = dict(_kinds(SensedState))
    tick, t = kinds["tick"].coerce("tick", tick), kinds["t"].coerce("t", t)
    goal = kinds["goal"].coerce("goal", goal).tolist()
    obstacles = kinds["obstacles"].coerce("obstacles", obstacles)
    d_o = kinds["d_o"].coerce("d_o", d_o)
    positions = Array((None, 2)).coerce("position", positions)
    sensed = Array((positions.shape[0], obstacles.shape[0]), np.bool_).coerce("sensed", sensed)
    neighbours = Array((positions.shape[0],) * 2, np.bool_).coerce("neighbours", neighbours)
    SensedState._check_sizes(obstacles, d_o)
    if neighbours.diagonal().any():
        raise ProtocolError(_NEIGHBOURS_RULE)
    envelope = {"v": PROTOCOL_VERSION, "type": SensedState.TYPE}
    states = {}
    for i in np.asarray(robots, dtype=np.int64).tolist():
        robot_id = kinds["robot_id"].coerce("robot_id", i)
        seen = sensed[robot_id]
        values = (
            tick,
            t,
            robot_id,
            positions[robot_id].tolist(),
            obstacles[seen].tolist(),
            d_o[seen].tolist(),
            goal,
            np.flatnonzero(neighbours[robot_id]).tolist(),
        )
        states[robot_id] = pack({**envelope, **dict(zip(kinds, values, strict=True))})
    return states


def decode(
    payload: bytes | bytearray | memoryview,
    expected: type[Message] | tuple[type[Message], ...] | None = None,
    n_robots: int | None = None,
    robot_id: int | None = None,
) -> Message:
    """Parse and validate one message.

    Args:
        payload: the bytes received.
        expected: the message class(es) acceptable here; None accepts any.
        n_robots: when given, a ``robot_id`` must satisfy 0 <= id < n_robots and a ``Tick``'s ``live``
            mask must have n_robots entries.
        robot_id: when given, the message's ``robot_id`` must equal it (pass the id of the key the
            message came on, ``Keys.robot_id(sample.key)``, so no robot can speak for another).

    Returns:
        The message, with every field validated.

    Raises:
        ProtocolError: the first problem found, with a reason naming it.
    """
    data = unpack_map(payload)
    cls = _message_class(data, expected)
    if data.keys() != _wire_keys(cls):  # else every field is there and nothing more
        _check_field_names(cls.TYPE, data, _names(cls))
    msg = cls._from_fields(data)
    if n_robots is not None:
        _check_robots(msg, n_robots)
    if robot_id is not None and getattr(msg, "robot_id", robot_id) != robot_id:
        raise ProtocolError(
            f"{msg.TYPE}: robot id {msg.robot_id} sent on the key of robot {robot_id}", "robot_id"
        )
    return msg


PoseFields = tuple[int, float, float, float, float]
"""A pose's (tick, t, x, y, stamp), as ``pose_fields`` reads them."""

_POSE_KEYS = _wire_keys(Pose)


def pose_fields(payload: bytes | bytearray | memoryview, n_robots: int, robot_id: int) -> PoseFields | None:
    """The (tick, t, x, y, stamp) of the pose in ``payload`` if ``decode(payload, Pose, n_robots,
    robot_id)`` accepts it and it has the form every conforming sender writes (Python int ids and ticks,
    float times and coordinates), read in one pass; None for anything else, whose verdict (the pose, or
    the error) only ``decode`` gives. Every robot reads N - 1 poses a tick: this is the cheap way.
    """
    data = peek_map(payload)
    if data is None or data.keys() != _POSE_KEYS:
        return None
    version, tag, rid, tick, t = data["v"], data["type"], data["robot_id"], data["tick"], data["t"]
    position, stamp = data["position"], data["stamp"]
    if not (
        type(version) is int
        and version == PROTOCOL_VERSION
        and tag == Pose.TYPE
        and type(rid) is int
        and 0 <= rid < n_robots
        and rid == robot_id
        and type(tick) is int
        and 0 <= tick < _INT_LIMIT
        and type(t) is float
        and math.isfinite(t)
        and type(stamp) is float
        and math.isfinite(stamp)
        and type(position) is list
        and len(position) == 2
    ):
        return None
    x, y = position
    if not (type(x) is float and type(y) is float and math.isfinite(x) and math.isfinite(y)):
        return None
    return tick, t, x, y, stamp


def _check_envelope(data: Mapping[str, Any]) -> str:
    """The message's type tag, once the envelope (PROTOCOL.md section 4, class 2) and then the version
    (class 3) have passed."""
    if "v" not in data:
        raise ProtocolError("missing protocol version field 'v'", "envelope")
    tag = data.get("type")
    if not isinstance(tag, str):
        raise ProtocolError(f"missing or non-string message 'type' ({tag!r})", "envelope")
    version = data["v"]
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"protocol version {version!r}, this receiver speaks {PROTOCOL_VERSION}", "version"
        )
    return tag


def _message_class(data: Mapping[str, Any], expected: type | tuple[type, ...] | None) -> type[Message]:
    tag = _check_envelope(data)
    cls = MESSAGE_TYPES.get(tag)
    if cls is None:
        raise ProtocolError(f"unknown message type {tag!r}", "type")
    if cls is expected:
        return cls
    wanted = expected if isinstance(expected, tuple) else (expected,)
    if expected is not None and cls not in wanted:
        names = " or ".join(w.TYPE for w in wanted)
        raise ProtocolError(f"unexpected message type {tag!r} (expected {names})", "type")
    return cls


def _check_field_names(tag: str, data: Mapping[str, Any], names: Sequence[str]) -> None:
    missing = [name for name in names if name not in data]
    if missing:
        raise ProtocolError(f"{tag}: missing field(s) {', '.join(missing)}", "fields")
    if len(data) == len(names) + len(_ENVELOPE):  # every field and the envelope, hence nothing else
        return
    extra = sorted(repr(key) for key in data if key not in names and key not in _ENVELOPE)
    if extra:
        raise ProtocolError(f"{tag}: unknown field(s) {', '.join(extra)}", "fields")


def _check_robots(msg: Message, n_robots: int) -> None:
    robot_id = getattr(msg, "robot_id", None)
    if robot_id is not None and robot_id >= n_robots:
        raise ProtocolError(f"{msg.TYPE}: unknown robot id {robot_id} (swarm of {n_robots})", "robot_id")
    if isinstance(msg, Tick) and msg.live.shape[0] != n_robots:
        raise ProtocolError(f"tick: 'live' has {msg.live.shape[0]} entries for a swarm of {n_robots}")
    if isinstance(msg, SensedState) and msg.neighbours.size and msg.neighbours[-1] >= n_robots:
        raise ProtocolError(
            f"sensed_state: unknown neighbour id {msg.neighbours[-1]} (swarm of {n_robots})", "robot_id"
        )


def encode_scenario(scenario: Mapping[str, Any]) -> bytes:
    """Serialise the scenario, a plain map of msgpack-able data (numpy arrays and scalars allowed).

    The wire form is ``{"v": PROTOCOL_VERSION, "type": "scenario", "scenario": {...}}``; numpy arrays
    become (nested) arrays, tuples become arrays.
    """
    if not isinstance(scenario, Mapping):
        raise TypeError(f"a scenario is a mapping, got {type(scenario).__name__}")
    envelope = {"v": PROTOCOL_VERSION, "type": _SCENARIO_TYPE, "scenario": _plain(scenario)}
    return pack(envelope)


def _plain(value: Any) -> Any:
    """Numpy arrays and scalars as plain Python values; everything else as it is."""
    if isinstance(value, Mapping):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    return value


def decode_scenario(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Parse a scenario payload; arrays come back as lists.

    Raises:
        ProtocolError: not msgpack, not a map, wrong version, not a scenario, or a payload whose
            ``scenario`` field is missing, not a map, or accompanied by other fields.
    """
    data = unpack_map(payload, MAX_SCENARIO_BYTES)
    tag = _check_envelope(data)
    if tag != _SCENARIO_TYPE:
        raise ProtocolError(f"unexpected message type {tag!r} (expected scenario)", "type")
    _check_field_names(_SCENARIO_TYPE, data, ["scenario"])
    if not isinstance(data["scenario"], dict):
        raise ProtocolError(f"scenario: expected a map, got {type(data['scenario']).__name__}")
    return data["scenario"]
