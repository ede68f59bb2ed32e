"""A lockstep world written from PROTOCOL.md alone.

The tests use it to check that the wire protocol's specification is sufficient to write a
compatible world: the robots are the project's own robot processes (``nsb-swarm agent``), and the
run this world plays must equal the reference simulator's bit for bit.

Everything on the wire is this file's own, on plain ``zenoh``, ``msgpack`` and ``numpy``: the keys,
the msgpack encoding, the validation of commands, the scenario queryable, the world's liveliness
token, membership from the robots' tokens, ``tick`` and ``sensed_state`` per tick, the command
deadline with its re-sends, ``control`` start and stop, and the ending. Only the scenario's content
comes from the project (``load_case``), because it is not part of the protocol.

Peer topology only: the world listens, the robots connect to it. Lockstep only, no faults, no
resume.

    python tests/foreign_world.py --case a --set robots.count=5 --run RUN \\
        --listen tcp/127.0.0.1:PORT --out out.npz

At the end it writes ``--out`` (``.npz``): ``positions`` (steps + 1, N, 2), ``velocities``
(steps, N, 2) as applied, ``deadline_misses`` and the per-stream counters named
``<stream>.<counter>`` (``command.received``, ``command.invalid.value``, ``state.sent``, ...).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import msgpack
import numpy as np
import zenoh

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from nsb_swarm.world.scenario import load_case

VERSION = 1
MESSAGE_TYPES = frozenset({"sensed_state", "pose", "command", "tick", "control", "telemetry"})
COMMAND_FIELDS = (
    "robot_id",
    "tick",
    "velocity",
    "active",
    "V",
    "independence",
    "singular",
    "stalled",
    "neighbours_heard",
    "max_age",
    "saturated",
    "sigma_o",
    "stamp",
)
INT_LIMIT = 2**63
RANGE_LIMIT = 1e9
STOP_GRACE_S = 3.0
WARN_INTERVAL_S = 1.0


# ---------------------------------------------------------------------------------------------
# Messages: decoding and validation (PROTOCOL.md sections 3 and 4)


class ProtocolError(Exception):
    """A payload that fails a check of PROTOCOL.md section 4; ``kind`` names the class."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


class _DuplicateKeyError(Exception):
    """A msgpack map that holds one key twice."""


@dataclass(frozen=True)
class Command:
    """The parts of a valid ``command`` the world acts on."""

    robot_id: int
    tick: int
    velocity: tuple[float, float]


def _pairs_to_map(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    keys = [key for key, _ in pairs]
    if len(set(keys)) != len(keys):
        raise _DuplicateKeyError
    return dict(pairs)


def decode_envelope(payload: bytes, expected_type: str) -> dict[Any, Any]:
    """Decode one payload and check its encoding, envelope, version and type."""
    if len(payload) > 1 << 20:
        raise ProtocolError("encoding", f"{len(payload)} bytes, over 1 MiB")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, object_pairs_hook=_pairs_to_map)
    except _DuplicateKeyError:
        raise ProtocolError("encoding", "a map holds a key twice") from None
    except Exception as exc:  # any decoder failure is an encoding error
        raise ProtocolError("encoding", f"not one msgpack object ({type(exc).__name__})") from None
    if not isinstance(obj, dict) or "v" not in obj or not isinstance(obj.get("type"), str):
        raise ProtocolError("envelope", "not a map with 'v' and a string 'type'")
    version = obj["v"]
    if type(version) is not int or version != VERSION:
        raise ProtocolError("version", f"v = {version!r}, this world speaks {VERSION}")
    if obj["type"] not in MESSAGE_TYPES or obj["type"] != expected_type:
        raise ProtocolError("type", f"{obj['type']!r} where {expected_type!r} is expected")
    return obj


def check_fields(obj: dict[Any, Any], fields: tuple[str, ...]) -> None:
    """Check that the map holds exactly ``v``, ``type`` and ``fields``."""
    if set(obj) != {"v", "type", *fields}:
        missing = sorted(set(fields) - set(obj))
        extra = sorted(repr(key) for key in set(obj) - {"v", "type", *fields})
        raise ProtocolError("fields", f"missing {missing}, unknown {extra}")


