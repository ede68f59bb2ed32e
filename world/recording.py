"""Recording a run to MCAP with Foxglove schemas, and reading it back.

One tick becomes a few messages, all stamped with the simulation time (log and publish time, in
nanoseconds), so a recording of a deterministic run is itself deterministic:

- ``TOPIC_SCENE`` (``foxglove.SceneUpdate``): robots as spheres coloured by state, short trails,
  obstacles as cylinders with their safety circles, the goal with its radius and the arena's border;
- ``TOPIC_ROBOTS`` (JSON): per-robot positions, velocities, live flags, active tasks, monitor values and
  the writer's extras (deadline misses, data ages, ...), one array per quantity indexed by robot (Foxglove
  paths such as ``/nsb/robots.monitor.V[3]``);
- ``TOPIC_SWARM`` (JSON): the same quantities summarised over the live robots (counts, min and max);
- ``TOPIC_OBSTACLES`` (JSON): the obstacle set, at the first tick and whenever it changes;
- ``TOPIC_LOG`` (``foxglove.Log``, JSON): faults and events;
- ``PROTOCOL_TOPIC_PREFIX`` + key: raw protocol messages, msgpack, one channel per key.

The scenario and the task names go into a metadata record at the start of the file. Floats are JSON
numbers written with Python's shortest round-trip repr, so positions read back bit for bit; JSON has no
NaN or infinity, so non-finite values travel as the strings ``"nan"``, ``"inf"`` and ``"-inf"``.

The writer closes a chunk and flushes the file about every ``flush_interval_s`` of wall time: a writer
killed without warning leaves a file without a summary section that :func:`read_recording` still reads,
up to the last flush.
"""

from __future__ import annotations

import json
import math
import operator
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from functools import reduce
from os import PathLike
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import foxglove
import numpy as np
from foxglove.channels import SceneUpdateChannel
from foxglove.mcap import MCAPWriteOptions
from foxglove.messages import (
    Color,
    CylinderPrimitive,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC

TOPIC_SCENE = "/nsb/scene"
TOPIC_ROBOTS = "/nsb/robots"
TOPIC_SWARM = "/nsb/swarm"
TOPIC_OBSTACLES = "/nsb/obstacles"
TOPIC_LOG = "/nsb/log"
PROTOCOL_TOPIC_PREFIX = "/protocol/"
FRAME_ID = "world"
"""The 3D scene's only frame: the arena's plane, metres, z up."""

METADATA_NAME = "nsb-swarm"
RECORDING_FORMAT = "1"
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
"""Our level names and the values of foxglove.LogLevel."""

TRAIL_POINTS = 20
TRAIL_STRIDE = 5
"""The trail behind each robot: its current position and one position every ``TRAIL_STRIDE`` ticks
before, ``TRAIL_POINTS`` points in all (5 s at dt = 0.05 s)."""
DEFAULT_ROBOT_RADIUS_M = 2.0
"""Drawn size of a robot when the scenario gives no ``robots.radius``."""

_NS_PER_S = 1_000_000_000
_CIRCLE_POINTS = 48
_OBSTACLE_HEIGHT_M = 2.0
_LINE_PX = 2.0

_NUMBERS = {"type": "array", "items": {"type": ["number", "string"]}}
_FLAGS = {"type": "array", "items": {"type": "boolean"}}
_VALUES = {"type": "array", "items": {"type": ["number", "boolean", "string"]}}
_ROBOTS_SCHEMA = {
    "title": "nsb_swarm.RobotStates",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "t": {"type": "number", "description": "simulation time, s"},
        "x": _NUMBERS,
        "y": _NUMBERS,
        "vx": _NUMBERS,
        "vy": _NUMBERS,
        "live": _FLAGS,
        "active": {"type": "object", "additionalProperties": _FLAGS},
        "monitor": {"type": "object", "additionalProperties": _VALUES},
        "extras": {"type": "object", "additionalProperties": _VALUES},
    },
}
_SWARM_SCHEMA = {
    "title": "nsb_swarm.SwarmSummary",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "t": {"type": "number"},
        "live": {"type": "integer"},
        "active": {"type": "object", "additionalProperties": {"type": "integer"}},
        "monitor": {"type": "object"},
    },
}
_OBSTACLES_SCHEMA = {
    "title": "nsb_swarm.Obstacles",
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "t": {"type": "number"},
        "x": _NUMBERS,
        "y": _NUMBERS,
        "radius": _NUMBERS,
        "d_o": _NUMBERS,
    },
}
_LOG_SCHEMA = {
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "level": {"type": "integer"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer"},
    },
}
_NO_SCHEMA = foxglove.Schema(name="", encoding="", data=b"")
"""MCAP's 'no schema available': an empty schema encoding."""


