"""Fault schedules and experiment files: what goes wrong, when, to whom, and what must still hold.

A schedule is TOML (docs/FAULTS.md has the full reference)::

    seed = 7                      # random targets are drawn from numpy.random.default_rng(seed)

    [[fault]]
    at = 20.0                     # simulated time, s; or at_tick = 200
    duration = 10.0               # s, or duration_ticks = 100; omitted: until the final heal
    fault = "crash"               # a name of FAULTS
    targets = [3, 5]              # or "one", "random 3", "30%", "all", "world"
    params = { }                  # the fault's parameters, checked by name, type and range

    [heal]
    at = 150.0                    # every fault still active ends here (or at_tick); optional

Faults: process faults ``crash`` (SIGKILL), ``pause`` (SIGSTOP for the duration, then SIGCONT),
``leave`` (SIGTERM, a graceful exit) and ``restart`` {down_s} (SIGKILL, started again ``down_s`` later);
message faults ``drop`` {p}, ``delay`` {mean_s, jitter_s, distribution, fifo}, ``duplicate`` {p},
``reorder`` {window, p, max_hold_s}, ``corrupt`` {p, bytes, mode} (each also {streams, direction}; see
``protocol.faults``) and ``partition`` {groups, world_group, streams, direction}; sensing and actuation
faults ``pose_noise`` {sigma_m}, ``stuck_velocity`` {velocity}, ``bias_velocity`` {bias} and ``lie``
{offset}; ``world_crash`` {down_s}; and the kernel fault ``net_drop`` {p} (nftables, needs root; see
``deploy.netfaults``). Instantaneous faults (crash, leave, restart, world_crash) take no duration.

An experiment file wraps a scenario and a schedule: an ``[experiment]`` table (name, scenario, overrides,
stack, seeds, description), an ``[expect]`` table of invariants (safety, liveliness, data), then the
schedule's ``seed``, ``[[fault]]`` entries and ``[heal]``.

Errors are ``ScheduleError``s naming the file, the line, the entry (``fault[i]``, counted from 0 as in
the TOML array) and the reason. ``resolve`` turns a schedule into concrete ``FaultEvent``s for a swarm of
N robots: random targets are drawn in entry order from the seed, so the same seed gives the same targets.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import json
import math
import re
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nsb_swarm.agent.params import PRESETS
from nsb_swarm.protocol.faults import (
    DIRECTIONS,
    CorruptSpec,
    DelaySpec,
    DropSpec,
    DuplicateSpec,
    FaultSpecError,
    PartitionSpec,
    ReorderSpec,
    check_choice,
    check_integer,
    check_real,
    check_streams,
    first_tick,
)
from nsb_swarm.world.scenario import Scenario, ScenarioError, load_case, load_scenario

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised only on Python 3.10
    import tomli as tomllib


class ScheduleError(ValueError):
    """A schedule or experiment that cannot be used, with where and why.

    Attributes:
        file: the file the bad value came from.
        line: the 1-based line where it is written, or None when it is not written anywhere.
        where: what is wrong: ``fault[2]``, ``heal``, ``experiment.seeds``, ...
        reason: what is wrong, in words.
        entry: the index of the ``[[fault]]`` entry (from 0), or None outside the entries.
    """

    def __init__(
        self, file: str, line: int | None, where: str, reason: str, entry: int | None = None
    ) -> None:
        self.file, self.line, self.where, self.reason, self.entry = file, line, where, reason, entry
        at = file if line is None else f"{file}:{line}"
        super().__init__(f"{at}: {where}: {reason}")


# ---------------------------------------------------------------------------------------------------------
# Parameters of the faults that are not message faults (those are the FaultSpecs of protocol.faults).


def _vector(param: str, value: Any) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise FaultSpecError(param, f"expected [x, y], got {value!r}")
    return (check_real(param, value[0]), check_real(param, value[1]))


@dataclass(frozen=True)
class NoParams:
    """The parameters of crash, pause and leave: none."""


@dataclass(frozen=True)
class DownParams:
    """The parameters of restart and world_crash.

    Attributes:
        down_s: how long the process stays down before it is started again, seconds, >= 0.
    """

    down_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "down_s", check_real("down_s", self.down_s, 0.0))


@dataclass(frozen=True)
class PoseNoiseParams:
    """pose_noise: the robot's process adds zero-mean Gaussian noise to its own position, which it then
    believes (controls on) and publishes; the world still integrates the truth.

    Attributes:
        sigma_m: standard deviation per axis, metres, >= 0.
    """

    sigma_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "sigma_m", check_real("sigma_m", self.sigma_m, 0.0))


@dataclass(frozen=True)
class StuckVelocityParams:
    """stuck_velocity: the robot moves with this velocity whatever it commands.

    Attributes:
        velocity: (vx, vy), metres per second.
    """

    velocity: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "velocity", _vector("velocity", self.velocity))


@dataclass(frozen=True)
class BiasVelocityParams:
    """bias_velocity: this velocity is added to every command of the robot.

    Attributes:
        bias: (bx, by), metres per second.
    """

    bias: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "bias", _vector("bias", self.bias))


@dataclass(frozen=True)
class LieParams:
    """lie: the robot publishes its pose shifted by this offset (its neighbours are misled; the world
    still integrates the truth).

    Attributes:
        offset: (dx, dy), metres.
    """

    offset: tuple[float, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "offset", _vector("offset", self.offset))


@dataclass(frozen=True)
class NetDropParams:
    """net_drop: the kernel drops this fraction of the packets reaching the target's network namespace.

    Attributes:
        p: drop probability, in [0, 1].
    """

    p: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "p", check_real("p", self.p, 0.0, 1.0))


@dataclass(frozen=True)
class PartitionParams:
    """partition, as written: ``groups`` is a number (the targets, in id order, split into that many
    contiguous groups of near-equal size) or explicit lists of robot ids (then no ``targets``).

    Attributes:
        groups: a number >= 2, or two or more disjoint lists of robot ids.
        world_group: the index of the group the world belongs to; None leaves the world whole.
        streams: as for every message fault.
        direction: as for every message fault; default both.
    """

    groups: int | tuple[tuple[int, ...], ...]
    world_group: int | None = None
    streams: str | tuple[str, ...] = "all"
    direction: str = "both"

    def __post_init__(self) -> None:
        if isinstance(self.groups, (list, tuple)):
            object.__setattr__(self, "groups", PartitionSpec(groups=self.groups).groups)
        else:
            check_integer("groups", self.groups, 2)
        if self.world_group is not None:
            check_integer("world_group", self.world_group, 0)
            if self.world_group >= self.n_groups:
                raise FaultSpecError("world_group", f"{self.world_group} is not a group index")
        object.__setattr__(self, "streams", check_streams(self.streams))
        check_choice("direction", self.direction, DIRECTIONS)

    @property
    def n_groups(self) -> int:
        """How many groups the partition makes."""
        return self.groups if isinstance(self.groups, int) else len(self.groups)

    @property
    def explicit(self) -> bool:
        """Whether the groups are written out (rather than a number)."""
        return not isinstance(self.groups, int)

    def spec(self, targets: tuple[int, ...]) -> PartitionSpec:
        """The partition of ``targets`` (sorted ids) this describes."""
        groups = self.groups if self.explicit else tuple(map(tuple, np.array_split(targets, self.groups)))
        return PartitionSpec(
            groups=[[int(i) for i in g] for g in groups],
            world_group=self.world_group,
            streams=self.streams,
            direction=self.direction,
        )


@dataclass(frozen=True)
class FaultKind:
    """What the schedule knows about one fault name.

    Attributes:
        name: the fault's name in a schedule.
        category: ``"process"``, ``"message"``, ``"sensing"``, ``"world"`` or ``"kernel"``.
        params: the dataclass its ``params`` table is built into (and validated by).
        lasting: whether it lasts (takes a duration) or happens at an instant.
        targets: ``"robots"``, ``"world"`` or ``"any"`` (robots or the world).
        default_targets: the targets when none are written; None makes ``targets`` required.
    """

    name: str
    category: str
    params: type
    lasting: bool
    targets: str = "robots"
    default_targets: str | None = None


FAULTS: Mapping[str, FaultKind] = {
    kind.name: kind
    for kind in (
        FaultKind("crash", "process", NoParams, lasting=False),
        FaultKind("pause", "process", NoParams, lasting=True),
        FaultKind("leave", "process", NoParams, lasting=False),
        FaultKind("restart", "process", DownParams, lasting=False),
        FaultKind("drop", "message", DropSpec, lasting=True, targets="any"),
        FaultKind("delay", "message", DelaySpec, lasting=True, targets="any"),
        FaultKind("duplicate", "message", DuplicateSpec, lasting=True, targets="any"),
        FaultKind("reorder", "message", ReorderSpec, lasting=True, targets="any"),
        FaultKind("corrupt", "message", CorruptSpec, lasting=True, targets="any"),
        FaultKind("partition", "message", PartitionParams, lasting=True, default_targets="all"),
        FaultKind("pose_noise", "sensing", PoseNoiseParams, lasting=True),
        FaultKind("stuck_velocity", "sensing", StuckVelocityParams, lasting=True),
        FaultKind("bias_velocity", "sensing", BiasVelocityParams, lasting=True),
        FaultKind("lie", "sensing", LieParams, lasting=True),
        FaultKind(
            "world_crash", "world", DownParams, lasting=False, targets="world", default_targets="world"
        ),
        FaultKind("net_drop", "kernel", NetDropParams, lasting=True, targets="any"),
    )
}
"""Every fault a schedule may name."""


# ---------------------------------------------------------------------------------------------------------
# Times and targets.


@dataclass(frozen=True)
class When:
    """A time or a span as written: seconds of simulated time, or ticks.

    Attributes:
        value: the number written.
        unit: ``"s"`` or ``"tick"``.
    """

    value: float
    unit: str

    def seconds(self, dt: float | None) -> float | None:
        """In seconds; None for ticks when the step ``dt`` (seconds) is not known."""
        if self.unit == "s":
            return self.value
        return None if dt is None else self.value * dt


_RANDOM_RE = re.compile(r"^random\s+(\d+)$")
_PERCENT_RE = re.compile(r"^(\d+(?:\.\d+)?)\s*%$")


@dataclass(frozen=True)
class Targets:
    """Who a fault hits, as written.

    Attributes:
        kind: ``"ids"``, ``"random"`` (``count`` robots drawn), ``"percent"``, ``"all"`` or ``"world"``.
        ids: the robot ids of ``"ids"``.
        count: the number of robots of ``"random"``.
        percent: the share of the swarm of ``"percent"``, in (0, 100].
    """

    kind: str
    ids: tuple[int, ...] = ()
    count: int = 0
    percent: float = 0.0

    @classmethod
    def parse(cls, value: Any) -> Targets:
        """Read ``[3, 5]``, ``"one"``, ``"random 3"``, ``"30%"``, ``"all"`` or ``"world"``.

        Raises:
            ValueError: anything else, with the reason.
        """
        if isinstance(value, list):
            if not value or not all(type(i) is int for i in value):
                raise ValueError(f"a list of targets must hold robot ids (integers), got {value!r}")
            if len(set(value)) != len(value):
                raise ValueError(f"robot ids are listed twice in {value!r}")
            return cls("ids", ids=tuple(sorted(value)))
        if value in ("all", "world"):
            return cls(value)
        if value == "one":
            return cls("random", count=1)
        if isinstance(value, str) and (found := _RANDOM_RE.match(value)) and int(found.group(1)) >= 1:
            return cls("random", count=int(found.group(1)))
        if (
            isinstance(value, str)
            and (found := _PERCENT_RE.match(value))
            and 0 < float(found.group(1)) <= 100
        ):
            return cls("percent", percent=float(found.group(1)))
        raise ValueError(
            f"targets must be a list of robot ids, 'one', 'random K' (K >= 1), 'P%' (0 < P <= 100), "
            f"'all' or 'world', got {value!r}"
        )

    def draw(self, n_robots: int, rng: np.random.Generator) -> tuple[int, ...]:
        """The robot ids hit in a swarm of ``n_robots`` (empty for the world), sorted.

        A share is rounded to the nearest whole robot, and at least one.

        Raises:
            ValueError: ids outside 0..N-1, or more robots asked for than there are.
        """
        if self.kind == "world":
            return ()
        if self.kind == "all":
            return tuple(range(n_robots))
        if self.kind == "ids":
            outside = [i for i in self.ids if not 0 <= i < n_robots]
            if outside:
                raise ValueError(f"robot id(s) {outside} outside 0..{n_robots - 1}")
            return self.ids
        count = (
            self.count if self.kind == "random" else max(1, math.floor(self.percent * n_robots / 100 + 0.5))
        )
        if count > n_robots:
            raise ValueError(f"{count} robots asked for in a swarm of {n_robots}")
        return tuple(sorted(int(i) for i in rng.choice(n_robots, size=count, replace=False)))


# ---------------------------------------------------------------------------------------------------------
# The schedule as written, and resolved.


@dataclass(frozen=True)
class FaultEntry:
    """One ``[[fault]]`` entry, checked but not resolved.

    Attributes:
        index: its place in the file, from 0.
        kind: what the schedule knows about the fault.
        at: when it starts.
        duration: how long it lasts; None: until the final heal (lasting faults) or not applicable.
        targets: who it hits.
        params: the validated parameters (a ``protocol.faults`` spec for message faults except partition).
        lines: key -> line inside the entry; ``""`` is the ``[[fault]]`` header.
    """

    index: int
    kind: FaultKind
    at: When
    duration: When | None
    targets: Targets
    params: Any
    lines: Mapping[str, int] = field(default_factory=dict, compare=False)

    @property
    def fault(self) -> str:
        """The fault's name."""
        return self.kind.name

    def line(self, key: str = "") -> int | None:
        """The line of ``key`` in the entry, else of the nearest table written around it."""
        return _line_of(self.lines, key)


