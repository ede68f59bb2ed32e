"""A robot process written from PROTOCOL.md alone.

The tests run this file as one (or several) of a world's robots to check that the wire protocol
specification is sufficient for a third party: everything on the wire (Zenoh session, keys,
MessagePack encoding and validation, liveliness, the scenario query, the tick sequences with their
deadline and retries, the QoS of each stream) is implemented here from the specification, with only
``zenoh``, ``msgpack``, ``numpy`` and the standard library. The control law is not part of the
protocol, so it is the project's own: ``Scenario.from_dict`` to read the controller parameters and
``robot_velocity`` to compute the command.

Both clock modes of the protocol are spoken (``--clock``, as the world's):

- ``lockstep`` (default, section 5): every tick is a barrier; the robot answers a tick once it
  holds every listed neighbour's pose of that tick, or at its pose deadline, retrying meanwhile.
- ``realtime`` (section 6): the first tick a world plays (and the first after a ``resume``) is
  played as in lockstep; from then on every new state is answered at once from the freshest
  neighbour poses held (a state superseded before it was answered is dropped), ``max_age`` is in
  seconds of simulated time, and the data streams are published with congestion control DROP,
  best effort (section 9).

Usage::

    python tests/foreign_robot.py --id I --run RUN_ID --connect tcp/127.0.0.1:7447 [--prefix nsb]
        [--clock {lockstep,realtime}]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import queue
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import zenoh

from nsb_swarm.agent.controller import robot_velocity
from nsb_swarm.world.scenario import Scenario

VERSION = 1
MESSAGE_TYPES = frozenset({"sensed_state", "pose", "command", "tick", "control", "telemetry"})
CONTROL_KINDS = frozenset({"start", "stop", "pause", "resume"})
INT_LIMIT = 2**63
RANGE_LIMIT = 1e9
FORBIDDEN_CHUNK_CHARS = set("/*$?#")

STATE_FIELDS = ("tick", "t", "robot_id", "position", "obstacles", "d_o", "goal", "neighbours")
POSE_FIELDS = ("robot_id", "tick", "t", "position", "stamp")
CONTROL_FIELDS = ("kind", "reason", "stamp")

STARTUP_TIMEOUT_S = 30.0
SCENARIO_QUERY_TIMEOUT_S = 1.0
POSE_QUERY_TIMEOUT_S = 1.0
MAX_WAIT_S = 0.2
COALESCE_MAX_S = 0.01
WARN_INTERVAL_S = 5.0

log = logging.getLogger("foreign_robot")


# ----------------------------------------------------------------------------------------------
# Validation (PROTOCOL.md section 4)


class ProtocolError(Exception):
    """A payload that fails validation; ``kind`` is its class (encoding, envelope, ...)."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


def _check_map_keys(obj: Any) -> None:
    """Raise ``encoding`` if any map inside ``obj`` has a key that is neither str nor binary."""
    if isinstance(obj, dict):
        for key, value in obj.items():
            if not isinstance(key, (str, bytes)):
                raise ProtocolError("encoding", f"map key {key!r} is not a string")
            _check_map_keys(value)
    elif isinstance(obj, list):
        for item in obj:
            _check_map_keys(item)


MAX_PAYLOAD = 1 << 20
"""Class ``encoding``: a longer payload is refused unread (a scenario reply may be 16 MiB)."""


class _RepeatedKeyError(Exception):
    pass


def _unique_pairs(pairs: list) -> dict:
    """Class ``encoding``: a map must not repeat a key."""
    if len({key for key, _ in pairs}) != len(pairs):
        raise _RepeatedKeyError
    return dict(pairs)


def decode_envelope(payload: bytes, expected_type: str, limit: int = MAX_PAYLOAD) -> dict:
    """Decode one payload and check encoding, envelope, version and type (classes 1-4)."""
    if len(payload) > limit:
        raise ProtocolError("encoding", f"{len(payload)} bytes, over {limit}")
    try:
        obj = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=False,
            use_list=True,
            timestamp=0,
            object_pairs_hook=_unique_pairs,
        )
    except _RepeatedKeyError:
        raise ProtocolError("encoding", "a map repeats a key") from None
    except Exception as exc:  # ExtraData, truncated data, bad UTF-8, unhashable keys, ...
        raise ProtocolError("encoding", f"not one msgpack object ({type(exc).__name__}: {exc})") from None
    _check_map_keys(obj)
    if not isinstance(obj, dict):
        raise ProtocolError("envelope", "not a map")
    if "v" not in obj:
        raise ProtocolError("envelope", "no 'v'")
    if not isinstance(obj.get("type"), str):
        raise ProtocolError("envelope", "'type' missing or not a string")
    if type(obj["v"]) is not int or obj["v"] != VERSION:
        raise ProtocolError("version", f"v={obj['v']!r}, this robot speaks {VERSION}")
    msg_type = obj["type"]
    if msg_type != expected_type:
        known = msg_type in MESSAGE_TYPES or msg_type == "scenario"
        raise ProtocolError("type", f"{msg_type!r} {'not expected here' if known else 'unknown'}")
    return obj