# --- time and JSON values -------------------------------------------------------------------------


def nanoseconds(t: float) -> int:
    """Simulation time ``t`` in seconds as integer nanoseconds (MCAP log and publish time)."""
    return round(t * _NS_PER_S)


def _timestamp(t: float) -> Timestamp:
    sec, nsec = divmod(nanoseconds(t), _NS_PER_S)
    return Timestamp(sec, nsec)


def json_values(values: np.ndarray) -> list:
    """A 1-D array as a JSON-ready list: non-finite floats become ``"nan"``, ``"inf"`` or ``"-inf"``."""
    values = np.asarray(values)
    listed = values.tolist()
    if values.dtype.kind != "f" or np.isfinite(values).all():
        return listed
    return [v if math.isfinite(v) else str(v) for v in listed]


_to_float = np.frompyfunc(float, 1, 1)


def array_from_json(rows: list) -> np.ndarray:
    """Inverse of :func:`json_values` over a list of rows (or one row): floats exactly, bools as bool."""
    array = np.array(rows)
    if array.dtype.kind != "U":
        return array
    return _to_float(np.array(rows, dtype=object)).astype(np.float64)


def _json_bytes(message: Mapping[str, Any]) -> bytes:
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


def _plain(value: Any) -> Any:
    """``json.dumps`` fallback that lets scenarios hold numpy arrays and scalars."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# --- tick content (pure) --------------------------------------------------------------------------


def robot_states_message(
    tick: int,
    t: float,
    positions: np.ndarray,
    velocities: np.ndarray,
    active: np.ndarray,
    task_names: tuple[str, ...],
    monitor: Mapping[str, np.ndarray],
    live: np.ndarray,
    extras: Mapping[str, np.ndarray] | None = None,
) -> dict:
    """The ``TOPIC_ROBOTS`` message of one tick: one array per quantity, indexed by robot.

    Args:
        tick: tick number.
        t: simulation time, seconds.
        positions: (N, 2) positions, metres.
        velocities: (N, 2) velocities, m/s.
        active: (N, T) bool, task j of ``task_names`` in robot i's stack this tick.
        task_names: names of the T task columns.
        monitor: monitor values, each (N,).
        live: (N,) bool.
        extras: further per-robot values, each (N,) of bool, int or float; the key is left out when
            there are none.
    """
    message = {
        "tick": int(tick),
        "t": float(t),
        "x": json_values(positions[:, 0]),
        "y": json_values(positions[:, 1]),
        "vx": json_values(velocities[:, 0]),
        "vy": json_values(velocities[:, 1]),
        "live": live.tolist(),
        "active": {name: active[:, j].tolist() for j, name in enumerate(task_names)},
        "monitor": {key: json_values(value) for key, value in monitor.items()},
    }
    if extras:
        message["extras"] = {key: json_values(value) for key, value in extras.items()}
    return message


def _summarise(values: np.ndarray) -> int | dict:
    """Flags are counted; numbers give their finite min and max (None when there is none)."""
    if values.dtype.kind == "b":
        return int(values.sum())
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"min": None, "max": None}
    return {"min": float(finite.min()), "max": float(finite.max())}


def swarm_summary_message(
    tick: int,
    t: float,
    active: np.ndarray,
    task_names: tuple[str, ...],
    monitor: Mapping[str, np.ndarray],
    live: np.ndarray,
) -> dict:
    """The ``TOPIC_SWARM`` message of one tick: live count, active-task counts, monitor summaries.

    Only live robots count. A flag (e.g. ``stalled``) gives the number of robots raising it, a number
    (e.g. ``V``) its ``min`` and ``max``. Arguments as in :func:`robot_states_message`.
    """
    return {
        "tick": int(tick),
        "t": float(t),
        "live": int(live.sum()),
        "active": {name: int(active[live, j].sum()) for j, name in enumerate(task_names)},
        "monitor": {key: _summarise(np.asarray(value)[live]) for key, value in monitor.items()},
    }


@dataclass(frozen=True)
class ObstacleSet:
    """Obstacles as recorded: in force from ``tick`` on.

    Attributes:
        tick: first tick this set applies to.
        centres: (K, 2) centres, metres.
        radii: (K,) body radii, metres.
        d_o: (K,) safety distances from the centres, metres (eq. 8).
    """

    tick: int
    centres: np.ndarray
    radii: np.ndarray
    d_o: np.ndarray

    def same_as(self, centres: np.ndarray, radii: np.ndarray, d_o: np.ndarray) -> bool:
        """True when the given arrays equal this set's."""
        return (
            np.array_equal(self.centres, centres)
            and np.array_equal(self.radii, radii)
            and np.array_equal(self.d_o, d_o)
        )