def as_int(value: Any, name: str) -> int:
    """A protocol int: a msgpack integer with 0 <= value < 2^63."""
    if type(value) is not int or not 0 <= value < INT_LIMIT:
        raise ProtocolError("value", f"{name} is not an int in [0, 2^63): {value!r}")
    return value


def as_float(value: Any, name: str) -> float:
    """A protocol float: a finite float (an integer is accepted and converted)."""
    if type(value) is int:
        value = float(value)
    if type(value) is not float or not math.isfinite(value):
        raise ProtocolError("value", f"{name} is not a finite float: {value!r}")
    return value


def as_bool(value: Any, name: str) -> bool:
    """A protocol bool (integers are not booleans)."""
    if type(value) is not bool:
        raise ProtocolError("value", f"{name} is not a bool: {value!r}")
    return value


def as_array(value: Any, length: int, name: str) -> list[Any]:
    """A msgpack array of exactly ``length`` elements."""
    if type(value) is not list or len(value) != length:
        raise ProtocolError("value", f"{name} is not an array of {length}: {value!r}")
    return value


def check_command_values(obj: dict[Any, Any], stack_len: int) -> Command:
    """Check the field types of a ``command`` and return what the world needs of it."""
    robot_id = as_int(obj["robot_id"], "robot_id")
    tick = as_int(obj["tick"], "tick")
    vx, vy = (as_float(v, "velocity") for v in as_array(obj["velocity"], 2, "velocity"))
    for flag in as_array(obj["active"], stack_len, "active"):
        as_bool(flag, "active")
    for name in ("V", "independence", "max_age", "stamp"):
        as_float(obj[name], name)
    for name in ("singular", "stalled", "saturated"):
        as_bool(obj[name], name)
    as_int(obj["neighbours_heard"], "neighbours_heard")
    if obj["sigma_o"] is not None:
        as_float(obj["sigma_o"], "sigma_o")
    return Command(robot_id, tick, (vx, vy))


def parse_command(payload: bytes, key_id: int | None, count: int, stack_len: int) -> Command:
    """Validate a ``command`` received on the key of robot ``key_id`` (None: not a robot id)."""
    obj = decode_envelope(payload, "command")
    check_fields(obj, COMMAND_FIELDS)
    command = check_command_values(obj, stack_len)
    if not command.robot_id < count:
        raise ProtocolError("robot_id", f"robot_id {command.robot_id} >= N = {count}")
    if command.robot_id != key_id:
        raise ProtocolError("robot_id", f"robot_id {command.robot_id} on the key of {key_id}")
    return command


def check_range(command: Command, position: np.ndarray, dt: float) -> None:
    """Refuse a velocity that would take the robot 1e9 m or more from the origin in one step."""
    for axis in range(2):
        reached = float(position[axis]) + dt * command.velocity[axis]
        if not abs(reached) < RANGE_LIMIT:
            raise ProtocolError("range", f"velocity {command.velocity} leaves the arena")


def robot_id_of_key(key: str) -> int | None:
    """The robot id in ``.../robot/{i}/...`` or ``.../alive/robot/{i}``; None if malformed."""
    chunks = key.split("/")
    chunk = chunks[-2] if chunks[-1] in ("command", "pose", "state") else chunks[-1]
    if not chunk or any(c not in "0123456789" for c in chunk):
        return None
    if len(chunk) > 1 and chunk[0] == "0":
        return None
    return int(chunk)


def encode(message_type: str, /, **fields: Any) -> bytes:
    """One protocol message: ``v``, ``type`` and the fields, floats as float 64."""
    return msgpack.packb({"v": VERSION, "type": message_type, **fields}, use_bin_type=True)


# ---------------------------------------------------------------------------------------------
# The scenario and what the world derives from it