@dataclass(frozen=True)
class Schedule:
    """A checked schedule.

    Attributes:
        file: where it was read from.
        seed: the seed random targets are drawn from.
        entries: the ``[[fault]]`` entries in file order.
        heal: the final heal, or None (faults last to the end of the run).
        heal_line: the line of the heal's time.
    """

    file: str
    seed: int
    entries: tuple[FaultEntry, ...]
    heal: When | None = None
    heal_line: int | None = None


@dataclass(frozen=True)
class FaultEvent:
    """One fault made concrete for a swarm: when, whom, with what.

    Attributes:
        start_s: when it starts, seconds of simulated time.
        end_s: when it ends (the process restarts, the pause or message fault stops), seconds; None when
            it never ends (crash, leave, or a lasting fault with neither duration nor heal).
        fault: the fault's name.
        robot_ids: the robots hit, sorted; empty when the target is the world. A partition is applied by
            every process (each cuts its own side): these are the robots it splits.
        params: the validated parameters; for message faults the ``protocol.faults`` spec to activate.
        world: whether the world is the target.
        entry: the index of the entry it came from.
    """

    start_s: float
    end_s: float | None
    fault: str
    robot_ids: tuple[int, ...]
    params: Any
    world: bool = False
    entry: int = 0

    @property
    def fault_id(self) -> str:
        """An id unique within the schedule, for ``FaultyTransport.activate``: ``"<entry>-<fault>"``."""
        return f"{self.entry}-{self.fault}"

    @property
    def category(self) -> str:
        """The fault's category (``FaultKind.category``): process, message, sensing, world or kernel."""
        return FAULTS[self.fault].category