def obstacles_message(t: float, obstacles: ObstacleSet) -> dict:
    """The ``TOPIC_OBSTACLES`` message announcing ``obstacles`` at simulation time ``t`` (seconds)."""
    return {
        "tick": int(obstacles.tick),
        "t": float(t),
        "x": json_values(obstacles.centres[:, 0]),
        "y": json_values(obstacles.centres[:, 1]),
        "radius": json_values(obstacles.radii),
        "d_o": json_values(obstacles.d_o),
    }


def _obstacles_from_scenario(scenario: Mapping[str, Any]) -> ObstacleSet:
    spec = scenario.get("obstacles", {})
    centres = np.asarray(spec.get("centres", []), dtype=np.float64).reshape(-1, 2)
    radii = np.asarray(spec.get("radii", []), dtype=np.float64).reshape(-1)
    d_o = np.asarray(spec.get("d_o", []), dtype=np.float64).reshape(-1)
    return ObstacleSet(tick=0, centres=centres, radii=radii, d_o=d_o)


# --- the 3D scene (pure) --------------------------------------------------------------------------

_STATE_RGB = {
    "moving": (0.25, 0.55, 1.0),
    "avoiding": (1.0, 0.85, 0.2),
    "singular": (0.85, 0.3, 0.9),
    "stalled": (1.0, 0.4, 0.1),
    "dead": (0.5, 0.5, 0.5),
}
_ROBOT_COLOURS = {state: Color(r=r, g=g, b=b, a=1.0) for state, (r, g, b) in _STATE_RGB.items()}
_TRAIL_COLOURS = {state: Color(r=r, g=g, b=b, a=0.4) for state, (r, g, b) in _STATE_RGB.items()}
_OBSTACLE_COLOUR = Color(r=0.55, g=0.35, b=0.25, a=1.0)
_SAFETY_COLOUR = Color(r=1.0, g=0.3, b=0.3, a=0.8)
_GOAL_COLOUR = Color(r=0.2, g=0.85, b=0.3, a=0.35)
_GOAL_EDGE_COLOUR = Color(r=0.2, g=0.85, b=0.3, a=1.0)
_ARENA_COLOUR = Color(r=0.8, g=0.8, b=0.8, a=1.0)


def robot_states(
    active: np.ndarray, task_names: tuple[str, ...], monitor: Mapping[str, np.ndarray], live: np.ndarray
) -> list[str]:
    """Each robot's display state, the first that applies of: dead, stalled, singular, avoiding, moving.

    ``stalled`` and ``singular`` are the monitor's flags of those names; ``avoiding`` means the obstacle
    task is in the robot's stack this tick.
    """
    n = live.shape[0]
    no = np.zeros(n, dtype=bool)
    avoiding = active[:, task_names.index("obstacle")] if "obstacle" in task_names else no
    conditions = [
        ~live,
        np.asarray(monitor.get("stalled", no), dtype=bool),
        np.asarray(monitor.get("singular", no), dtype=bool),
        avoiding,
    ]
    return np.select(conditions, ["dead", "stalled", "singular", "avoiding"], "moving").tolist()


def _point(x: float, y: float) -> Point3:
    return Point3(x=float(x), y=float(y), z=0.0)


def _circle(centre: np.ndarray, radius: float, colour: Color) -> LinePrimitive:
    angles = np.linspace(0.0, 2.0 * np.pi, _CIRCLE_POINTS, endpoint=False)
    points = [_point(*(centre + radius * np.array([np.cos(a), np.sin(a)]))) for a in angles]
    return LinePrimitive(
        type=LinePrimitiveLineType.LineLoop,
        points=points,
        thickness=_LINE_PX,
        scale_invariant=True,
        color=colour,
    )