def check_fields(obj: dict, fields: tuple[str, ...]) -> None:
    """Raise ``fields`` unless ``obj`` holds exactly ``v``, ``type`` and ``fields``."""
    expected = {"v", "type", *fields}
    missing = expected.difference(obj)
    extra = [key for key in obj if key not in expected]
    if missing or extra:
        raise ProtocolError("fields", f"missing {sorted(missing)}, unexpected {extra!r}")


def as_int(value: Any, name: str) -> int:
    """An int field: a msgpack integer with 0 <= value < 2^63."""
    if type(value) is not int or not 0 <= value < INT_LIMIT:
        raise ProtocolError("value", f"{name}: not an int in [0, 2^63): {value!r}")
    return value


def as_float(value: Any, name: str) -> float:
    """A float field: float 64/32 or an integer, converted to float64, finite."""
    if type(value) is bool or not isinstance(value, (int, float)):
        raise ProtocolError("value", f"{name}: not a number: {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ProtocolError("value", f"{name}: not finite: {value!r}")
    return number


def as_str(value: Any, name: str) -> str:
    """A str field."""
    if not isinstance(value, str):
        raise ProtocolError("value", f"{name}: not a string: {value!r}")
    return value


def as_list(value: Any, name: str, length: int | None = None) -> list:
    """A msgpack array, of ``length`` elements when given."""
    if not isinstance(value, list) or (length is not None and len(value) != length):
        raise ProtocolError("value", f"{name}: not an array of {length or 'any'} elements")
    return value


def as_floats(value: Any, name: str, length: int | None = None) -> list[float]:
    """A float[n] field."""
    return [as_float(item, name) for item in as_list(value, name, length)]


def as_points(value: Any, name: str) -> list[list[float]]:
    """A float[K][2] field (K may be 0)."""
    return [as_floats(item, name, 2) for item in as_list(value, name)]


def as_ints(value: Any, name: str) -> list[int]:
    """An int[M] field."""
    return [as_int(item, name) for item in as_list(value, name)]


def check_robot_id(robot_id: int, n_robots: int, key_id: int | None) -> None:
    """Class ``robot_id``: in range and equal to the id of the key the message came on."""
    if robot_id >= n_robots:
        raise ProtocolError("robot_id", f"robot_id {robot_id} >= N = {n_robots}")
    if robot_id != key_id:
        raise ProtocolError("robot_id", f"robot_id {robot_id} on the key of robot {key_id}")


def check_clock(tick: int, t: float, dt: float, steps: int) -> None:
    """Class ``clock``: ``t`` must be the tick's time within half a step, and the tick one of the run's."""
    if not abs(t - tick * dt) < dt / 2:
        raise ProtocolError("clock", f"t={t} is not the time of tick {tick}")
    if tick >= steps:
        raise ProtocolError("clock", f"tick {tick} is beyond the run's last, {steps - 1}")


def check_range(position: list[float]) -> None:
    """Class ``range``: a position 1e9 m or more from the origin on either axis is damage."""
    if any(abs(x) >= RANGE_LIMIT for x in position):
        raise ProtocolError("range", f"position {position} out of range")


# ----------------------------------------------------------------------------------------------
# Messages (PROTOCOL.md section 3)


@dataclass(frozen=True)
class SensedState:
    """A valid ``sensed_state``."""

    tick: int
    t: float
    position: list[float]
    obstacles: list[list[float]]
    d_o: list[float]
    goal: list[float]
    neighbours: list[int]


@dataclass(frozen=True)
class Pose:
    """A valid ``pose``."""

    robot_id: int
    tick: int
    t: float
    position: list[float]


def parse_state(payload: bytes, key_id: int, n_robots: int, dt: float, steps: int) -> SensedState:
    """Decode and validate a ``sensed_state`` received on the key of robot ``key_id``."""
    obj = decode_envelope(payload, "sensed_state")
    check_fields(obj, STATE_FIELDS)
    tick, t = as_int(obj["tick"], "tick"), as_float(obj["t"], "t")
    robot_id = as_int(obj["robot_id"], "robot_id")
    position = as_floats(obj["position"], "position", 2)
    obstacles, d_o = as_points(obj["obstacles"], "obstacles"), as_floats(obj["d_o"], "d_o")
    goal, neighbours = as_floats(obj["goal"], "goal", 2), as_ints(obj["neighbours"], "neighbours")
    if len(obstacles) != len(d_o):
        raise ProtocolError("value", "obstacles and d_o differ in length")
    if any(a >= b for a, b in zip(neighbours, neighbours[1:], strict=False)) or robot_id in neighbours:
        raise ProtocolError("value", "neighbours not strictly ascending or holding robot_id")
    check_robot_id(robot_id, n_robots, key_id)
    if neighbours and neighbours[-1] >= n_robots:
        raise ProtocolError("robot_id", f"neighbour {neighbours[-1]} >= N = {n_robots}")
    check_clock(tick, t, dt, steps)
    check_range(position)
    return SensedState(tick, t, position, obstacles, d_o, goal, neighbours)


def parse_pose(payload: bytes, key_id: int, n_robots: int, dt: float, steps: int) -> Pose:
    """Decode and validate a ``pose`` received on the key of robot ``key_id``."""
    obj = decode_envelope(payload, "pose")
    check_fields(obj, POSE_FIELDS)
    robot_id, tick = as_int(obj["robot_id"], "robot_id"), as_int(obj["tick"], "tick")
    t, position = as_float(obj["t"], "t"), as_floats(obj["position"], "position", 2)
    as_float(obj["stamp"], "stamp")
    check_robot_id(robot_id, n_robots, key_id)
    check_clock(tick, t, dt, steps)
    check_range(position)
    return Pose(robot_id, tick, t, position)


def parse_control(payload: bytes) -> str:
    """Decode and validate a ``control``; return its kind."""
    obj = decode_envelope(payload, "control")
    check_fields(obj, CONTROL_FIELDS)
    kind = as_str(obj["kind"], "kind")
    as_str(obj["reason"], "reason")
    as_float(obj["stamp"], "stamp")
    if kind not in CONTROL_KINDS:
        raise ProtocolError("value", f"unknown control kind {kind!r}")
    return kind


def parse_scenario(payload: bytes) -> dict:
    """Decode and validate the scenario reply; return the inner scenario map."""
    obj = decode_envelope(payload, "scenario", 16 << 20)
    check_fields(obj, ("scenario",))
    if not isinstance(obj["scenario"], dict):
        raise ProtocolError("value", "scenario is not a map")
    return obj["scenario"]


def encode(msg_type: str, fields: dict[str, Any]) -> bytes:
    """Encode a message: ``v``, ``type``, then ``fields`` in order, floats as float 64."""
    return msgpack.packb(
        {"v": VERSION, "type": msg_type, **fields}, use_bin_type=True, use_single_float=False
    )


def encode_pose(robot_id: int, tick: int, t: float, position: list[float]) -> bytes:
    """Encode a ``pose``."""
    fields = {"robot_id": robot_id, "tick": tick, "t": float(t)}
    fields |= {"position": [float(x) for x in position], "stamp": time.time()}
    return encode("pose", fields)


# ----------------------------------------------------------------------------------------------
# Keys (PROTOCOL.md section 2)


def check_chunk(chunk: str, what: str) -> str:
    """Return ``chunk`` if it is a valid single key chunk, else raise ValueError."""
    if not chunk or chunk.startswith("@") or FORBIDDEN_CHUNK_CHARS.intersection(chunk):
        raise ValueError(f"{what} {chunk!r} is not a single key chunk")
    return chunk


def robot_key_id(key: str, head: str, tail: str = "") -> int | None:
    """The id i of a key ``{head}/{i}{tail}``, or None when it is not such a key in canonical
    decimal (no sign, no leading zeros)."""
    if not key.startswith(head + "/") or not key.endswith(tail):
        return None
    text = key[len(head) + 1 : len(key) - len(tail)]
    if not text.isascii() or not text.isdigit() or (text != "0" and text.startswith("0")):
        return None
    return int(text)


# ----------------------------------------------------------------------------------------------
# Counters and rate-limited warnings


@dataclass
class StreamStats:
    """Per-stream counters, as PROTOCOL.md section 4 suggests."""

    sent: int = 0
    received: int = 0
    invalid: int = 0
    dropped: int = 0
    invalid_by_kind: Counter = field(default_factory=Counter)
    last_warning: float = -math.inf
    suppressed: int = 0


class Stats:
    """Counters of every stream, with warnings about dropped payloads at most every few s."""

    def __init__(self) -> None:
        self.streams: dict[str, StreamStats] = {}

    def __getitem__(self, stream: str) -> StreamStats:
        return self.streams.setdefault(stream, StreamStats())

    def invalid(self, stream: str, error: ProtocolError) -> None:
        """Count an invalid payload and warn (rate limited)."""
        stats = self[stream]
        stats.invalid += 1
        stats.invalid_by_kind[error.kind] += 1
        now = time.monotonic()
        if now - stats.last_warning < WARN_INTERVAL_S:
            stats.suppressed += 1
            return
        more = f" (+{stats.suppressed} more)" if stats.suppressed else ""
        log.warning("dropped invalid %s payload: %s%s", stream, error, more)
        stats.last_warning, stats.suppressed = now, 0

    def telemetry_fields(self) -> dict[str, float]:
        """The counters as telemetry ``fields`` (name -> finite number)."""
        fields: dict[str, float] = {"cpu_s": time.process_time()}
        for name, stats in sorted(self.streams.items()):
            for counter in ("sent", "received", "invalid", "dropped"):
                fields[f"{name}.{counter}"] = float(getattr(stats, counter))
            for kind, count in sorted(stats.invalid_by_kind.items()):
                fields[f"{name}.invalid.{kind}"] = float(count)
        return fields


# ----------------------------------------------------------------------------------------------
# Zenoh


def zenoh_config(connect: list[str], listen: list[str], lease_s: float) -> zenoh.Config:
    """Peer mode, explicit endpoints, multicast scouting off (gossip stays on), short lease, no shared
    memory."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/link/tx/lease", str(round(lease_s * 1000)))
    # Zenoh's shared memory would leave a segment in /dev/shm behind a process killed by a test.
    config.insert_json5("transport/shared_memory/enabled", "false")
    return config


def stream_publisher(
    session: zenoh.Session, key: str, priority: zenoh.Priority, *, realtime: bool, express: bool
) -> Any:
    """A data stream's publisher (section 9): lockstep BLOCK, reliable, not express; realtime
    DROP, best effort, and express when asked."""
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.DROP if realtime else zenoh.CongestionControl.BLOCK,
        priority=priority,
        reliability=zenoh.Reliability.BEST_EFFORT if realtime else zenoh.Reliability.RELIABLE,
        express=realtime and express,
    )


# ----------------------------------------------------------------------------------------------
# The robot


@dataclass
class Options:
    """Command-line settings of one robot."""

    robot_id: int
    run: str
    prefix: str
    connect: list[str]
    listen: list[str]
    lease_s: float
    pose_deadline_s: float
    retransmit_s: float
    world_timeout_s: float
    clock: str = "lockstep"


@dataclass
class Pending:
    """The tick the robot is working on: its state and the retry schedule."""

    state: SensedState
    deadline: float
    next_retry: float
    delay: float
    fruitful: bool = False


class Robot:
    """One robot: joins, answers every tick (lockstep) or every fresh state (realtime), exits on
    ``stop``."""

    def __init__(self, options: Options) -> None:
        self.opt = options
        self.base = f"{options.prefix}/{options.run}"
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.stats = Stats()
        self.session: zenoh.Session | None = None
        self.entities: list[Any] = []
        self.token: Any = None
        self.pose_pub: Any = None
        self.command_pub: Any = None
        self.telemetry_pub: Any = None
        self.scenario: Scenario | None = None
        self.n_robots = 0
        self.dt = 0.0
        self.steps = 0
        self.latest_pose: bytes | None = None
        self.poses: dict[int, dict[int, Pose]] = {}
        self.gone: set[int] = set()
        self.current: int | None = None
        self.answer: bytes | None = None
        self.pending: Pending | None = None
        self.tick_mean: float | None = None
        self.ticks_timed = 0
        self.last_state_at: float | None = None
        self.tick_retried = False
        self.world_seen = False
        self.world_gone_at: float | None = None
        self.stopping = False
        self.realtime = options.clock == "realtime"
        self.play_first = True
        self.due: SensedState | None = None
        self.due_since = 0.0

    # -- lifecycle -----------------------------------------------------------------------------

    def run(self) -> int:
        """Join the run and serve ticks until stopped; always close the session; exit code."""
        try:
            self.session = zenoh.open(zenoh_config(self.opt.connect, self.opt.listen, self.opt.lease_s))
            scenario = self.fetch_scenario()
            if scenario is None:
                return 0 if self.stopping else 2
            if not self.load_scenario(scenario):
                return 2
            self.declare()
            return self.loop()
        finally:
            self.close()

    def request_stop(self, signum: int, _frame: Any) -> None:
        """Signal handler: ask the main loop to stop (SimpleQueue.put is reentrant)."""
        self.stopping = True
        self.events.put(("signal", signal.Signals(signum).name, None))

    def close(self) -> None:
        """Undeclare the token, publish the counters and close the session."""
        if self.session is None:
            return
        try:
            if self.token is not None:
                self.token.undeclare()
            self.publish_telemetry()
        except zenoh.ZError as exc:
            log.warning("while leaving: %s", exc)
        finally:
            self.session.close()
            self.session = None

    def publish_telemetry(self) -> None:
        """Publish the robot's counters on its telemetry key."""
        if self.telemetry_pub is None:
            return
        payload = encode(
            "telemetry", {"robot_id": self.opt.robot_id, "fields": self.stats.telemetry_fields()}
        )
        self.telemetry_pub.put(payload)

    # -- joining -------------------------------------------------------------------------------

    def fetch_scenario(self) -> dict | None:
        """Query the scenario until a valid answer comes, for at most the startup timeout."""
        give_up = time.monotonic() + STARTUP_TIMEOUT_S
        while not self.stopping and time.monotonic() < give_up:
            self.session.get(
                f"{self.base}/scenario",
                lambda reply: self.events.put(("scenario", None, reply)),
                timeout=SCENARIO_QUERY_TIMEOUT_S,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
            )
            scenario = self.await_scenario(time.monotonic() + SCENARIO_QUERY_TIMEOUT_S)
            if scenario is not None:
                return scenario
        if not self.stopping:
            log.error("no scenario on %s/scenario within %.0f s", self.base, STARTUP_TIMEOUT_S)
        return None

    def await_scenario(self, until: float) -> dict | None:
        """Wait for a scenario reply until ``until``; None on timeout or stop."""
        while not self.stopping and (left := until - time.monotonic()) > 0:
            try:
                kind, _key, reply = self.events.get(timeout=min(left, MAX_WAIT_S))
            except queue.Empty:
                continue
            if kind != "scenario" or reply.ok is None:
                continue
            try:
                scenario = parse_scenario(reply.ok.payload.to_bytes())
            except ProtocolError as exc:
                self.stats.invalid("scenario", exc)
                continue
            self.stats["scenario"].received += 1
            return scenario
        return None

    def load_scenario(self, scenario: dict) -> bool:
        """Build the controller's scenario; False (with a message) when it cannot be used."""
        try:
            self.scenario = Scenario.from_dict(scenario)
        except Exception as exc:
            log.error("the world's scenario is not usable: %s", exc)
            return False
        self.n_robots, self.dt = int(self.scenario.n_robots), float(self.scenario.dt)
        self.steps = int(self.scenario.steps)
        if self.opt.robot_id >= self.n_robots:
            log.error("robot id %d is not below N = %d", self.opt.robot_id, self.n_robots)
            return False
        log.info("scenario: N = %d, dt = %g s", self.n_robots, self.dt)
        return True

    def declare(self) -> None:
        """Publishers, subscribers, the latched pose queryable, then the liveliness token."""
        me, session, put = self.opt.robot_id, self.session, self.events.put
        own = f"{self.base}/robot/{me}"
        data, low, rt = zenoh.Priority.DATA, zenoh.Priority.DATA_LOW, self.realtime
        self.pose_pub = stream_publisher(session, f"{own}/pose", data, realtime=rt, express=True)
        self.command_pub = stream_publisher(session, f"{own}/command", data, realtime=rt, express=True)
        self.telemetry_pub = stream_publisher(session, f"{own}/telemetry", low, realtime=rt, express=False)
        liveliness = session.liveliness()

        def forward(kind: str) -> Any:
            return lambda sample: put((kind, str(sample.key_expr), sample))

        self.entities = [
            session.declare_subscriber(f"{self.base}/robot/{me}/state", forward("state")),
            session.declare_subscriber(f"{self.base}/robot/*/pose", forward("pose")),
            session.declare_subscriber(f"{self.base}/control", forward("control")),
            liveliness.declare_subscriber(f"{self.base}/alive/robot/*", forward("alive_robot"), history=True),
            liveliness.declare_subscriber(f"{self.base}/alive/world", forward("alive_world"), history=True),
            session.declare_queryable(f"{self.base}/robot/{me}/pose", self.serve_pose),
        ]
        self.token = liveliness.declare_token(f"{self.base}/alive/robot/{me}")
        log.info("joined run %s as robot %d (%s)", self.base, me, self.opt.clock)

    def serve_pose(self, query: zenoh.Query) -> None:
        """Queryable callback: answer with the latest pose (nothing before the first)."""
        payload = self.latest_pose
        if payload is not None:
            query.reply(f"{self.base}/robot/{self.opt.robot_id}/pose", payload)

    # -- main loop -----------------------------------------------------------------------------

    def loop(self) -> int:
        """Handle events until ``stop``, a signal or the world timeout; the exit code."""
        handlers = {
            "state": self.on_state,
            "pose": self.on_pose,
            "pose_reply": self.on_pose,
            "control": self.on_control,
            "alive_robot": self.on_alive_robot,
            "alive_world": self.on_alive_world,
        }
        while True:
            try:
                kind, key, item = self.events.get(timeout=self.wait_time())
            except queue.Empty:
                kind = None
            if kind == "signal":
                log.info("%s: leaving", key)
                return 0
            if kind in handlers and handlers[kind](key, item):
                return 0
            self.answer_due()
            if self.on_timers():
                return 0

    def wait_time(self) -> float:
        """How long the loop may block before a timer is due."""
        due = [time.monotonic() + MAX_WAIT_S]
        if self.pending is not None:
            due += [self.pending.deadline, self.pending.next_retry]
        return max(0.0, min(due) - time.monotonic())

    def on_timers(self) -> bool:
        """Run the deadline, the retries and the world timeout; True to stop."""
        now = time.monotonic()
        if self.pending is not None and now >= self.pending.deadline:
            self.answer_tick(self.pending.state)
        elif self.pending is not None and now >= self.pending.next_retry:
            self.retry(scheduled=True)
        if self.world_gone_at is not None and now - self.world_gone_at > self.opt.world_timeout_s:
            log.warning("the world has been gone %.0f s: leaving", self.opt.world_timeout_s)
            return True
        return False

    # -- events --------------------------------------------------------------------------------

    def on_state(self, key: str, sample: zenoh.Sample) -> bool:
        """A ``sensed_state`` for this robot: start, re-answer or retry a tick."""
        if sample.kind != zenoh.SampleKind.PUT:
            return False
        stats = self.stats["state"]
        try:
            key_id = robot_key_id(key, f"{self.base}/robot", "/state")
            state = parse_state(sample.payload.to_bytes(), key_id, self.n_robots, self.dt, self.steps)
        except ProtocolError as exc:
            self.stats.invalid("state", exc)
            return False
        stats.received += 1
        if self.realtime:
            self.on_state_realtime(state)
        else:
            self.on_state_lockstep(state)
        return False

    def on_state_lockstep(self, state: SensedState) -> None:
        """Lockstep: start a newer tick, re-answer the current one, or retry it at once."""
        stats = self.stats["state"]
        if self.current is None or state.tick > self.current:
            self.start_tick(state)
        elif state.tick == self.current and self.answer is not None:
            self.tick_retried = True
            self.command_pub.put(self.answer)
            self.stats["command"].sent += 1
        elif state.tick == self.current and self.pending is not None:
            self.retry(scheduled=False)
        else:
            stats.dropped += 1

    def on_state_realtime(self, state: SensedState) -> None:
        """Realtime: play the first new state as in lockstep; later ones are answered fresh."""
        stats = self.stats["state"]
        if self.current is not None and state.tick <= self.current:
            self.on_state_lockstep(state)
        elif self.play_first:
            self.play_first = False
            self.start_tick(state)
        elif self.due is not None and state.tick <= self.due.tick:
            stats.dropped += 1
        else:
            if self.due is not None:
                stats.dropped += 1
            else:
                self.due_since = time.monotonic()
            self.pending, self.due = None, state

    def on_pose(self, key: str, item: Any) -> bool:
        """A neighbour's ``pose`` (published, or a reply to a latched-pose query)."""
        sample = item if isinstance(item, zenoh.Sample) else item.ok
        key_id = robot_key_id(key, f"{self.base}/robot", "/pose")
        if sample is None or sample.kind != zenoh.SampleKind.PUT or key_id == self.opt.robot_id:
            return False
        stats = self.stats["pose"]
        try:
            pose = parse_pose(sample.payload.to_bytes(), key_id, self.n_robots, self.dt, self.steps)
        except ProtocolError as exc:
            self.stats.invalid("pose", exc)
            return False
        stats.received += 1
        held = self.poses.setdefault(pose.robot_id, {})
        if self.stale_pose(pose, held):
            stats.dropped += 1
            return False
        held[pose.tick] = pose
        if self.pending is not None and pose.tick == self.pending.state.tick:
            self.pending.fruitful |= not isinstance(item, zenoh.Sample)
            self.try_answer()
        return False

    def stale_pose(self, pose: Pose, held: dict[int, Pose]) -> bool:
        """Lockstep: a pose of a tick already past or held; realtime: one no fresher than held."""
        if self.realtime:
            return any(tick >= pose.tick for tick in held)
        return (self.current is not None and pose.tick < self.current) or pose.tick in held

    def on_control(self, key: str, sample: zenoh.Sample) -> bool:
        """A ``control``: True (leave) on ``stop``; realtime: after ``resume``, play the next new
        state as in lockstep."""
        if sample.kind != zenoh.SampleKind.PUT:
            return False
        try:
            kind = parse_control(sample.payload.to_bytes())
        except ProtocolError as exc:
            self.stats.invalid("control", exc)
            return False
        self.stats["control"].received += 1
        log.info("control: %s", kind)
        if kind == "resume" and self.realtime:
            self.play_first = True
        return kind == "stop"

    def on_alive_robot(self, key: str, sample: zenoh.Sample) -> bool:
        """A robot's liveliness token appeared or went."""
        robot = robot_key_id(key, f"{self.base}/alive/robot")
        if robot is None:
            return False
        if sample.kind == zenoh.SampleKind.DELETE:
            self.gone.add(robot)
            if self.pending is not None:
                self.try_answer()
        else:
            self.gone.discard(robot)
        return False

    def on_alive_world(self, key: str, sample: zenoh.Sample) -> bool:
        """The world's token: time its absence; when it comes back, forget the ticks handled."""
        if sample.kind == zenoh.SampleKind.DELETE:
            log.warning("the world's token is gone; waiting for a world")
            self.world_gone_at = time.monotonic()
            return False
        if self.world_seen and self.world_gone_at is not None:
            log.info("a world is back: forgetting the ticks handled")
            self.current, self.answer, self.pending, self.due = None, None, None, None
            self.play_first = True
            self.poses.clear()
            self.last_state_at = None
        self.world_seen, self.world_gone_at = True, None
        return False

    # -- one tick ------------------------------------------------------------------------------

    def first_delay(self) -> float:
        """Twice the usual tick, never less than the retransmit interval nor more than ten of them."""
        usual = self.tick_mean if self.tick_mean is not None else 0.0
        return min(max(self.opt.retransmit_s, 2.0 * usual), 10 * self.opt.retransmit_s)

    def time_tick(self, now: float) -> None:
        """Update the running mean tick (state to state) over the ticks that needed no retry."""
        if self.last_state_at is not None and not self.tick_retried:
            self.ticks_timed += 1
            mean = self.tick_mean or 0.0
            self.tick_mean = mean + (now - self.last_state_at - mean) / self.ticks_timed
        self.last_state_at, self.tick_retried = now, False

    def start_tick(self, state: SensedState) -> None:
        """A new tick: publish the own pose, then wait for the neighbours' poses."""
        now = time.monotonic()
        self.time_tick(now)
        self.current, self.answer = state.tick, None
        self.prune_poses(state.tick)
        self.publish_pose(state)
        delay = self.first_delay()
        self.pending = Pending(state, now + self.opt.pose_deadline_s, now + delay, delay)
        self.try_answer()

    def publish_pose(self, state: SensedState) -> None:
        """Publish (and latch) the own pose of the state's tick."""
        payload = encode_pose(self.opt.robot_id, state.tick, state.t, state.position)
        self.latest_pose = payload
        self.pose_pub.put(payload)
        self.stats["pose"].sent += 1

    def prune_poses(self, tick: int) -> None:
        """Keep each neighbour's poses of this tick or later, and its freshest older one."""
        for held in self.poses.values():
            for k in sorted(k for k in held if k < tick)[:-1]:
                del held[k]

    def missing(self, state: SensedState) -> list[int]:
        """Listed neighbours, still live, whose pose of this tick has not come."""
        return [j for j in state.neighbours if j not in self.gone and state.tick not in self.poses.get(j, {})]

    def try_answer(self) -> None:
        """Answer the pending tick once every awaited neighbour's pose is held."""
        if self.pending is not None and not self.missing(self.pending.state):
            self.answer_tick(self.pending.state)

    def retry(self, *, scheduled: bool) -> None:
        """Re-publish the own pose and ask for the latched pose of each missing neighbour."""
        pending = self.pending
        if scheduled:
            cap = 10 * self.opt.retransmit_s
            pending.delay = self.first_delay() if pending.fruitful else min(2 * pending.delay, cap)
            pending.next_retry = time.monotonic() + pending.delay
        pending.fruitful, self.tick_retried = False, True
        self.publish_pose(pending.state)
        for j in self.missing(pending.state):
            self.session.get(
                f"{self.base}/robot/{j}/pose",
                self.on_pose_reply,
                timeout=POSE_QUERY_TIMEOUT_S,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
            )

    def on_pose_reply(self, reply: zenoh.Reply) -> None:
        """Query callback: hand a latched pose to the main loop (error replies are ignored)."""
        if reply.ok is not None:
            self.events.put(("pose_reply", str(reply.ok.key_expr), reply))

    def answer_due(self) -> None:
        """Realtime: answer the newest state once the queue is drained (or it has waited long
        enough): publish the pose of that state, then its ``command``."""
        if self.due is None:
            return
        if not self.events.empty() and time.monotonic() - self.due_since < COALESCE_MAX_S:
            return
        state, self.due = self.due, None
        self.current, self.answer = state.tick, None
        self.prune_poses(state.tick)
        self.publish_pose(state)
        self.answer_tick(state)

    def heard(self, state: SensedState) -> tuple[np.ndarray, np.ndarray, list[float]]:
        """Positions (own and neighbours'), which are known, and the age of each pose used: for
        each listed neighbour, its freshest pose not ahead of the state (ticks in lockstep,
        seconds of simulated time in realtime)."""
        positions = np.full((self.n_robots, 2), np.nan)
        known = np.zeros(self.n_robots, dtype=bool)
        positions[self.opt.robot_id] = state.position
        ages: list[float] = []
        for j in state.neighbours:
            usable = [k for k in self.poses.get(j, {}) if k <= state.tick]
            if usable:
                pose = self.poses[j][max(usable)]
                positions[j], known[j] = pose.position, True
                ages.append(state.t - pose.t if self.realtime else state.tick - pose.tick)
        return positions, known, ages

    def answer_tick(self, state: SensedState) -> None:
        """Compute u_i from the neighbour poses held and send the ``command``."""
        positions, known, ages = self.heard(state)
        obstacles = np.array(state.obstacles, dtype=float).reshape(-1, 2)
        out = robot_velocity(
            self.opt.robot_id,
            positions,
            known,
            obstacles,
            np.array(state.d_o, dtype=float),
            np.array(state.goal, dtype=float),
            self.scenario.params,
        )
        self.answer = encode_command(self.opt.robot_id, state.tick, out, len(ages), ages)
        self.pending = None
        self.command_pub.put(self.answer)
        self.stats["command"].sent += 1


def encode_command(robot_id: int, tick: int, out: Any, heard: int, ages: list[float]) -> bytes:
    """Encode the ``command`` of one tick from the controller's output."""
    sigma_o = float(out.sigma_o[0])
    fields = {
        "robot_id": robot_id,
        "tick": tick,
        "velocity": [float(out.u[0, 0]), float(out.u[0, 1])],
        "active": [bool(a) for a in out.active[0]],
        "V": float(out.V[0]),
        "independence": float(out.independence[0]),
        "singular": bool(out.singular[0]),
        "stalled": bool(out.stalled[0]),
        "neighbours_heard": heard,
        "max_age": float(max(ages, default=0)),
        "saturated": bool(out.saturated[0]),
        "sigma_o": sigma_o if math.isfinite(sigma_o) else None,
        "stamp": time.time(),
    }
    return encode("command", fields)


# ----------------------------------------------------------------------------------------------
# Command line


def parse_args(argv: list[str] | None = None) -> Options:
    """Parse the command line into Options."""
    parser = argparse.ArgumentParser(description="A robot written from PROTOCOL.md.")
    parser.add_argument("--id", type=int, required=True, help="robot id, 0 <= I < N")
    parser.add_argument("--run", required=True, help="the run id (one key chunk)")
    parser.add_argument("--connect", "-e", action="append", required=True, help="endpoint")
    parser.add_argument("--prefix", default="nsb", help="first key chunk (default: nsb)")
    parser.add_argument("--listen", "-l", action="append", help="default tcp/127.0.0.1:0")
    parser.add_argument("--lease", type=float, default=1.5, help="transport lease, s")
    parser.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="the world's clock mode (default: lockstep)",
    )
    first = "; realtime: first tick only"
    parser.add_argument("--pose-deadline", type=float, default=2.0, help=f"s (default 2{first})")
    parser.add_argument("--retransmit", type=float, default=0.1, help=f"s (default 0.1{first})")
    parser.add_argument("--world-timeout", type=float, default=30.0, help="s (default 30)")
    args = parser.parse_args(argv)
    if args.id < 0:
        parser.error("--id must be >= 0")
    try:
        check_chunk(args.run, "--run")
        check_chunk(args.prefix, "--prefix")
    except ValueError as exc:
        parser.error(str(exc))
    return Options(
        robot_id=args.id,
        run=args.run,
        prefix=args.prefix,
        connect=args.connect,
        listen=args.listen or ["tcp/127.0.0.1:0"],
        lease_s=args.lease,
        pose_deadline_s=args.pose_deadline,
        retransmit_s=args.retransmit,
        world_timeout_s=args.world_timeout,
        clock=args.clock,
    )


def main(argv: list[str] | None = None) -> int:
    """Run one robot; the process's exit code."""
    options = parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format=f"foreign robot {options.robot_id}: %(levelname)s %(message)s"
    )
    robot = Robot(options)
    signal.signal(signal.SIGTERM, robot.request_stop)
    signal.signal(signal.SIGINT, robot.request_stop)
    return robot.run()


if __name__ == "__main__":
    sys.exit(main())