def parse_schedule(text: str, file: str = "<string>") -> Schedule:
    """Read a schedule from TOML text (``seed``, ``[[fault]]`` entries and ``[heal]`` only).

    Raises:
        ScheduleError: TOML syntax, or anything a schedule must not hold.
    """
    tree, lines = _read_toml(text, file)
    _check_keys(tree, {"seed", "fault", "heal"}, file, lines, "")
    return _schedule(tree, lines, file)


def load_schedule(path: str | Path) -> Schedule:
    """Read a schedule file; see ``parse_schedule``."""
    return parse_schedule(_read_text(path), str(path))


def resolve(
    schedule: Schedule, n_robots: int, seed: int | None = None, dt: float | None = None
) -> list[FaultEvent]:
    """The concrete fault events for a swarm of ``n_robots``, ordered by start time (then entry).

    Args:
        schedule: a checked schedule.
        n_robots: the swarm size N.
        seed: the seed random targets are drawn from (``numpy.random.default_rng``), in entry order;
            default the schedule's.
        dt: the scenario's step, seconds: needed when a time is written in ticks.

    Raises:
        ScheduleError: targets outside 0..N-1 (or more robots than N), a time in ticks without ``dt``,
            or a fault starting at or after the heal.
    """
    rng = np.random.default_rng(schedule.seed if seed is None else seed)
    heal_s = _heal_seconds(schedule, dt)
    events = [_event(schedule.file, entry, n_robots, rng, heal_s, dt) for entry in schedule.entries]
    return sorted(events, key=lambda event: (event.start_s, event.entry))