def _at(x: float, y: float, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=float(x), y=float(y), z=z))


def obstacle_entity(obstacles: ObstacleSet) -> SceneEntity:
    """Obstacles as cylinders of their body radius, each with its safety circle of radius d_o."""
    cylinders = [
        CylinderPrimitive(
            pose=_at(c[0], c[1], _OBSTACLE_HEIGHT_M / 2),
            size=Vector3(x=2 * r, y=2 * r, z=_OBSTACLE_HEIGHT_M),
            bottom_scale=1.0,
            top_scale=1.0,
            color=_OBSTACLE_COLOUR,
        )
        for c, r in zip(obstacles.centres, obstacles.radii, strict=True)
    ]
    circles = [_circle(c, d, _SAFETY_COLOUR) for c, d in zip(obstacles.centres, obstacles.d_o, strict=True)]
    return SceneEntity(frame_id=FRAME_ID, id="obstacles", cylinders=cylinders, lines=circles)


def goal_and_arena_entities(scenario: Mapping[str, Any]) -> list[SceneEntity]:
    """The goal (a flat disc of its radius with its rim) and the arena's border, from the scenario."""
    goal = np.asarray(scenario["goal"]["position"], dtype=np.float64)
    radius = float(scenario["goal"]["radius"])
    disc = CylinderPrimitive(
        pose=_at(goal[0], goal[1]),
        size=Vector3(x=2 * radius, y=2 * radius, z=0.05),
        bottom_scale=1.0,
        top_scale=1.0,
        color=_GOAL_COLOUR,
    )
    width, height = scenario["arena"]["size"]
    border = LinePrimitive(
        type=LinePrimitiveLineType.LineLoop,
        points=[_point(0, 0), _point(width, 0), _point(width, height), _point(0, height)],
        thickness=_LINE_PX,
        scale_invariant=True,
        color=_ARENA_COLOUR,
    )
    return [
        SceneEntity(
            frame_id=FRAME_ID, id="goal", cylinders=[disc], lines=[_circle(goal, radius, _GOAL_EDGE_COLOUR)]
        ),
        SceneEntity(frame_id=FRAME_ID, id="arena", lines=[border]),
    ]


def robot_entity(
    i: int, position: np.ndarray, trail: list[Point3], state: str, diameter: float, stamp: Timestamp
) -> SceneEntity:
    """Robot ``i``: a sphere of ``diameter`` metres at ``position`` (metres), and its recent trail."""
    body = SpherePrimitive(
        pose=_at(position[0], position[1]),
        size=Vector3(x=diameter, y=diameter, z=diameter),
        color=_ROBOT_COLOURS[state],
    )
    line = LinePrimitive(points=trail, thickness=_LINE_PX, scale_invariant=True, color=_TRAIL_COLOURS[state])
    return SceneEntity(
        timestamp=stamp,
        frame_id=FRAME_ID,
        id=f"robot/{i}",
        metadata=[KeyValuePair(key="state", value=state)],
        spheres=[body],
        lines=[line],
    )


# --- writing (thin shells over foxglove channels) -------------------------------------------------

_Publisher = TypeVar("_Publisher", bound="SwarmPublisher")