@dataclass(frozen=True)
class Plan:
    """The numbers of the scenario the world plays."""

    count: int
    dt: float
    steps: int
    start: np.ndarray
    centres: np.ndarray
    d_o: np.ndarray
    radii: np.ndarray
    sensing_range: float | None
    goal: tuple[float, float]
    stack_len: int
    reach: float


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` pairs, each VALUE a TOML value, as a dotted-key map."""
    overrides: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        try:
            overrides[key.strip()] = tomllib.loads(f"value = {text}")["value"]
        except tomllib.TOMLDecodeError as exc:
            raise SystemExit(f"--set {item!r}: not a TOML value ({exc})") from None
    return overrides


def mu_support(mu: dict[str, Any]) -> float:
    """The distance beyond which mu is exactly zero; infinite without compact support.

    The fuzzy mu interpolates ``outputs`` over the error centres ``sigma - sigma_star``
    (README, "The model"); it is zero from the first centre after which every output is zero.
    """
    if mu.get("kind") != "fuzzy":
        return math.inf
    outputs = list(mu["outputs"])
    if not outputs or outputs[-1] != 0:
        return math.inf
    first_zero = len(outputs) - 1
    while first_zero > 0 and outputs[first_zero - 1] == 0:
        first_zero -= 1
    return float(mu["sigma_star"]) + float(mu["centres"][first_zero])


def interaction_reach(controller: dict[str, Any], arena_size: list[float]) -> float:
    """The reach R of PROTOCOL.md section 5, "Neighbourhoods" (infinite: everyone listed)."""
    stack = list(controller["stack"])
    if "barycentre" in stack:
        return math.inf
    if "swarm" in stack and stack.index("swarm") < len(stack) - 1:
        return math.inf
    support = mu_support(controller["mu"])
    if "collision" in stack:
        support = max(support, float(controller["d_c"]))
    if not support < math.hypot(*arena_size):
        return math.inf
    return support + 1.0


def make_plan(scenario: dict[str, Any]) -> Plan:
    """Read the numbers the world needs from the inner scenario map."""
    if scenario.get("format") != 1:
        raise SystemExit(f"scenario format {scenario.get('format')!r} is not 1")
    obstacles = scenario["obstacles"]
    sensing = scenario["robots"].get("sensing_range")
    goal = scenario["goal"]["position"]
    return Plan(
        count=int(scenario["robots"]["count"]),
        dt=float(scenario["run"]["dt"]),
        steps=int(scenario["run"]["steps"]),
        start=np.asarray(scenario["robots"]["positions"], dtype=np.float64).reshape(-1, 2),
        centres=np.asarray(obstacles["centres"], dtype=np.float64).reshape(-1, 2),
        d_o=np.asarray(obstacles["d_o"], dtype=np.float64).reshape(-1),
        radii=np.asarray(obstacles["radii"], dtype=np.float64).reshape(-1),
        sensing_range=None if sensing is None else float(sensing),
        goal=(float(goal[0]), float(goal[1])),
        stack_len=len(scenario["controller"]["stack"]),
        reach=interaction_reach(scenario["controller"], scenario["arena"]["size"]),
    )


def sensed_obstacles(plan: Plan, position: np.ndarray) -> tuple[list[list[float]], list[float]]:
    """Centres and safety distances of the obstacles within sensing range of ``position``.

    PROTOCOL.md does not say how the range is measured. It is taken here from the robot to the
    obstacle's surface (distance to the centre minus the radius, inclusive): the reading under which
    a run with a short range equals the reference simulator. Obstacles keep the scenario's order; an
    unlimited range (None) senses every obstacle.
    """
    if plan.sensing_range is None:
        return plan.centres.tolist(), plan.d_o.tolist()
    distance = np.hypot(plan.centres[:, 0] - position[0], plan.centres[:, 1] - position[1])
    inside = distance - plan.radii <= plan.sensing_range
    return plan.centres[inside].tolist(), plan.d_o[inside].tolist()


def neighbours_of(plan: Plan, positions: np.ndarray, live: list[int], robot: int) -> list[int]:
    """The live robots other than ``robot`` closer than the reach, ascending."""
    others = [j for j in live if j != robot]
    if math.isinf(plan.reach):
        return others
    here = positions[robot]
    return [
        j for j in others if math.hypot(positions[j, 0] - here[0], positions[j, 1] - here[1]) < plan.reach
    ]


def encode_state(plan: Plan, tick: int, positions: np.ndarray, live: list[int], i: int) -> bytes:
    """The ``sensed_state`` of robot ``i`` for ``tick``."""
    centres, d_o = sensed_obstacles(plan, positions[i])
    return encode(
        "sensed_state",
        tick=tick,
        t=tick * plan.dt,
        robot_id=i,
        position=[float(positions[i, 0]), float(positions[i, 1])],
        obstacles=centres,
        d_o=d_o,
        goal=list(plan.goal),
        neighbours=neighbours_of(plan, positions, live, i),
    )


# ---------------------------------------------------------------------------------------------
# Zenoh


def zenoh_config(listen: list[str], lease_s: float) -> zenoh.Config:
    """A peer session listening on ``listen``, multicast scouting off, the given lease."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/link/tx/lease", str(round(lease_s * 1000)))
    # Zenoh's shared memory would leave a segment in /dev/shm behind a process killed by a test.
    config.insert_json5("transport/shared_memory/enabled", "false")
    return config


class SignalledError(Exception):
    """SIGINT or SIGTERM arrived."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def install_signal_handlers() -> None:
    """Turn the first SIGINT or SIGTERM into ``SignalledError``; ignore later ones."""
    fired = threading.Event()

    def handler(signum: int, _frame: FrameType | None) -> None:
        if not fired.is_set():
            fired.set()
            raise SignalledError(signum)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def log(text: str) -> None:
    """One line on stderr."""
    print(f"foreign world: {text}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# The world


class World:
    """A lockstep world over one Zenoh session."""

    def __init__(self, args: argparse.Namespace, plan: Plan, scenario: dict[str, Any]) -> None:
        self.args = args
        self.plan = plan
        self.base = f"{args.prefix}/{args.run}"
        self.scenario_reply = msgpack.packb(
            {"v": VERSION, "type": "scenario", "scenario": scenario}, use_bin_type=True
        )
        self.cond = threading.Condition()
        self.alive: set[int] = set()
        self.tick = -1
        self.accepting = False
        self.expected: set[int] = set()
        self.awaited: set[int] = set()
        self.commands: dict[int, tuple[float, float]] = {}
        self.positions = np.zeros((plan.steps + 1, plan.count, 2), dtype=np.float64)
        self.positions[0] = plan.start
        self.velocities = np.zeros((plan.steps, plan.count, 2), dtype=np.float64)
        self.counters: Counter[str] = Counter()
        self.deadline_misses = 0
        self.usual = 0.0
        self.usual_known = False
        self.last_warning: dict[str, float] = {}
        self.session: zenoh.Session | None = None
        self.entities: dict[str, Any] = {}

    # -- session -------------------------------------------------------------------------------

    def open(self) -> None:
        """Open the session, serve the scenario, watch the robots, then declare the token."""
        self.session = zenoh.open(zenoh_config(self.args.listen, self.args.lease))
        session = self.session
        data = {
            "congestion_control": zenoh.CongestionControl.BLOCK,
            "priority": zenoh.Priority.DATA,
            "express": False,
            "reliability": zenoh.Reliability.RELIABLE,
        }
        self.entities["tick"] = session.declare_publisher(f"{self.base}/tick", **data)
        self.entities["control"] = session.declare_publisher(
            f"{self.base}/control",
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self.entities["states"] = [
            session.declare_publisher(f"{self.base}/robot/{i}/state", **data) for i in range(self.plan.count)
        ]
        self.entities["scenario"] = session.declare_queryable(f"{self.base}/scenario", self._on_query)
        self.entities["commands"] = session.declare_subscriber(
            f"{self.base}/robot/*/command", self._on_command
        )
        self.entities["tokens"] = session.liveliness().declare_subscriber(
            f"{self.base}/alive/robot/*", self._on_token, history=True
        )
        self.entities["token"] = session.liveliness().declare_token(f"{self.base}/alive/world")

    def close(self) -> None:
        """Close the session (which undeclares everything); safe to call twice."""
        if self.session is not None:
            session, self.session = self.session, None
            session.close()

    def count(self, name: str, n: int = 1) -> None:
        """Add to a per-stream counter."""
        with self.cond:
            self.counters[name] += n

    def warn(self, kind: str, text: str) -> None:
        """A warning, at most one per kind and second."""
        now = time.monotonic()
        with self.cond:
            if now - self.last_warning.get(kind, -math.inf) < WARN_INTERVAL_S:
                return
            self.last_warning[kind] = now
        log(text)

    def publish(self, publisher: zenoh.Publisher, stream: str, payload: bytes) -> None:
        """Put one message and count it as sent."""
        publisher.put(payload)
        self.count(f"{stream}.sent")

    def publish_control(self, kind: str, reason: str) -> None:
        """Publish a ``control`` message."""
        payload = encode("control", kind=kind, reason=reason, stamp=time.time())
        self.publish(self.entities["control"], "control", payload)

    # -- callbacks (Zenoh's threads) -----------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(f"{self.base}/scenario", self.scenario_reply)
            self.count("scenario.sent")
        finally:
            query.drop()

    def _on_token(self, sample: zenoh.Sample) -> None:
        robot = robot_id_of_key(str(sample.key_expr))
        if robot is None or robot >= self.plan.count:
            return
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(robot)
            else:
                self.alive.discard(robot)
                self.awaited.discard(robot)
            self.cond.notify_all()
        if self.args.verbose:
            log(f"robot {robot} {'joined' if sample.kind == zenoh.SampleKind.PUT else 'left'}")

    def _on_command(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key_id = robot_id_of_key(str(sample.key_expr))
        try:
            command = parse_command(sample.payload.to_bytes(), key_id, self.plan.count, self.plan.stack_len)
            with self.cond:
                self._accept(command)
        except ProtocolError as exc:
            self.count("command.invalid")
            self.count(f"command.invalid.{exc.kind}")
            self.warn(exc.kind, f"dropped an invalid command on {sample.key_expr}: {exc}")

    def _accept(self, command: Command) -> None:
        """Range-check a decoded command and keep it if it answers the current tick (lock held)."""
        tick = min(command.tick, max(self.tick, 0))
        check_range(command, self.positions[tick, command.robot_id], self.plan.dt)
        self.counters["command.received"] += 1
        fresh = (
            self.accepting
            and command.tick == self.tick
            and command.robot_id in self.expected
            and command.robot_id not in self.commands
        )
        if not fresh:
            self.counters["command.dropped"] += 1
            return
        self.commands[command.robot_id] = command.velocity
        if not self.awaited - self.commands.keys():
            self.cond.notify_all()

    # -- the run -------------------------------------------------------------------------------

    def join(self) -> list[int]:
        """Wait for every robot's token up to the join timeout; the ids still missing."""
        end = time.monotonic() + self.args.join_timeout
        everyone = set(range(self.plan.count))
        with self.cond:
            while not everyone <= self.alive and time.monotonic() < end:
                self.cond.wait(min(0.2, max(0.0, end - time.monotonic())))
            return sorted(everyone - self.alive)

    def begin_tick(self, tick: int) -> list[int]:
        """Open tick ``tick`` for commands; the live robots, ascending."""
        with self.cond:
            live = sorted(self.alive)
            self.tick = tick
            self.expected = set(live)
            self.awaited = set(live)
            self.commands = {}
            self.accepting = True
            return live

    def missing(self) -> list[int]:
        """Robots whose command for the current tick is still awaited (lock held)."""
        return sorted(self.awaited - self.commands.keys())

    def retry_delay(self, fruitless: int) -> float:
        """The delay before the next re-send, PROTOCOL.md section 5, step 4."""
        floor = self.args.retransmit
        first = max(floor, 2 * self.usual)
        return min(first * 2 ** max(0, fruitless - 2), 10 * floor)

    def await_commands(self, states: dict[int, bytes], start: float) -> tuple[bool, bool, float]:
        """Wait for the tick's commands, re-sending states.

        Returns whether every awaited command came, whether a state was re-sent, and the time taken.
        """
        deadline = start + self.args.deadline
        next_retry = start + self.retry_delay(0)
        resends = fruitless = heard_at_resend = 0
        while True:
            with self.cond:
                missing, now = self.missing(), time.monotonic()
                while missing and now < min(next_retry, deadline):
                    self.cond.wait(min(next_retry, deadline) - now)
                    missing, now = self.missing(), time.monotonic()
                heard = len(self.commands)
            if not missing or now >= deadline:
                return not missing, resends > 0, now - start
            if resends:
                fruitless = 0 if heard > heard_at_resend else fruitless + 1
            heard_at_resend = heard
            for robot in missing:
                self.publish(self.entities["states"][robot], "state", states[robot])
                self.count("state.resent")
            resends += 1
            next_retry = now + self.retry_delay(fruitless)

    def finish_tick(self, tick: int) -> None:
        """Close the tick and integrate p_{k+1} = p_k + dt u_k; robots without a command hold."""
        with self.cond:
            self.accepting = False
            velocity = np.zeros((self.plan.count, 2), dtype=np.float64)
            for robot, (vx, vy) in self.commands.items():
                velocity[robot] = (vx, vy)
            self.deadline_misses += len(self.awaited - self.commands.keys())
        self.velocities[tick] = velocity
        self.positions[tick + 1] = self.positions[tick] + self.plan.dt * velocity

    def update_usual(self, taken: float) -> None:
        """The running mean of the ticks that needed no retry."""
        if self.usual_known:
            self.usual = 0.8 * self.usual + 0.2 * taken
        else:
            self.usual, self.usual_known = taken, True

    def play_tick(self, tick: int) -> None:
        """One lockstep tick: announce, send the states, wait for the commands, integrate."""
        live = self.begin_tick(tick)
        positions = self.positions[tick]
        mask = [robot in live for robot in range(self.plan.count)]
        announce = encode("tick", tick=tick, t=tick * self.plan.dt, live=mask, stamp=time.time())
        states = {i: encode_state(self.plan, tick, positions, live, i) for i in live}
        start = time.monotonic()
        self.publish(self.entities["tick"], "tick", announce)
        for robot in live:
            self.publish(self.entities["states"][robot], "state", states[robot])
        if not live:
            time.sleep(max(self.usual, self.args.retransmit))
        complete, retried, taken = self.await_commands(states, start)
        self.finish_tick(tick)
        if live and complete and not retried:
            self.update_usual(taken)

    def write(self, out: Path) -> None:
        """Write the trajectory, the misses and the counters."""
        out.parent.mkdir(parents=True, exist_ok=True)
        with self.cond:
            counters = {name: np.int64(value) for name, value in sorted(self.counters.items())}
        np.savez(
            out,
            positions=self.positions,
            velocities=self.velocities,
            deadline_misses=np.int64(self.deadline_misses),
            **counters,
        )

    def stop(self, reason: str) -> None:
        """Publish ``stop`` and wait briefly for the robots' tokens to go."""
        if self.session is None or "control" not in self.entities:
            return
        self.publish_control("stop", reason)
        end = time.monotonic() + STOP_GRACE_S
        with self.cond:
            while self.alive and time.monotonic() < end:
                self.cond.wait(min(0.1, max(0.0, end - time.monotonic())))
            if self.alive:
                log(f"robots still present after stop: {sorted(self.alive)}")

    def run(self) -> int:
        """Join, play every tick, write the output and stop the swarm; the exit status."""
        self.open()
        missing = self.join()
        if missing:
            log(f"robots missing after {self.args.join_timeout} s: {missing}")
            self.stop(f"robots missing: {missing}")
            return 1
        log(f"all {self.plan.count} robots joined")
        self.publish_control("start", "")
        for tick in range(self.plan.steps):
            self.play_tick(tick)
        self.write(Path(self.args.out))
        log(f"{self.plan.steps} ticks played, {self.deadline_misses} deadline misses")
        self.stop("run complete")
        return 0


# ---------------------------------------------------------------------------------------------
# Command line


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", required=True, help="a packaged Fig. 2 case: a, b, c or d")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--run", required=True, help="the run id")
    parser.add_argument("--prefix", default="nsb", help="first key chunk (default nsb)")
    parser.add_argument("--listen", action="append", required=True, metavar="ENDPOINT")
    parser.add_argument("--out", required=True, help="the .npz file to write")
    parser.add_argument("--deadline", type=float, default=2.0, help="command deadline, s")
    parser.add_argument("--join-timeout", type=float, default=30.0, help="s")
    parser.add_argument("--retransmit", type=float, default=0.1, help="retransmit interval, s")
    parser.add_argument("--lease", type=float, default=1.5, help="transport lease, s")
    parser.add_argument("-v", "--verbose", action="store_true", help="log membership changes")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Play one run; 0 when it completed, non-zero otherwise."""
    install_signal_handlers()
    world: World | None = None
    try:
        args = parse_args(argv)
        scenario = load_case(args.case, overrides=parse_overrides(args.set)).to_dict()
        world = World(args, make_plan(scenario), scenario)
        return world.run()
    except SignalledError as exc:
        log(f"{exc}: stopping the swarm")
        if world is not None:
            world.stop(f"world interrupted ({exc})")
        return 128 + exc.signum
    except Exception:
        traceback.print_exc()
        if world is not None:
            world.stop("world failed")
        return 1
    finally:
        if world is not None:
            world.close()


if __name__ == "__main__":
    sys.exit(main())