def _heal_seconds(schedule: Schedule, dt: float | None) -> float | None:
    if schedule.heal is None:
        return None
    heal_s = schedule.heal.seconds(dt)
    if heal_s is None:
        raise ScheduleError(schedule.file, schedule.heal_line, "heal", "at_tick needs the scenario's step dt")
    return heal_s


def _event(
    file: str, entry: FaultEntry, n: int, rng: np.random.Generator, heal_s: float | None, dt: float | None
) -> FaultEvent:
    def fail(key: str, reason: str) -> ScheduleError:
        return ScheduleError(file, entry.line(key), f"fault[{entry.index}]", reason, entry.index)

    start = entry.at.seconds(dt)
    if start is None:
        raise fail("at_tick", "at_tick needs the scenario's step dt")
    if heal_s is not None and start >= heal_s:
        raise fail(_time_key(entry.at, "at"), f"starts at {start} s, not before the heal at {heal_s} s")
    try:
        robot_ids = _robots(entry, n, rng)
    except ValueError as problem:
        raise fail("params" if _explicit_partition(entry) else "targets", str(problem)) from None
    span = entry.duration.seconds(dt) if entry.duration is not None else None
    if entry.duration is not None and span is None:
        raise fail("duration_ticks", "duration_ticks needs the scenario's step dt")
    params = entry.params.spec(robot_ids) if entry.fault == "partition" else entry.params
    return FaultEvent(
        start_s=start,
        end_s=_end(entry, start, span, heal_s),
        fault=entry.fault,
        robot_ids=robot_ids,
        params=params,
        world=entry.targets.kind == "world",
        entry=entry.index,
    )


def robot_events(events: Iterable[FaultEvent], robot_id: int) -> list[FaultEvent]:
    """The events robot ``robot_id``'s own process applies: the message and sensing faults that name it
    (a partition names every robot it splits)."""
    return [
        event
        for event in events
        if event.category in ("message", "sensing") and not event.world and robot_id in event.robot_ids
    ]


def world_events(events: Iterable[FaultEvent]) -> list[FaultEvent]:
    """The message faults the world's process applies: those that target the world, and every partition
    (the world cuts its side when ``world_group`` names one, and is left whole otherwise)."""
    return [
        event
        for event in events
        if event.category == "message" and (event.world or event.fault == "partition")
    ]


def _robots(entry: FaultEntry, n: int, rng: np.random.Generator) -> tuple[int, ...]:
    if _explicit_partition(entry):
        ids = tuple(sorted(i for group in entry.params.groups for i in group))
        return Targets("ids", ids=ids).draw(n, rng)
    robot_ids = entry.targets.draw(n, rng)
    if entry.fault == "partition" and len(robot_ids) < entry.params.n_groups:
        raise ValueError(f"{len(robot_ids)} robot(s) cannot make {entry.params.n_groups} groups")
    return robot_ids


def _explicit_partition(entry: FaultEntry) -> bool:
    return entry.fault == "partition" and entry.params.explicit


def _end(entry: FaultEntry, start: float, span: float | None, heal_s: float | None) -> float | None:
    """When the fault ends: after its duration (or downtime), but never after the heal."""
    if entry.kind.lasting:
        end = heal_s if span is None else start + span
    elif isinstance(entry.params, DownParams):
        end = start + entry.params.down_s
    else:
        return None
    return end if heal_s is None or end is None else min(end, heal_s)


# ---------------------------------------------------------------------------------------------------------
# The resolved schedule as JSON: the file ``agent --faults`` and ``world --faults`` read.

FAULTS_FILE = "<faults>"
"""How errors name a faults text read without a file name."""

_EVENT_KEYS = ("start_s", "end_s", "fault", "robot_ids", "params", "world", "entry")


def faults_to_json(events: Iterable[FaultEvent], seed: int) -> str:
    """The resolved schedule of one run as JSON text: ``{"seed": seed, "events": [...]}``.

    Each event is an object with the fields of ``FaultEvent``; its ``params`` are the fields of its
    parameter dataclass (for a partition, of its ``PartitionSpec``), tuples written as arrays.

    Args:
        events: the run's events (``resolve``), in order.
        seed: the run's seed: robot i's fault layer draws from ``numpy.random.default_rng([seed, i])``.
    """
    listed = [
        {
            "start_s": event.start_s,
            "end_s": event.end_s,
            "fault": event.fault,
            "robot_ids": list(event.robot_ids),
            "params": dataclasses.asdict(event.params),
            "world": event.world,
            "entry": event.entry,
        }
        for event in events
    ]
    return json.dumps({"seed": seed, "events": listed}, indent=2, allow_nan=False) + "\n"


def faults_from_json(text: str, file: str = FAULTS_FILE) -> tuple[int, list[FaultEvent]]:
    """Read what ``faults_to_json`` writes: the seed and the events, parameters validated again.

    Raises:
        ScheduleError: not JSON, not of this shape, an unknown fault, or a parameter refused (``where`` is
            ``events[i]`` for the i-th event).
    """
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise ScheduleError(file, error.lineno, "JSON", error.msg) from None
    if not isinstance(data, dict) or set(data) != {"seed", "events"}:
        raise ScheduleError(file, None, "faults", 'expected an object with exactly "seed" and "events"')
    seed = data["seed"]
    if type(seed) is not int or seed < 0:
        raise ScheduleError(file, None, "seed", f"expected a non-negative integer, got {seed!r}")
    if not isinstance(data["events"], list):
        raise ScheduleError(file, None, "events", "expected an array of events")
    return seed, [_event_from_json(raw, f"events[{i}]", file) for i, raw in enumerate(data["events"])]