class SwarmPublisher:
    """Publishes the per-tick Foxglove messages of a swarm on one foxglove ``Context``.

    The sinks attached to that context (an MCAP file, a WebSocket server) receive the messages; a
    message whose channel has no sink is not even built. Obstacles may change during a run (a departed
    robot's body becomes one): each change is announced on ``TOPIC_OBSTACLES`` and redrawn.

    Args:
        context: the foxglove context to create the channels on.
        scenario: the scenario (see :class:`RunRecorder`).
        task_names: names of the columns of ``active``, in order.
        min_period_s: wall-clock seconds between two published ticks; ticks in between only extend
            the trails. 0 publishes every tick.
    """

    def __init__(
        self,
        context: foxglove.Context,
        scenario: Mapping[str, Any],
        task_names: tuple[str, ...],
        min_period_s: float = 0.0,
    ) -> None:
        # The channels and sinks hold the context weakly: dropping it would silently unregister them.
        self._context = context
        self._task_names = tuple(task_names)
        self._robot_radius = float(scenario.get("robots", {}).get("radius", DEFAULT_ROBOT_RADIUS_M))
        self._static = goal_and_arena_entities(scenario)
        self._set_obstacles(_obstacles_from_scenario(scenario))
        self._trail: deque[list[Point3]] = deque(maxlen=TRAIL_POINTS)
        self._ticks_seen = 0
        self._min_period_s = min_period_s
        self._last_publish = -math.inf
        self.last_tick: int | None = None
        """The last tick written (None before the first)."""
        self._scene = SceneUpdateChannel(TOPIC_SCENE, context=context)
        self._robots = foxglove.Channel(TOPIC_ROBOTS, schema=_ROBOTS_SCHEMA, context=context)
        self._swarm = foxglove.Channel(TOPIC_SWARM, schema=_SWARM_SCHEMA, context=context)
        self._obstacle_channel = foxglove.Channel(TOPIC_OBSTACLES, schema=_OBSTACLES_SCHEMA, context=context)
        self._log = foxglove.Channel(TOPIC_LOG, schema=_LOG_SCHEMA, context=context)
        self._channels: list[Any] = [
            self._scene,
            self._robots,
            self._swarm,
            self._obstacle_channel,
            self._log,
        ]

    def write_tick(
        self,
        tick: int,
        t: float,
        positions: np.ndarray,
        velocities: np.ndarray,
        active: np.ndarray,
        monitor: Mapping[str, np.ndarray],
        live: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
        d_o: np.ndarray | None = None,
        radii: np.ndarray | None = None,
        extras: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """Publish one tick.

        Args:
            tick: tick number.
            t: simulation time, seconds (the messages' log time).
            positions: (N, 2) robot positions, metres.
            velocities: (N, 2) robot velocities, m/s.
            active: (N, T) bool, task j of ``task_names`` in robot i's stack.
            monitor: the runtime monitor's values per robot, each (N,) (e.g. ``V``, ``independence``,
                ``singular``, ``stalled``, ``sigma_o``).
            live: (N,) bool, robots still in the swarm; None when all are.
            obstacles: (K, 2) obstacle centres in metres when the set may have changed, else None.
            d_o: (K,) safety distances in metres; required with ``obstacles``.
            radii: (K,) body radii in metres; None keeps the radii of the first obstacles and gives
                any added one a robot's body radius (a departed robot).
            extras: further per-robot values, each (N,) (e.g. the world's ``deadline_miss`` and
                ``data_age``); give the same names every tick.
        """
        positions = np.asarray(positions, dtype=np.float64)
        live = np.ones(positions.shape[0], dtype=bool) if live is None else np.asarray(live, dtype=bool)
        active = np.asarray(active, dtype=bool)
        self.last_tick = tick
        self._extend_trail(positions)
        if obstacles is not None:
            self._update_obstacles(tick, obstacles, d_o, radii)
        now = time.monotonic()
        if now - self._last_publish >= self._min_period_s and self._has_subscribers():
            self._last_publish = now
            self._publish(tick, t, positions, np.asarray(velocities), active, monitor, live, extras)
        self._after_write()

    def log(self, t: float, text: str, level: str = "info", name: str = "world") -> None:
        """Publish an event or fault as a foxglove Log message.

        Args:
            t: simulation time, seconds.
            text: the message.
            level: one of ``LOG_LEVELS`` (debug, info, warning, error, fatal).
            name: the process or component reporting it.
        """
        if level not in LOG_LEVELS:
            raise ValueError(f"unknown log level {level!r}; expected one of {sorted(LOG_LEVELS)}")
        stamp = _timestamp(t)
        message = {
            "timestamp": {"sec": stamp.sec, "nsec": stamp.nsec},
            "level": LOG_LEVELS[level],
            "message": text,
            "name": name,
            "file": "",
            "line": 0,
        }
        self._log.log(_json_bytes(message), log_time=nanoseconds(t))
        self._after_write()

    def close(self) -> None:
        """Close the channels (sinks stop receiving them)."""
        for channel in self._channels:
            channel.close()

    def __enter__(self: _Publisher) -> _Publisher:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _after_write(self) -> None:
        """Called after every write; sinks that need housekeeping (flushing) override it."""

    def _has_subscribers(self) -> bool:
        tick_channels = (self._scene, self._robots, self._swarm, self._obstacle_channel)
        return any(channel.has_sinks() for channel in tick_channels)

    def _publish(
        self,
        tick: int,
        t: float,
        positions: np.ndarray,
        velocities: np.ndarray,
        active: np.ndarray,
        monitor: Mapping[str, np.ndarray],
        live: np.ndarray,
        extras: Mapping[str, np.ndarray] | None,
    ) -> None:
        log_time = nanoseconds(t)
        self._announce_obstacles(t, log_time)
        if self._robots.has_sinks():
            message = robot_states_message(
                tick, t, positions, velocities, active, self._task_names, monitor, live, extras
            )
            self._robots.log(_json_bytes(message), log_time=log_time)
        if self._swarm.has_sinks():
            summary = swarm_summary_message(tick, t, active, self._task_names, monitor, live)
            self._swarm.log(_json_bytes(summary), log_time=log_time)
        if self._scene.has_sinks():
            self._scene.log(self._scene_update(t, positions, active, monitor, live), log_time=log_time)

    def _extend_trail(self, positions: np.ndarray) -> None:
        """The trail's newest point follows the robot; every ``TRAIL_STRIDE`` ticks it is left behind."""
        current = [_point(x, y) for x, y in positions.tolist()]
        if self._ticks_seen % TRAIL_STRIDE == 0:
            self._trail.append(current)
        else:
            self._trail[-1] = current
        self._ticks_seen += 1

    def _set_obstacles(self, obstacles: ObstacleSet) -> None:
        self._obstacles = obstacles
        self._obstacle_entity = obstacle_entity(obstacles)
        self._obstacles_announced = False

    def _update_obstacles(
        self, tick: int, obstacles: np.ndarray, d_o: np.ndarray | None, radii: np.ndarray | None
    ) -> None:
        if d_o is None:
            raise ValueError("obstacles given without their safety distances d_o")
        centres = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
        d_o = np.asarray(d_o, dtype=np.float64).reshape(-1)
        if radii is None:
            known = self._obstacles.radii[: len(centres)]
            radii = np.concatenate([known, np.full(len(centres) - len(known), self._robot_radius)])
        radii = np.asarray(radii, dtype=np.float64).reshape(-1)
        if not self._obstacles.same_as(centres, radii, d_o):
            self._set_obstacles(ObstacleSet(tick=tick, centres=centres.copy(), radii=radii, d_o=d_o.copy()))

    def _announce_obstacles(self, t: float, log_time: int) -> None:
        if self._obstacles_announced or not self._obstacle_channel.has_sinks():
            return
        self._obstacle_channel.log(_json_bytes(obstacles_message(t, self._obstacles)), log_time=log_time)
        self._obstacles_announced = True

    def _scene_update(
        self,
        t: float,
        positions: np.ndarray,
        active: np.ndarray,
        monitor: Mapping[str, np.ndarray],
        live: np.ndarray,
    ) -> SceneUpdate:
        stamp = _timestamp(t)
        states = robot_states(active, self._task_names, monitor, live)
        diameter = 2.0 * self._robot_radius
        robots = [
            robot_entity(i, positions[i], [points[i] for points in self._trail], state, diameter, stamp)
            for i, state in enumerate(states)
        ]
        return SceneUpdate(entities=[*self._static, self._obstacle_entity, *robots])


class RunRecorder(SwarmPublisher):
    """Records a run, tick by tick, to an MCAP file (see the module's docstring for the content).

    Chunks are closed and the file flushed about every ``flush_interval_s`` of wall time, checked at
    every write: a writer killed without warning leaves a readable file up to its last flush.

    Args:
        path: the MCAP file to write; an existing file is replaced.
        scenario: plain data with at least ``obstacles`` (``centres`` [[x, y], ...], ``radii``,
            ``d_o``, metres), ``goal`` (``position`` [x, y], ``radius``, metres), ``arena``
            (``size`` [width, height], metres, from the origin) and ``robots`` (``count``, and
            optionally ``radius`` in metres); recorded whole. numpy arrays are recorded as lists.
        task_names: names of the columns of ``active``, in order.
        flush_interval_s: wall-clock seconds between flushes.
    """

    def __init__(
        self,
        path: str | PathLike[str],
        scenario: Mapping[str, Any],
        task_names: tuple[str, ...],
        flush_interval_s: float = 1.0,
    ) -> None:
        context = foxglove.Context()
        self._writer = foxglove.open_mcap(
            Path(path),
            allow_overwrite=True,
            context=context,
            # Single-threaded compression keeps the tick loop's cores free.
            writer_options=MCAPWriteOptions(compression_threads=0),
        )
        self._writer.write_metadata(
            METADATA_NAME,
            {
                "format": RECORDING_FORMAT,
                "scenario": json.dumps(scenario, default=_plain),
                "task_names": json.dumps(list(task_names)),
            },
        )
        super().__init__(context, scenario, task_names)
        self._protocol: dict[str, foxglove.Channel] = {}
        self._flush_interval_s = flush_interval_s
        self._closed = False
        self.last_flushed_tick: int | None = None
        """The last tick already on disk (None before the first flush after a tick)."""
        self.flush()

    def write_protocol(self, topic: str, payload: bytes, t: float) -> None:
        """Record one raw protocol message (msgpack) on its own channel.

        Args:
            topic: the message's key; recorded under ``PROTOCOL_TOPIC_PREFIX + topic``.
            payload: the encoded message, as sent.
            t: simulation time, seconds.
        """
        channel = self._protocol.get(topic)
        if channel is None:
            channel = foxglove.Channel(
                PROTOCOL_TOPIC_PREFIX + topic,
                message_encoding="msgpack",
                schema=_NO_SCHEMA,
                context=self._context,
            )
            self._protocol[topic] = channel
            self._channels.append(channel)
        channel.log(payload, log_time=nanoseconds(t))
        self._after_write()

    def flush(self) -> None:
        """Close the current chunk and push everything written so far to the file."""
        self._writer.flush()
        self._last_flush = time.monotonic()
        self.last_flushed_tick = self.last_tick

    def close(self) -> None:
        """Finish the file (summary and footer). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._writer.close()
        super().close()

    def _after_write(self) -> None:
        if time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()


# --- reading --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LogEntry:
    """One recorded log message: simulation time ``t`` (s), ``level`` name, reporter ``name``, ``text``."""

    t: float
    level: str
    name: str
    text: str


@dataclass(frozen=True)
class Recording:
    """Everything :func:`read_recording` recovers from an MCAP file; S recorded ticks, N robots, T tasks.

    Attributes:
        scenario: the scenario as recorded.
        task_names: names of the T columns of ``active``.
        ticks: (S,) tick numbers.
        times: (S,) simulation times, seconds.
        positions: (S, N, 2) positions, metres, exactly as written.
        velocities: (S, N, 2) velocities, m/s.
        active: (S, N, T) bool, tasks in each robot's stack.
        live: (S, N) bool.
        monitor: the monitor's values, each (S, N).
        extras: the writer's further per-robot values, each (S, N).
        obstacles: the obstacle sets, in force from their ``tick`` on.
        logs: the log messages, in order.
        protocol_counts: number of protocol messages per key.
        complete: True when the writer closed the file (it has a footer), False when it was cut short.
    """

    scenario: dict
    task_names: tuple[str, ...]
    ticks: np.ndarray
    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    active: np.ndarray
    live: np.ndarray
    monitor: dict[str, np.ndarray]
    extras: dict[str, np.ndarray]
    obstacles: list[ObstacleSet]
    logs: list[LogEntry]
    protocol_counts: dict[str, int]
    complete: bool


class _WholeReads:
    """A binary file whose short reads raise EndOfFile, so a record cut by a torn tail is never half-read."""

    def __init__(self, file: Any) -> None:
        self._file = file

    def read(self, size: int) -> bytes:
        data = self._file.read(size)
        if len(data) < size:
            raise EndOfFile()
        return data


@dataclass
class _Contents:
    metadata: dict[str, dict[str, str]]
    messages: dict[str, list[tuple[int, bytes]]]
    protocol_counts: dict[str, int]
    complete: bool = False


_READ_TOPICS = (TOPIC_ROBOTS, TOPIC_OBSTACLES, TOPIC_LOG)


def _read_contents(file: Any) -> _Contents:
    """Every record up to the footer or, in a file cut short, up to the last whole record."""
    contents = _Contents(metadata={}, messages={topic: [] for topic in _READ_TOPICS}, protocol_counts={})
    topics: dict[int, str] = {}
    try:
        for record in StreamReader(_WholeReads(file)).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message):
                _file_message(contents, topics[record.channel_id], record)
            elif isinstance(record, Metadata):
                contents.metadata[record.name] = record.metadata
            elif isinstance(record, Footer):
                contents.complete = True
    except McapError:
        if not contents.metadata:
            raise
    return contents


def _file_message(contents: _Contents, topic: str, message: Message) -> None:
    if topic in contents.messages:
        contents.messages[topic].append((message.log_time, message.data))
    elif topic.startswith(PROTOCOL_TOPIC_PREFIX):
        key = topic[len(PROTOCOL_TOPIC_PREFIX) :]
        contents.protocol_counts[key] = contents.protocol_counts.get(key, 0) + 1


def _decode_obstacles(message: dict) -> ObstacleSet:
    x, y = array_from_json(message["x"]), array_from_json(message["y"])
    return ObstacleSet(
        tick=message["tick"],
        centres=np.stack([x, y], axis=-1).astype(np.float64).reshape(-1, 2),
        radii=array_from_json(message["radius"]).astype(np.float64),
        d_o=array_from_json(message["d_o"]).astype(np.float64),
    )


def _decode_log(log_time: int, message: dict) -> LogEntry:
    levels = {value: name for name, value in LOG_LEVELS.items()}
    return LogEntry(
        t=log_time / _NS_PER_S, level=levels[message["level"]], name=message["name"], text=message["message"]
    )


def _column(ticks: list[dict], path: tuple[str, ...], n: int, dtype: type = np.float64) -> np.ndarray:
    """The (S, N) array of the field at ``path`` (keys into each message) over the S ticks."""
    rows = [reduce(operator.getitem, path, message) for message in ticks]
    return array_from_json(rows) if rows else np.zeros((0, n), dtype=dtype)


def _tick_arrays(ticks: list[dict], n: int, task_names: tuple[str, ...]) -> dict[str, Any]:
    """The per-tick fields of :class:`Recording` from the decoded ``TOPIC_ROBOTS`` messages."""
    active = [_column(ticks, ("active", name), n, bool) for name in task_names]
    return {
        "ticks": np.array([m["tick"] for m in ticks], dtype=np.int64),
        "times": np.array([m["t"] for m in ticks], dtype=np.float64),
        "positions": np.stack([_column(ticks, ("x",), n), _column(ticks, ("y",), n)], axis=-1),
        "velocities": np.stack([_column(ticks, ("vx",), n), _column(ticks, ("vy",), n)], axis=-1),
        "active": np.stack(active, axis=-1) if active else np.zeros((len(ticks), n, 0), dtype=bool),
        "live": _column(ticks, ("live",), n, bool),
        **{group: _group(ticks, group, n) for group in ("monitor", "extras")},
    }


def _group(ticks: list[dict], group: str, n: int) -> dict[str, np.ndarray]:
    """The (S, N) arrays of one group of named values (``monitor``, ``extras``); the first tick names them."""
    names = ticks[0].get(group, {}) if ticks else {}
    return {name: _column(ticks, (group, name), n) for name in names}


def read_recording(path: str | PathLike[str]) -> Recording:
    """Read a recording written by :class:`RunRecorder`, complete or cut short by a killed writer.

    Raises:
        ValueError: the file holds no recording of this format (or not even its metadata).
    """
    with open(path, "rb") as file:
        if file.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise ValueError(f"{path}: not a readable recording (not an MCAP file)")
        file.seek(0)
        try:
            contents = _read_contents(file)
        except McapError as error:
            why = str(error) or type(error).__name__  # some of the reader's errors say nothing
            raise ValueError(f"{path}: not a readable recording ({why})") from error
    header = contents.metadata.get(METADATA_NAME)
    if header is None or header.get("format") != RECORDING_FORMAT:
        raise ValueError(f"{path}: no {METADATA_NAME} recording of format {RECORDING_FORMAT}")
    scenario = json.loads(header["scenario"])
    task_names = tuple(json.loads(header["task_names"]))
    ticks = [json.loads(data) for _, data in contents.messages[TOPIC_ROBOTS]]
    return Recording(
        scenario=scenario,
        task_names=task_names,
        **_tick_arrays(ticks, int(scenario["robots"]["count"]), task_names),
        obstacles=[_decode_obstacles(json.loads(data)) for _, data in contents.messages[TOPIC_OBSTACLES]],
        logs=[_decode_log(log_time, json.loads(data)) for log_time, data in contents.messages[TOPIC_LOG]],
        protocol_counts=contents.protocol_counts,
        complete=contents.complete,
    )