def load_faults(path: str | Path) -> tuple[int, list[FaultEvent]]:
    """Read a faults file (see ``faults_from_json``)."""
    return faults_from_json(_read_text(path), str(path))


def _event_from_json(raw: Any, where: str, file: str) -> FaultEvent:
    def fail(reason: str) -> ScheduleError:
        return ScheduleError(file, None, where, reason)

    if not isinstance(raw, dict) or set(raw) != set(_EVENT_KEYS):
        raise fail(f"expected an object with exactly the keys {', '.join(_EVENT_KEYS)}")
    kind = FAULTS.get(raw["fault"])
    if kind is None:
        raise fail(f"unknown fault {raw['fault']!r}")
    times = [raw["start_s"]] + ([] if raw["end_s"] is None else [raw["end_s"]])
    if not all(_is_seconds(value) for value in times):
        raise fail("start_s and end_s must be non-negative numbers of seconds (end_s may be null)")
    ids = raw["robot_ids"]
    if not isinstance(ids, list) or not all(type(i) is int and i >= 0 for i in ids):
        raise fail(f"robot_ids: expected a list of robot ids, got {ids!r}")
    if not isinstance(raw["world"], bool) or type(raw["entry"]) is not int or raw["entry"] < 0:
        raise fail("world must be true or false and entry a non-negative integer")
    return FaultEvent(
        start_s=float(raw["start_s"]),
        end_s=None if raw["end_s"] is None else float(raw["end_s"]),
        fault=kind.name,
        robot_ids=tuple(ids),
        params=_params_from_json(kind, raw["params"], fail),
        world=raw["world"],
        entry=raw["entry"],
    )


def _is_seconds(value: Any) -> bool:
    number = not isinstance(value, bool) and isinstance(value, (int, float))
    return number and math.isfinite(value) and value >= 0


def _params_from_json(kind: FaultKind, raw: Any, fail: Callable[[str], ScheduleError]) -> Any:
    # A resolved partition carries the PartitionSpec of its groups, not the PartitionParams written.
    build = PartitionSpec if kind.name == "partition" else kind.params
    if not isinstance(raw, dict):
        raise fail(f"params: expected an object, got {raw!r}")
    try:
        return build(**raw)
    except TypeError as error:
        raise fail(f"params of {kind.name}: {error}") from None
    except FaultSpecError as problem:
        raise fail(f"param {problem.param}: {problem.reason}") from None


# ---------------------------------------------------------------------------------------------------------
# Reading the TOML.

_HEADER_RE = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\-\s\"]+?)\s*\]\]?\s*(#.*)?$")
_KEY_RE = re.compile(r"^\s*([A-Za-z0-9_\-\"]+(?:\s*\.\s*[A-Za-z0-9_\-\"]+)*)\s*=")
_TOML_LINE_RE = re.compile(r"at line (\d+)")
_ENTRY_KEYS = {"at", "at_tick", "duration", "duration_ticks", "fault", "targets", "params"}

_Fail = Callable[[str, str], ScheduleError]
"""Builds the error of one entry from the key at fault and the reason."""


def _dotted(text: str) -> str:
    return ".".join(part.strip().strip('"') for part in text.split("."))


def toml_lines(text: str) -> dict[str, int]:
    """Map every key and table header written in a TOML text to its 1-based line.

    Entries of an array of tables are numbered: the keys of the third ``[[fault]]`` are ``fault.2.<key>``
    (and a ``[fault.params]`` header under it is ``fault.2.params``).
    """
    lines: dict[str, int] = {}
    entries: Counter[str] = Counter()
    table = ""
    for number, raw in enumerate(text.splitlines(), start=1):
        if found := _HEADER_RE.match(raw):
            name = _dotted(found.group(2))
            head, _, rest = name.partition(".")
            if found.group(1) == "[[":
                table = f"{name}.{entries[name]}"
                entries[name] += 1
            else:
                table = f"{head}.{entries[head] - 1}.{rest}" if rest and entries[head] else name
            lines.setdefault(table, number)
        elif found := _KEY_RE.match(raw):
            key = _dotted(found.group(1))
            lines.setdefault(f"{table}.{key}" if table else key, number)
    return lines


def _read_text(path: str | Path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as error:
        raise ScheduleError(str(path), None, "file", f"cannot read: {error.strerror}") from None


def _read_toml(text: str, file: str) -> tuple[dict[str, Any], dict[str, int]]:
    try:
        tree = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        found = _TOML_LINE_RE.search(str(error))
        raise ScheduleError(file, int(found.group(1)) if found else None, "TOML", str(error)) from None
    return tree, toml_lines(text)


def _check_keys(
    table: Mapping[str, Any], known: set[str], file: str, lines: Mapping[str, int], prefix: str
) -> None:
    for key in table:
        if key not in known:
            dotted = f"{prefix}{key}"
            raise ScheduleError(file, lines.get(dotted), dotted, f"unknown key{_suggest(key, known)}")


def _suggest(name: str, known: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` for the known name closest to ``name``, or nothing."""
    close = difflib.get_close_matches(str(name), sorted(known), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def _schedule(tree: Mapping[str, Any], lines: Mapping[str, int], file: str) -> Schedule:
    seed = tree.get("seed", 0)
    if type(seed) is not int or seed < 0:
        raise ScheduleError(file, lines.get("seed"), "seed", f"expected a non-negative integer, got {seed!r}")
    raw_entries = tree.get("fault", [])
    if not isinstance(raw_entries, list):
        raise ScheduleError(file, lines.get("fault"), "fault", "write each fault as a [[fault]] table")
    heal, heal_line = _heal(tree, lines, file)
    entries = tuple(
        _entry(raw, index, _entry_lines(lines, index), file) for index, raw in enumerate(raw_entries)
    )
    for entry in entries:
        _check_before_heal(entry, heal, file)
    return Schedule(file, seed, entries, heal, heal_line)


def _line_of(lines: Mapping[str, int], key: str) -> int | None:
    """The line of the dotted ``key``, else of its nearest enclosing key written (keys inside an inline
    table are not tracked), else of the header ``""``."""
    parts = key.split(".") if key else []
    for depth in range(len(parts), 0, -1):
        line = lines.get(".".join(parts[:depth]))
        if line is not None:
            return line
    return lines.get("")


def _entry_lines(lines: Mapping[str, int], index: int) -> dict[str, int]:
    prefix = f"fault.{index}"
    found = {key[len(prefix) + 1 :]: line for key, line in lines.items() if key.startswith(prefix + ".")}
    if prefix in lines:
        found[""] = lines[prefix]
    return found


def _heal(tree: Mapping[str, Any], lines: Mapping[str, int], file: str) -> tuple[When | None, int | None]:
    if "heal" not in tree:
        return None, None
    table = tree["heal"]
    if not isinstance(table, dict):
        raise ScheduleError(file, lines.get("heal"), "heal", "expected a [heal] table")
    _check_keys(table, {"at", "at_tick"}, file, lines, "heal.")
    try:
        when = _when(table, "at", "at_tick", required=True)
    except ValueError as problem:
        raise ScheduleError(file, lines.get("heal.at", lines.get("heal")), "heal", str(problem)) from None
    return when, lines.get(f"heal.{_time_key(when, 'at')}", lines.get("heal"))


def _time_key(when: When, seconds_key: str) -> str:
    return seconds_key if when.unit == "s" else {"at": "at_tick", "duration": "duration_ticks"}[seconds_key]


def _when(table: Mapping[str, Any], seconds_key: str, ticks_key: str, required: bool) -> When | None:
    """A time written as seconds or as ticks (exactly one of the two keys)."""
    given = [key for key in (seconds_key, ticks_key) if key in table]
    if len(given) == 2:
        raise ValueError(f"write {seconds_key} or {ticks_key}, not both")
    if not given:
        if required:
            raise ValueError(f"missing key {seconds_key!r} (or {ticks_key!r})")
        return None
    key = given[0]
    value = table[key]
    if key == ticks_key and type(value) is not int:
        raise ValueError(f"{key}: expected a whole number of ticks, got {value!r}")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{key}: expected a number of seconds, got {value!r}")
    if value < 0:
        noun = "duration" if seconds_key == "duration" else "time"
        raise ValueError(f"{key}: negative {noun} {value}")
    return When(float(value), "s" if key == seconds_key else "tick")


def _entry(raw: Any, index: int, lines: Mapping[str, int], file: str) -> FaultEntry:
    where = f"fault[{index}]"

    def fail(key: str, reason: str) -> ScheduleError:
        return ScheduleError(file, _line_of(lines, key), where, reason, index)

    if not isinstance(raw, dict):
        raise fail("", "expected a [[fault]] table")
    for key in raw:
        if key not in _ENTRY_KEYS:
            raise fail(key, f"unknown key {key!r}{_suggest(key, _ENTRY_KEYS)}")
    kind = _kind(raw, fail)
    at = _entry_time(raw, "at", "at_tick", True, fail)
    duration = _entry_time(raw, "duration", "duration_ticks", False, fail)
    if duration is not None and not kind.lasting:
        raise fail(_time_key(duration, "duration"), f"{kind.name} is instantaneous: it takes no duration")
    params = _params(kind, raw.get("params", {}), fail)
    targets = _targets(kind, raw, params, fail)
    return FaultEntry(index, kind, at, duration, targets, params, dict(lines))


def _entry_time(
    raw: Mapping[str, Any], seconds_key: str, ticks_key: str, required: bool, fail: _Fail
) -> When | None:
    try:
        return _when(raw, seconds_key, ticks_key, required)
    except ValueError as problem:
        raise fail(ticks_key if ticks_key in raw else seconds_key, str(problem)) from None


def _kind(raw: Mapping[str, Any], fail: _Fail) -> FaultKind:
    if "fault" not in raw:
        raise fail("", "missing key 'fault'")
    name = raw["fault"]
    if name not in FAULTS:
        hint = _suggest(name, FAULTS) or f"; faults are {', '.join(FAULTS)}"
        raise fail("fault", f"unknown fault {name!r}{hint}")
    return FAULTS[name]


def _params(kind: FaultKind, raw: Any, fail: _Fail) -> Any:
    """Build the fault's parameter dataclass, refusing unknown, missing and invalid parameters."""
    if not isinstance(raw, dict):
        raise fail("params", f"params: expected a table, got {raw!r}")
    fields = {f.name: f for f in dataclasses.fields(kind.params)}
    for name in raw:
        if name not in fields:
            known = ", ".join(fields) or "none"
            raise fail(f"params.{name}", f"unknown param {name!r} for {kind.name} (its params: {known})")
    for name, spec in fields.items():
        required = spec.default is dataclasses.MISSING and spec.default_factory is dataclasses.MISSING
        if required and name not in raw:
            raise fail("params", f"missing param {name!r} for {kind.name}")
    try:
        return kind.params(**raw)
    except FaultSpecError as problem:
        raise fail(f"params.{problem.param}", f"param {problem.param}: {problem.reason}") from None


def _targets(kind: FaultKind, raw: Mapping[str, Any], params: Any, fail: _Fail) -> Targets:
    if kind.name == "partition" and params.explicit:
        if "targets" in raw:
            raise fail("targets", "a partition with explicit groups takes no targets")
        return Targets("ids")
    if "targets" not in raw:
        if kind.default_targets is None:
            raise fail("", f"missing key 'targets' ({kind.name} needs to know whom it hits)")
        return Targets.parse(kind.default_targets)
    try:
        targets = Targets.parse(raw["targets"])
    except ValueError as problem:
        raise fail("targets", str(problem)) from None
    if (targets.kind == "world") != (kind.targets == "world") and kind.targets != "any":
        whom = "the world only" if kind.targets == "world" else "robots, not the world"
        raise fail("targets", f"{kind.name} targets {whom}")
    return targets


def _check_before_heal(entry: FaultEntry, heal: When | None, file: str) -> None:
    """Refuse a fault that starts at or after the heal, when both times are in the same unit."""
    if heal is not None and entry.at.unit == heal.unit and entry.at.value >= heal.value:
        key = _time_key(entry.at, "at")
        raise ScheduleError(
            file,
            entry.line(key),
            f"fault[{entry.index}]",
            f"{key} = {entry.at.value:g} is not before the heal at {heal.value:g}",
            entry.index,
        )


# ---------------------------------------------------------------------------------------------------------
# Experiments.

INVARIANTS = ("safety", "liveliness", "data")
"""What an ``[expect]`` table may ask to check (see docs/FAULTS.md)."""

_EXPERIMENT_KEYS = {"name", "scenario", "overrides", "stack", "seeds", "description"}
_CASE_PREFIX = "case:"


@dataclass(frozen=True)
class Expect:
    """The invariants an experiment checks after its run.

    Attributes:
        safety: no robot is ever inside an obstacle.
        liveliness: every robot that survives the faults reaches the goal by the horizon.
        data: the run's records are complete: the world's recording is readable and every surviving
            robot reported its stream counters.
    """

    safety: bool = False
    liveliness: bool = False
    data: bool = False


@dataclass(frozen=True)
class Experiment:
    """A scenario, a fault schedule and the invariants that must hold.

    Attributes:
        name: the experiment's name.
        file: the file it was read from.
        scenario: ``"case:<a..d>"`` or the scenario file's path (resolved against the experiment's folder).
        overrides: dotted scenario keys and values applied over the scenario (``stack`` included as
            ``controller.preset``).
        stack: the controller preset asked for, or None for the scenario's own.
        seeds: how many runs: the scenario with seeds 0 .. seeds-1.
        expect: the invariants to check.
        schedule: the faults.
        description: free text.
    """

    name: str
    file: str
    scenario: str
    overrides: Mapping[str, Any]
    stack: str | None
    seeds: int
    expect: Expect
    schedule: Schedule
    description: str = ""

    @property
    def run_seeds(self) -> tuple[int, ...]:
        """The scenario seeds of the experiment's runs."""
        return tuple(range(self.seeds))

    def load_scenario(self, seed: int | None = None) -> Scenario:
        """The scenario with the experiment's overrides, for ``seed`` (default the scenario's own).

        Raises:
            ScenarioError: the scenario refuses the overrides or cannot be read.
        """
        if self.scenario.startswith(_CASE_PREFIX):
            return load_case(self.scenario[len(_CASE_PREFIX) :], seed, dict(self.overrides))
        return load_scenario(self.scenario, seed, dict(self.overrides))

    def events(self, scenario: Scenario, seed: int | None = None) -> list[FaultEvent]:
        """The schedule resolved for ``scenario`` (its N and step); targets drawn from ``seed``, default
        the schedule's (the same robots in every run)."""
        return resolve(self.schedule, scenario.n_robots, seed, scenario.dt)


def parse_experiment(text: str, file: str = "<string>", folder: Path | None = None) -> Experiment:
    """Read an experiment from TOML text and check it against its scenario.

    Args:
        text: the TOML document.
        file: the name used in error messages.
        folder: where a relative scenario path starts (default: the current directory).

    Raises:
        ScheduleError: anything wrong, including a scenario that refuses the overrides and a schedule
            that does not resolve for the scenario's swarm.
    """
    tree, lines = _read_toml(text, file)
    _check_keys(tree, {"experiment", "expect", "seed", "fault", "heal"}, file, lines, "")
    table = _table(tree, "experiment", file, lines, required=True)
    _check_keys(table, _EXPERIMENT_KEYS, file, lines, "experiment.")
    stack = _stack(table, file, lines)
    overrides = _overrides(table, file, lines)
    if stack is not None:
        overrides["controller.preset"] = stack
    experiment = Experiment(
        name=_text(table, "name", file, lines),
        file=file,
        scenario=_scenario_ref(_text(table, "scenario", file, lines), folder),
        overrides=overrides,
        stack=stack,
        seeds=_seeds(table, file, lines),
        expect=_expect(tree, file, lines),
        schedule=_schedule(tree, lines, file),
        description=_text(table, "description", file, lines, default=""),
    )
    _check_against_scenario(experiment, lines)
    return experiment


def load_experiment(path: str | Path) -> Experiment:
    """Read an experiment file (a relative scenario path starts at the file's folder); see
    ``parse_experiment``."""
    path = Path(path)
    return parse_experiment(_read_text(path), str(path), path.parent)


def packaged_experiments() -> dict[str, Path]:
    """The example experiments shipped with the package, by name (file stem)."""
    folder = importlib.resources.files("nsb_swarm.deploy") / "experiments"
    return {
        Path(str(p)).stem: Path(str(p)) for p in sorted(folder.iterdir(), key=str) if p.name.endswith(".toml")
    }


def _table(tree: Mapping[str, Any], name: str, file: str, lines: Mapping[str, int], required: bool) -> dict:
    table = tree.get(name)
    if table is None and not required:
        return {}
    if not isinstance(table, dict):
        raise ScheduleError(file, lines.get(name), name, f"expected a [{name}] table")
    return table


def _text(
    table: Mapping[str, Any], key: str, file: str, lines: Mapping[str, int], default: str | None = None
) -> str:
    """The string at ``experiment.<key>``: required and non-empty unless a ``default`` is given."""
    value = table.get(key, default)
    if value is None or not isinstance(value, str) or (default is None and not value):
        where = f"experiment.{key}"
        kind = "a non-empty string" if default is None else "a string"
        reason = "required key is missing" if value is None else f"expected {kind}, got {value!r}"
        raise ScheduleError(file, lines.get(where, lines.get("experiment")), where, reason)
    return value


def _scenario_ref(value: str, folder: Path | None) -> str:
    if value.startswith(_CASE_PREFIX):
        return value
    path = Path(value)
    return str(path if path.is_absolute() or folder is None else folder / path)


def _overrides(table: Mapping[str, Any], file: str, lines: Mapping[str, int]) -> dict[str, Any]:
    overrides = table.get("overrides", {})
    line = lines.get("experiment.overrides")
    if not isinstance(overrides, dict):
        raise ScheduleError(file, line, "experiment.overrides", "expected a table of dotted scenario keys")
    for key, value in overrides.items():
        if isinstance(value, dict):
            raise ScheduleError(
                file, line, "experiment.overrides", f'{key}: write dotted keys, e.g. "run.horizon" = 120.0'
            )
    return dict(overrides)


def _stack(table: Mapping[str, Any], file: str, lines: Mapping[str, int]) -> str | None:
    stack = table.get("stack")
    if stack is not None and stack not in PRESETS:
        line = lines.get("experiment.stack")
        raise ScheduleError(file, line, "experiment.stack", f"{stack!r} is not one of {', '.join(PRESETS)}")
    return stack


def _seeds(table: Mapping[str, Any], file: str, lines: Mapping[str, int]) -> int:
    seeds = table.get("seeds", 5)
    if type(seeds) is not int or seeds < 1:
        line = lines.get("experiment.seeds")
        raise ScheduleError(file, line, "experiment.seeds", f"expected a positive integer, got {seeds!r}")
    return seeds


def _expect(tree: Mapping[str, Any], file: str, lines: Mapping[str, int]) -> Expect:
    table = _table(tree, "expect", file, lines, required=False)
    _check_keys(table, set(INVARIANTS), file, lines, "expect.")
    for key, value in table.items():
        if not isinstance(value, bool):
            raise ScheduleError(
                file, lines.get(f"expect.{key}"), f"expect.{key}", f"expected true or false, got {value!r}"
            )
    return Expect(**table)


def first_overlap(events: Sequence[FaultEvent]) -> tuple[FaultEvent, FaultEvent, str] | None:
    """The first two faults whose windows overlap though they may not, and why; None if there are none.

    Two ``net_drop`` windows may not overlap (one kernel drop rule is in force at a time), nor two
    pauses of one robot (the first one's end would resume it in the middle of the second).
    """
    ordered = sorted(events, key=lambda event: event.start_s)
    for i, first in enumerate(ordered):
        for second in ordered[i + 1 :]:
            if first.end_s is not None and second.start_s >= first.end_s:
                continue
            if first.fault == second.fault == "net_drop":
                return first, second, "one kernel drop rule is in force at a time"
            shared = sorted(set(first.robot_ids) & set(second.robot_ids))
            if first.fault == second.fault == "pause" and shared:
                return (
                    first,
                    second,
                    f"the first pause's end would resume robot(s) {shared} during the second",
                )
    return None


def _check_against_scenario(experiment: Experiment, lines: Mapping[str, int]) -> None:
    """Load the scenario (overrides included) and resolve the schedule for its swarm once."""
    try:
        scenario = experiment.load_scenario()
    except ScenarioError as problem:
        line = lines.get("experiment.overrides" if problem.file == "<overrides>" else "experiment.scenario")
        raise ScheduleError(experiment.file, line, "experiment.scenario", str(problem)) from None
    for entry in experiment.schedule.entries:
        due = first_tick(entry.at.seconds(scenario.dt), scenario.dt)
        if due >= scenario.steps:
            key = _time_key(entry.at, "at")
            raise ScheduleError(
                experiment.file,
                entry.line(key),
                f"fault[{entry.index}]",
                f"{key} = {entry.at.value:g} is due at tick {due}, after the run's last tick "
                f"{scenario.steps - 1} (horizon {scenario.horizon:g} s): the fault would never happen",
                entry.index,
            )
    clash = first_overlap(experiment.events(scenario))
    if clash is not None:
        first, second, why = clash
        entry = experiment.schedule.entries[second.entry]
        ends = "the end" if first.end_s is None else f"{first.end_s:g} s"
        raise ScheduleError(
            experiment.file,
            entry.line(_time_key(entry.at, "at")),
            f"fault[{second.entry}]",
            f"{second.fault} from {second.start_s:g} s overlaps fault[{first.entry}] "
            f"({first.fault} {first.start_s:g} s to {ends}): {why}",
            second.entry,
        )
