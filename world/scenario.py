"""Scenarios: everything one run needs, read from a TOML file and generated from a seed.

A scenario file has these tables (every key optional unless noted; units metres and seconds):

```toml
name = "fig2a"                  # a label for reports
description = "..."             # free text

[run]
seed = 0                        # seeds numpy.random.default_rng for everything generated below
dt = 0.1                        # Euler step, s; |lambda| dt < 2 for every gain of the stack
horizon = 150.0                 # simulated time, s; a whole number of steps

[arena]
size = [500.0, 500.0]           # width and height; the arena spans [0, w] x [0, h]

[robots]
count = 21                      # 1 <= N <= 10000
region = [0, 0, 500, 500]       # [xmin, ymin, xmax, ymax] where robots are drawn (default: the arena)
positions = [[x, y], ...]       # explicit start positions instead of drawn ones (exactly N rows)
contact_distance = 1.0          # two robots closer than this collide; drawn robots start this far apart
sensing_range = inf             # obstacles whose surface is within this distance are reported to a robot

[obstacles]
count = 8                       # obstacles to draw (ignored when centres are given)
radius = [20.0, 30.0]           # one radius, or [min, max] drawn uniformly
centres = [[x, y], ...]         # explicit centres (with radius a number, or radii one per centre)
radii = [25.0, ...]
safety_margin = 15.0            # d_o = radius + safety_margin, measured from the centre
min_gap = 0.0                   # least distance between two safety circles (safety zones never overlap)
region = [0, 0, 500, 500]       # where centres are drawn (default: the arena)
max_tries = 2000                # rejection-sampling candidates per drawn object

[goal]
position = [x, y]               # explicit goal instead of a drawn one
region = [0, 0, 500, 500]       # where the goal is drawn (default: the arena)
radius = 10.0                   # a robot within this distance has converged

[controller]                    # every field of ControllerParams, e.g. lambda_o, lambda_g, v_max, pinv
preset = "paper"                # a named stack (PRESETS), or:
stack = ["obstacle", "goal", "swarm"]

[controller.mu]                 # the swarm task's interaction function
kind = "fuzzy"                  # "fuzzy" (sigma_star, centres, outputs) or "gazi-passino" (a, b, c)
```

Drawn objects come in this order from independent child generators of the seed: obstacles, goal,
robots; so fixing the robots' positions does not move the obstacles. Bad input raises ScenarioError naming
the file, the dotted key, the line where that key is written and the reason.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import math
import re
import sys
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nsb_swarm.agent.controller import validate_params
from nsb_swarm.agent.mu import mu_support, validate_mu
from nsb_swarm.agent.params import PRESETS, ControllerParams, FuzzyMu, GaziPassinoMu, Mu

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised only on Python 3.10
    import tomli as tomllib

CASES = ("a", "b", "c", "d")
"""The four runs of the paper's Fig. 2, packaged as world/cases/fig2<case>.toml."""

DEFAULT_CASE = "a"
"""The scenario of the main demo."""

MAX_ROBOTS = 10_000
"""The most robots a scenario may have: every step of the swarm task is pairwise (N^2), and drawing
start positions checks each candidate against every robot drawn so far."""

DICT_FORMAT = 1
"""Version of the layout of Scenario.to_dict()."""

_MU_KINDS: dict[str, type] = {"fuzzy": FuzzyMu, "gazi-passino": GaziPassinoMu}
_TASK_GAINS = {"obstacle": "lambda_o", "goal": "lambda_g", "collision": "lambda_c", "barycentre": "lambda_b"}
_OVERRIDES = "<overrides>"


class ScenarioError(ValueError):
    """A scenario that cannot be used, with where and why.

    Attributes:
        file: the file (or "<overrides>", "<dict>") the bad value came from.
        key: the dotted key, e.g. ``obstacles.radius``; None for TOML syntax errors.
        line: the 1-based line where the key is written, or None when it is not written anywhere.
        reason: what is wrong, in words.
    """

    def __init__(self, file: str, key: str | None, line: int | None, reason: str) -> None:
        self.file, self.key, self.line, self.reason = file, key, line, reason
        where = file if line is None else f"{file}:{line}"
        super().__init__(f"{where}: {reason}" if key is None else f"{where}: {key}: {reason}")


@dataclass(frozen=True, eq=False)
class Scenario:
    """Everything of one run. Arrays are float64 and read-only; equality compares ``to_dict()``.

    Attributes:
        name: label used in reports.
        seed: the seed the drawn parts came from.
        dt: Euler step, s.
        horizon: simulated time, s.
        arena: width and height of the arena, m.
        initial_positions: (N, 2) start positions, m.
        obstacle_centres: (K, 2) obstacle centres, m.
        obstacle_radii: (K,) obstacle radii, m.
        safety_margin: distance kept from an obstacle's surface, m (d_o = radius + margin).
        goal: (2,) goal position, m.
        goal_radius: a robot within this distance of the goal has converged, m.
        contact_distance: two robots closer than this collide, m.
        sensing_range: obstacles whose surface is within this distance are reported to a robot, m.
        params: the controller's parameters.
        description: free text.
    """

    name: str
    seed: int
    dt: float
    horizon: float
    arena: tuple[float, float]
    initial_positions: np.ndarray
    obstacle_centres: np.ndarray
    obstacle_radii: np.ndarray
    safety_margin: float
    goal: np.ndarray
    goal_radius: float
    contact_distance: float
    sensing_range: float
    params: ControllerParams
    description: str = ""

    def __post_init__(self) -> None:
        for name in ("initial_positions", "obstacle_centres", "obstacle_radii", "goal"):
            array = np.array(getattr(self, name), dtype=np.float64)
            array.setflags(write=False)
            object.__setattr__(self, name, array)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Scenario) and self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]  # mutable-looking arrays inside: not hashable

    @property
    def steps(self) -> int:
        """Number of Euler steps S = horizon / dt."""
        return round(self.horizon / self.dt)

    @property
    def n_robots(self) -> int:
        """Robot count N."""
        return len(self.initial_positions)

    @property
    def d_o(self) -> np.ndarray:
        """(K,) safety distances measured from the obstacle centres, m: radius + safety margin."""
        return self.obstacle_radii + self.safety_margin

    def sensed(self, positions: np.ndarray) -> np.ndarray:
        """Which obstacles the world reports to which robot.

        Args:
            positions: (N, 2) robot positions, m.

        Returns:
            (N, K) bool, True where the obstacle's surface is within the sensing range of the robot.
        """
        return sensed_obstacles(positions, self.obstacle_centres, self.obstacle_radii, self.sensing_range)

    def to_dict(self) -> dict[str, Any]:
        """A plain dict (str, int, float, bool, None, lists, dicts) that ``from_dict`` rebuilds exactly.

        Derived values (steps, d_o) are included for readers that do not rebuild the Scenario.
        """
        return {
            "format": DICT_FORMAT,
            "name": self.name,
            "description": self.description,
            "run": {"seed": self.seed, "dt": self.dt, "horizon": self.horizon, "steps": self.steps},
            "arena": {"size": list(self.arena)},
            "robots": {
                "count": self.n_robots,
                "positions": self.initial_positions.tolist(),
                "contact_distance": self.contact_distance,
                "sensing_range": None if math.isinf(self.sensing_range) else self.sensing_range,
            },
            "obstacles": {
                "centres": self.obstacle_centres.tolist(),
                "radii": self.obstacle_radii.tolist(),
                "safety_margin": self.safety_margin,
                "d_o": self.d_o.tolist(),
            },
            "goal": {"position": self.goal.tolist(), "radius": self.goal_radius},
            "controller": params_to_dict(self.params),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Scenario:
        """Rebuild a Scenario from ``to_dict()`` output (for example received over the network), checked
        as far as running it needs: a scenario a file would be refused for is refused here too, rather
        than failing in the controller at the first tick.

        Raises:
            ScenarioError: a missing or unknown key, a format version this code does not read, or a
                value that cannot be run (the step, the horizon, the robots, the controller's fields).
        """
        scenario = cls._from_fields(d)
        _check_runnable(scenario)
        return scenario

    @classmethod
    def _from_fields(cls, d: Mapping[str, Any]) -> Scenario:
        try:
            if d["format"] != DICT_FORMAT:
                raise ScenarioError(
                    "<dict>", "format", None, f"format {d['format']!r}, expected {DICT_FORMAT}"
                )
            robots, obstacles = d["robots"], d["obstacles"]
            sensing = robots["sensing_range"]
            return cls(
                name=d["name"],
                seed=int(d["run"]["seed"]),
                dt=float(d["run"]["dt"]),
                horizon=float(d["run"]["horizon"]),
                arena=tuple(float(v) for v in d["arena"]["size"]),
                initial_positions=np.array(robots["positions"], dtype=np.float64).reshape(-1, 2),
                obstacle_centres=np.array(obstacles["centres"], dtype=np.float64).reshape(-1, 2),
                obstacle_radii=np.array(obstacles["radii"], dtype=np.float64),
                safety_margin=float(obstacles["safety_margin"]),
                goal=np.array(d["goal"]["position"], dtype=np.float64),
                goal_radius=float(d["goal"]["radius"]),
                contact_distance=float(robots["contact_distance"]),
                sensing_range=math.inf if sensing is None else float(sensing),
                params=params_from_dict(d["controller"]),
                description=d.get("description", ""),
            )
        except KeyError as missing:
            raise ScenarioError("<dict>", str(missing.args[0]), None, "missing key") from None
        except ScenarioError:
            raise
        except (TypeError, ValueError) as error:  # a value of the wrong type or shape, a field unknown
            raise ScenarioError("<dict>", None, None, f"not a scenario: {error}") from None


def _check_runnable(s: Scenario) -> None:
    """Refuse a rebuilt scenario that a robot or a world could not run, saying which key."""
    if not (math.isfinite(s.dt) and s.dt > 0):
        raise ScenarioError("<dict>", "run.dt", None, f"must be a positive number, got {s.dt}")
    if not (math.isfinite(s.horizon) and s.steps >= 1):
        raise ScenarioError("<dict>", "run.horizon", None, f"holds no step of {s.dt} s: {s.horizon}")
    if not 1 <= s.n_robots <= MAX_ROBOTS or not np.isfinite(s.initial_positions).all():
        raise ScenarioError("<dict>", "robots.positions", None, f"1 to {MAX_ROBOTS} finite points")
    if s.obstacle_radii.shape != s.obstacle_centres.shape[:1]:
        raise ScenarioError("<dict>", "obstacles.radii", None, "one radius per obstacle centre")
    if not (np.isfinite(s.obstacle_centres).all() and np.isfinite(s.d_o).all()):
        raise ScenarioError("<dict>", "obstacles", None, "centres, radii and margin must be finite")
    if s.goal.shape != (2,) or not np.isfinite(s.goal).all():
        raise ScenarioError("<dict>", "goal.position", None, "must be one finite point")
    try:
        validate_params(s.params)
    except ValueError as error:
        raise ScenarioError("<dict>", _params_key(str(error)), None, str(error)) from None


def params_to_dict(params: ControllerParams) -> dict[str, Any]:
    """ControllerParams as a plain dict: tuples become lists, mu a dict with its ``kind``."""
    out = dataclasses.asdict(params)
    out["stack"] = list(params.stack)
    out["mu"] = {k: list(v) if isinstance(v, tuple) else v for k, v in out["mu"].items()}
    return out


def params_from_dict(d: Mapping[str, Any]) -> ControllerParams:
    """Inverse of ``params_to_dict``."""
    mu_fields = dict(d["mu"])
    kind = mu_fields.pop("kind")
    if kind not in _MU_KINDS:
        raise ScenarioError(
            "<dict>", "controller.mu.kind", None, f"unknown mu kind {kind!r}; known: {list(_MU_KINDS)}"
        )
    mu_type = _MU_KINDS[kind]
    mu = mu_type(**{k: tuple(v) if isinstance(v, list) else v for k, v in mu_fields.items()})
    rest = {k: v for k, v in d.items() if k not in ("mu", "stack")}
    return ControllerParams(stack=tuple(d["stack"]), mu=mu, **rest)


# ---------------------------------------------------------------------------------------------------------
# Reading TOML: flat dotted keys, their lines, typed access with errors that point into the file.

_MISSING = object()
_TABLE_RE = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\-\s\"]+?)\s*\]\s*(#.*)?$")
_KEY_RE = re.compile(r"^\s*([A-Za-z0-9_.\-\s\"]+?)\s*=")
_TOML_LINE_RE = re.compile(r"at line (\d+)")


def key_lines(text: str) -> dict[str, int]:
    """Map every dotted key written in a TOML text (and every table header) to its 1-based line."""
    lines: dict[str, int] = {}
    table: list[str] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        if match := _TABLE_RE.match(raw):
            table = [part.strip().strip('"') for part in match.group(1).split(".")]
            lines.setdefault(".".join(table), number)
        elif match := _KEY_RE.match(raw):
            key = [part.strip().strip('"') for part in match.group(1).split(".")]
            lines.setdefault(".".join(table + key), number)
    return lines


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, dotted + "."))
        else:
            flat[dotted] = value
    return flat


_ALTERNATIVES = (frozenset({"controller.preset", "controller.stack"}),)
"""Keys of which a scenario gives at most one; ``--set`` of one replaces the one the file gives."""


class _Source:
    """The flat keys of one scenario file plus overrides, and typed getters that raise ScenarioError."""

    def __init__(self, text: str, file: str, overrides: Mapping[str, Any] | None) -> None:
        self.file = file
        try:
            tree = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            found = _TOML_LINE_RE.search(str(error))
            raise ScenarioError(
                file, None, int(found.group(1)) if found else None, f"TOML syntax: {error}"
            ) from None
        self.values = _flatten(tree)
        self.lines = key_lines(text)
        self.overridden = set(overrides or ())
        for group in _ALTERNATIVES:
            if self.overridden & group:  # an override of one replaces the file's other
                for key in group - self.overridden:
                    self.values.pop(key, None)
        self.values.update(overrides or {})

    def error(self, key: str, reason: str) -> ScenarioError:
        """A ScenarioError for ``key``, located at the key or else at its nearest written table; a key
        overridden, or a table with a key overridden, is the overrides' (the values checked together are
        the table as overridden)."""
        if key in self.overridden or any(name.startswith(f"{key}.") for name in self.overridden):
            return ScenarioError(_OVERRIDES, key, None, reason)
        parts = key.split(".")
        for depth in range(len(parts), 0, -1):
            line = self.lines.get(".".join(parts[:depth]))
            if line is not None:
                return ScenarioError(self.file, key, line, reason)
        return ScenarioError(self.file, key, None, reason)

    def has(self, key: str) -> bool:
        """True when the key is written in the file or overridden."""
        return key in self.values

    def get(self, key: str, kind: str, default: Any = _MISSING) -> Any:
        """The value at ``key`` converted to ``kind`` (see ``_convert``), or ``default`` when absent."""
        if key not in self.values:
            if default is _MISSING:
                raise self.error(key, "required key is missing")
            return default
        try:
            return _convert(self.values[key], kind)
        except (TypeError, ValueError) as problem:
            raise self.error(key, f"wrong type: {problem} (got {self.values[key]!r})") from None

    def check_known(self, known: set[str]) -> None:
        """Refuse the first key that is not in ``known``, suggesting the closest known key."""
        for key in self.values:
            if key not in known:
                inside = sorted(k for k in known if k.startswith(f"{key}."))
                if inside:
                    raise self.error(key, f"a table, not a value: set its keys, such as {inside[0]!r}")
                close = difflib.get_close_matches(key, sorted(known), n=1, cutoff=0.5)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise self.error(key, f"unknown key{hint}")


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _convert(value: Any, kind: str) -> Any:
    """Check and convert a TOML value.

    Kinds: float (finite), distance (finite or inf), int, str, bool, names (list of str), and the finite
    arrays floats, vec2, points, box.
    """
    if kind in ("float", "distance"):
        if not _is_number(value) or math.isnan(value) or (kind == "float" and math.isinf(value)):
            raise TypeError("expected a finite number" if kind == "float" else "expected a number or inf")
        return float(value)
    if kind in ("int", "str", "bool"):
        expected = {"int": int, "str": str, "bool": bool}[kind]
        if not isinstance(value, expected) or (kind == "int" and isinstance(value, bool)):
            raise TypeError(f"expected {'an integer' if kind == 'int' else 'a ' + expected.__name__}")
        return value
    if kind == "names":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise TypeError("expected a list of strings")
        return tuple(value)
    if not isinstance(value, list) or not all(_is_number(v) or isinstance(v, list) for v in value):
        raise TypeError("expected an array of numbers")
    return _convert_array(value, kind)


def _convert_array(value: list, kind: str) -> np.ndarray:
    shapes = {"floats": (-1,), "vec2": (2,), "points": (-1, 2), "box": (4,)}
    try:
        array = np.array(value, dtype=np.float64)
    except ValueError:
        raise TypeError("expected a rectangular array of numbers") from None
    if not np.all(np.isfinite(array)):
        raise TypeError("expected finite numbers")
    expected = shapes[kind]
    if array.ndim != len(expected) or any(
        e not in (-1, s) for e, s in zip(expected, array.shape, strict=True)
    ):
        layout = {
            "floats": "[a, b, ...]",
            "vec2": "[x, y]",
            "points": "[[x, y], ...]",
            "box": "[xmin, ymin, xmax, ymax]",
        }
        raise TypeError(f"expected {layout[kind]}")
    if kind == "box" and not (array[0] < array[2] and array[1] < array[3]):
        raise ValueError("a box needs xmin < xmax and ymin < ymax")
    return array


# ---------------------------------------------------------------------------------------------------------
# The controller table.


def _kind_of(hint: Any) -> str:
    """The ``_convert`` kind of a ControllerParams field type."""
    simple = {float: "float", int: "int", str: "str", bool: "bool"}
    if hint in simple:
        return simple[hint]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) is tuple:
        return "names"
    return simple[args[0]]


def _param_kinds() -> dict[str, str]:
    hints = typing.get_type_hints(ControllerParams)
    return {
        f.name: _kind_of(hints[f.name])
        for f in dataclasses.fields(ControllerParams)
        if f.name not in ("mu", "stack")
    }


def _mu_keys(kind: str) -> list[str]:
    return [f.name for f in dataclasses.fields(_MU_KINDS[kind]) if f.init]


def _known_keys(src: _Source) -> set[str]:
    known = {"name", "description", "run.seed", "run.dt", "run.horizon", "arena.size"}
    known |= {f"robots.{k}" for k in ("count", "positions", "region", "contact_distance", "sensing_range")}
    obstacle_keys = ("count", "radius", "radii", "centres", "safety_margin", "min_gap", "region", "max_tries")
    known |= {f"obstacles.{k}" for k in obstacle_keys}
    known |= {"goal.position", "goal.region", "goal.radius"}
    known |= {f"controller.{k}" for k in (*_param_kinds(), "preset", "stack", "mu.kind")}
    kind = _mu_kind(src)
    known |= {f"controller.mu.{k}" for k in _mu_keys(kind)} if kind is not None else set()
    return known


def _mu_kind(src: _Source) -> str | None:
    """The mu kind the scenario names (fuzzy when it names none), None when it is not a known kind (that
    is refused when the mu is read)."""
    kind = src.values.get("controller.mu.kind", "fuzzy")
    return kind if isinstance(kind, str) and kind in _MU_KINDS else None


def _read_stack(src: _Source) -> tuple[str, ...]:
    if src.has("controller.preset") and src.has("controller.stack"):
        raise src.error("controller.stack", "give either preset or stack, not both")
    if src.has("controller.stack"):
        return src.get("controller.stack", "names")
    preset = src.get("controller.preset", "str", "paper")
    if preset not in PRESETS:
        raise src.error("controller.preset", f"unknown preset {preset!r}; presets are {', '.join(PRESETS)}")
    return PRESETS[preset]


def _read_mu(src: _Source) -> Mu:
    kind = src.get("controller.mu.kind", "str", "fuzzy")
    if kind not in _MU_KINDS:
        raise src.error("controller.mu.kind", f"unknown mu kind {kind!r}; kinds are {', '.join(_MU_KINDS)}")
    mu_type = _MU_KINDS[kind]
    default = mu_type()
    values = {}
    for name in _mu_keys(kind):
        default_value = getattr(default, name)
        if isinstance(default_value, tuple):
            values[name] = tuple(src.get(f"controller.mu.{name}", "floats", np.array(default_value)).tolist())
        else:
            values[name] = src.get(f"controller.mu.{name}", "float", default_value)
    mu = mu_type(**values)
    try:
        validate_mu(mu)
    except ValueError as problem:
        raise src.error("controller.mu", f"bad {kind} mu: {problem}") from None
    return mu


def _read_params(src: _Source) -> ControllerParams:
    values = {"stack": _read_stack(src), "mu": _read_mu(src)}
    for name, kind in _param_kinds().items():
        if src.has(f"controller.{name}"):
            values[name] = src.get(f"controller.{name}", kind)
    params = ControllerParams(**values)
    try:
        validate_params(params)
    except ValueError as problem:
        raise src.error(_params_key(str(problem)), str(problem)) from None
    return params


def _params_key(problem: str) -> str:
    """The key a message of the controller's validate_params is about: its messages open with the field."""
    if "stack" in problem:
        return "controller.stack"
    return next((f"controller.{n}" for n in _param_kinds() if problem.startswith(f"{n} ")), "controller")


def unstable_gains(params: ControllerParams, dt: float) -> list[str]:
    """The gains of the stack's tasks that break Euler stability |lambda| dt < 2.

    The swarm task has no finite gain bound to check: mu(0) is not zero while the direction to a
    neighbour flips at zero distance, so its local gain grows without bound as robots meet.

    Args:
        params: the controller's parameters.
        dt: Euler step, s.

    Returns:
        Descriptions such as ``"|lambda_o| dt = 2.5"``, empty when every gain is stable.
    """
    gains = [_TASK_GAINS[task] for task in params.stack if task in _TASK_GAINS]
    return [
        f"|{g}| dt = {abs(getattr(params, g)) * dt:g}" for g in gains if abs(getattr(params, g)) * dt >= 2
    ]


def _unstable_key(src: _Source, params: ControllerParams, dt: float) -> str:
    """The key an unstable step is blamed on: ``run.dt``, unless only an unstable gain was overridden
    (``--set controller.lambda_o=-25`` on a file whose dt was fine)."""
    if "run.dt" not in src.overridden:
        for task in params.stack:
            gain = _TASK_GAINS.get(task)
            if gain and abs(getattr(params, gain)) * dt >= 2 and f"controller.{gain}" in src.overridden:
                return f"controller.{gain}"
    return "run.dt"


# ---------------------------------------------------------------------------------------------------------
# Seeded generation: rejection sampling, bounded tries per object.


_FIRST_LOOK = 16
"""``_first_fit`` checks this many candidates first, then four times as many each time: each candidate
is checked against every object placed so far, and where there is room one of the first few fits."""


def _first_fit(rng: np.random.Generator, box: np.ndarray, tries: int, fits) -> np.ndarray | None:
    """The first of ``tries`` uniform candidates in ``box`` for which ``fits`` (vectorised) is True."""
    candidates = rng.uniform(box[:2], box[2:], size=(tries, 2))
    start, size = 0, _FIRST_LOOK
    while start < tries:
        batch = candidates[start : start + size]
        ok = np.flatnonzero(fits(batch))
        if len(ok):
            return batch[ok[0]]
        start, size = start + size, 4 * size
    return None


def _clear_of(points: np.ndarray, centres: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """(M,) True where a point is at least ``reach`` from every centre."""
    if len(centres) == 0:
        return np.ones(len(points), dtype=bool)
    return np.all(np.linalg.norm(points[:, None] - centres[None], axis=-1) >= reach, axis=1)


def place_obstacles(
    rng: np.random.Generator,
    count: int,
    radius: tuple[float, float],
    margin: float,
    min_gap: float,
    box: np.ndarray,
    tries: int,
) -> tuple[np.ndarray, np.ndarray] | int:
    """Draw obstacles whose safety circles stay ``min_gap`` apart.

    Args:
        rng: the generator to draw from.
        count: obstacles to draw.
        radius: (min, max) radius, m, drawn uniformly (equal bounds for a fixed radius).
        margin: safety margin, m.
        min_gap: least distance between two safety circles, m.
        box: [xmin, ymin, xmax, ymax] for the centres.
        tries: candidates per obstacle.

    Returns:
        (centres (K, 2), radii (K,)), or the index of the first obstacle that could not be placed.
    """
    centres, radii = np.empty((0, 2)), np.empty(0)
    for k in range(count):
        r = rng.uniform(*radius)
        reach = radii + r + 2 * margin + min_gap
        centre = _first_fit(rng, box, tries, lambda p, c=centres, reach=reach: _clear_of(p, c, reach))
        if centre is None:
            return k
        centres, radii = np.vstack([centres, centre]), np.append(radii, r)
    return centres, radii


def room_for_robots(box: np.ndarray, contact: float) -> float:
    """An upper bound on how many robots at least ``contact`` (m) apart have their centres in ``box``
    [xmin, ymin, xmax, ymax]: their disks of radius contact / 2 are disjoint and lie within the box
    grown by contact / 2 on every side (infinite for contact 0)."""
    if contact <= 0:
        return math.inf
    width, height = box[2:] - box[:2]
    return float((width + contact) * (height + contact) / (math.pi * contact**2 / 4))


def place_robots(
    rng: np.random.Generator,
    count: int,
    box: np.ndarray,
    centres: np.ndarray,
    d_o: np.ndarray,
    contact: float,
    tries: int,
) -> np.ndarray | int:
    """Draw robots outside every safety distance and at least ``contact`` apart.

    Returns:
        (N, 2) positions, or the index of the first robot that could not be placed.
    """
    robots = np.empty((0, 2))
    for i in range(count):

        def fits(p: np.ndarray, robots: np.ndarray = robots) -> np.ndarray:
            return _clear_of(p, centres, d_o) & _clear_of(p, robots, np.full(len(robots), contact))

        robot = _first_fit(rng, box, tries, fits)
        if robot is None:
            return i
        robots = np.vstack([robots, robot])
    return robots


# ---------------------------------------------------------------------------------------------------------
# Assembling a Scenario from a source.


def _positive(src: _Source, key: str, default: float, strict: bool = True, kind: str = "float") -> float:
    value = src.get(key, kind, default)
    if value < 0 or (strict and value == 0):
        raise src.error(key, f"must be {'positive' if strict else 'non-negative'}, got {value}")
    return value


def _region(src: _Source, key: str, arena: tuple[float, float]) -> np.ndarray:
    return src.get(key, "box", np.array([0.0, 0.0, *arena]))


def _read_run(src: _Source) -> tuple[int, float, float]:
    seed = src.get("run.seed", "int", 0)
    if seed < 0:
        raise src.error("run.seed", f"a seed is a non-negative integer, got {seed}")
    dt = _positive(src, "run.dt", 0.05)
    horizon = _positive(src, "run.horizon", 100.0)
    steps = round(horizon / dt)
    if steps < 1 or abs(steps * dt - horizon) > 1e-9 * horizon:
        raise src.error("run.horizon", f"horizon {horizon} s is not a whole number of steps of dt = {dt} s")
    return seed, dt, horizon


def _radius_bounds(src: _Source) -> tuple[float, float]:
    """``obstacles.radius`` as (min, max): a number r gives (r, r)."""
    key = "obstacles.radius"
    if isinstance(src.values.get(key), list):
        bounds = tuple(src.get(key, "floats").tolist())
        if len(bounds) != 2 or bounds[0] > bounds[1]:
            raise src.error(key, f"a radius range is [min, max] with min <= max, got {list(bounds)}")
    else:
        bounds = (src.get(key, "float", 25.0),) * 2
    if bounds[0] < 0:
        raise src.error(key, f"negative radius {bounds[0]}")
    return bounds


def _read_obstacles(
    src: _Source, rng: np.random.Generator, arena: tuple[float, float], tries: int
) -> tuple[np.ndarray, np.ndarray, float]:
    margin = _positive(src, "obstacles.safety_margin", 15.0, strict=False)
    bounds = _radius_bounds(src)
    if src.has("obstacles.centres"):
        centres = src.get("obstacles.centres", "points")
        radii = src.get("obstacles.radii", "floats", np.full(len(centres), bounds[0]))
        if len(radii) != len(centres):
            raise src.error("obstacles.radii", f"{len(radii)} radii for {len(centres)} centres")
        if np.any(radii < 0):
            raise src.error("obstacles.radii", f"negative radius {radii.min()}")
        return centres, radii, margin
    count = src.get("obstacles.count", "int", 0)
    if count < 0:
        raise src.error("obstacles.count", f"must be >= 0, got {count}")
    min_gap = _positive(src, "obstacles.min_gap", 0.0, strict=False)
    placed = place_obstacles(
        rng, count, bounds, margin, min_gap, _region(src, "obstacles.region", arena), tries
    )
    if isinstance(placed, int):
        raise src.error(
            "obstacles.count",
            f"could not place obstacle {placed + 1} of {count} in {tries} tries: the region is too crowded "
            "(fewer or smaller obstacles, a smaller margin or min_gap)",
        )
    return *placed, margin


def _inside(points: np.ndarray, centres: np.ndarray, d_o: np.ndarray) -> tuple[int, int] | None:
    """(point, obstacle) of the first point strictly inside a safety distance, or None."""
    if len(centres) == 0 or len(points) == 0:
        return None
    hits = np.argwhere(np.linalg.norm(points[:, None] - centres[None], axis=-1) < d_o)
    return (int(hits[0, 0]), int(hits[0, 1])) if len(hits) else None


def _read_goal(
    src: _Source,
    rng: np.random.Generator,
    arena: tuple[float, float],
    centres: np.ndarray,
    d_o: np.ndarray,
    tries: int,
) -> np.ndarray:
    if src.has("goal.position"):
        goal = src.get("goal.position", "vec2")
    else:
        goal = _first_fit(
            rng, _region(src, "goal.region", arena), tries, lambda p: _clear_of(p, centres, d_o)
        )
        if goal is None:
            raise src.error("goal.region", f"no goal position outside every safety distance in {tries} tries")
    hit = _inside(goal[None], centres, d_o)
    if hit:
        raise src.error(
            "goal.position", f"the goal {goal.tolist()} is inside the safety distance of obstacle {hit[1]}"
        )
    return goal


def _read_robots(
    src: _Source,
    rng: np.random.Generator,
    arena: tuple[float, float],
    centres: np.ndarray,
    d_o: np.ndarray,
    tries: int,
) -> tuple[np.ndarray, float, float]:
    contact = _positive(src, "robots.contact_distance", 1.0, strict=False)
    sensing = _positive(src, "robots.sensing_range", math.inf, strict=False, kind="distance")
    count = src.get("robots.count", "int", 21 if not src.has("robots.positions") else None)
    if count is not None and count < 1:
        raise src.error("robots.count", f"needs N >= 1 robot, got {count}")
    if count is not None and count > MAX_ROBOTS:
        raise src.error(
            "robots.count",
            f"at most {MAX_ROBOTS} robots (the swarm term is pairwise: N^2 per step), got {count}",
        )
    if src.has("robots.positions"):
        robots = src.get("robots.positions", "points")
        if count is not None and len(robots) != count:
            raise src.error("robots.positions", f"{len(robots)} positions for count = {count} robots")
        _check_spacing(src, robots, contact)
    else:
        region = _region(src, "robots.region", arena)
        room = room_for_robots(region, contact)
        if count > room:
            raise src.error(
                "robots.count",
                f"{count} robots at least {contact:g} m apart cannot fit in the region "
                f"{region.tolist()} (room for at most {room:.0f})",
            )
        robots = place_robots(rng, count, region, centres, d_o, contact, tries)
        if isinstance(robots, int):
            raise src.error(
                "robots.count",
                f"could not place robot {robots + 1} of {count} in {tries} tries: "
                "too little free space outside the safety distances",
            )
    hit = _inside(robots, centres, d_o)
    if hit:
        raise src.error(
            "robots.positions",
            f"robot {hit[0]} at {robots[hit[0]].tolist()} starts inside the "
            f"safety distance of obstacle {hit[1]}",
        )
    return robots, contact, sensing


def _check_spacing(src: _Source, robots: np.ndarray, contact: float) -> None:
    gaps = np.linalg.norm(robots[:, None] - robots[None], axis=-1) + np.diag(np.full(len(robots), np.inf))
    if len(robots) > 1 and gaps.min() < contact:
        i, j = np.unravel_index(np.argmin(gaps), gaps.shape)
        raise src.error(
            "robots.positions",
            f"robots {min(i, j)} and {max(i, j)} start closer than the contact distance {contact}",
        )


def _check_mu_keys(src: _Source) -> None:
    """Refuse a key of one mu kind given with the other kind (a file's fuzzy keys left in place by a
    ``--set controller.mu.kind``, say), saying whose key it is."""
    kind = _mu_kind(src)
    if kind is None:
        return
    mine = _mu_keys(kind)
    for other in _MU_KINDS:
        for key in (f"controller.mu.{k}" for k in _mu_keys(other) if k not in mine):
            if src.has(key):
                raise src.error(key, f"a key of the {other} mu; a {kind} mu takes {', '.join(mine)}")


def _build(src: _Source, allow_unstable_dt: bool) -> Scenario:
    _check_mu_keys(src)
    src.check_known(_known_keys(src))
    seed, dt, horizon = _read_run(src)
    arena_size = src.get("arena.size", "vec2", np.array([500.0, 500.0]))
    if np.any(arena_size <= 0):
        raise src.error("arena.size", f"width and height must be positive, got {arena_size.tolist()}")
    arena = (float(arena_size[0]), float(arena_size[1]))
    params = _read_params(src)
    unstable = unstable_gains(params, dt)
    if unstable and not allow_unstable_dt:
        raise src.error(
            _unstable_key(src, params, dt),
            f"Euler step unstable: {', '.join(unstable)} >= 2 (use a smaller run.dt or gain, or "
            "--allow-unstable-dt)",
        )
    obstacle_rng, goal_rng, robot_rng = np.random.default_rng(seed).spawn(3)
    tries = src.get("obstacles.max_tries", "int", 2000)
    if tries < 1:
        raise src.error("obstacles.max_tries", f"must be >= 1, got {tries}")
    centres, radii, margin = _read_obstacles(src, obstacle_rng, arena, tries)
    goal = _read_goal(src, goal_rng, arena, centres, radii + margin, tries)
    robots, contact, sensing = _read_robots(src, robot_rng, arena, centres, radii + margin, tries)
    return Scenario(
        name=src.get("name", "str", Path(src.file).stem),
        seed=seed,
        dt=dt,
        horizon=horizon,
        arena=arena,
        initial_positions=robots,
        obstacle_centres=centres,
        obstacle_radii=radii,
        safety_margin=margin,
        goal=goal,
        goal_radius=_positive(src, "goal.radius", 10.0),
        contact_distance=contact,
        sensing_range=sensing,
        params=params,
        description=src.get("description", "str", ""),
    )


def parse_scenario(
    text: str,
    file: str = "<string>",
    seed: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    allow_unstable_dt: bool = False,
) -> Scenario:
    """Build a Scenario from TOML text.

    Args:
        text: the TOML document.
        file: the name used in error messages.
        seed: replaces ``run.seed`` when given.
        overrides: dotted keys and values applied over the file, e.g. ``{"run.horizon": 10.0}``.
        allow_unstable_dt: accept a dt with |lambda| dt >= 2.

    Raises:
        ScenarioError: anything wrong with the input.
    """
    overrides = {**(overrides or {}), **({} if seed is None else {"run.seed": seed})}
    return _build(_Source(text, file, overrides), allow_unstable_dt)


def load_scenario(
    path: str | Path,
    seed: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    allow_unstable_dt: bool = False,
) -> Scenario:
    """Read a scenario file; see ``parse_scenario`` for the arguments and errors."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ScenarioError(str(path), None, None, f"cannot read: {error.strerror}") from None
    except UnicodeDecodeError as error:
        line = error.object[: error.start].count(b"\n") + 1
        raise ScenarioError(
            str(path), None, line, f"not UTF-8 text (byte {error.object[error.start]:#04x})"
        ) from None
    return parse_scenario(text, str(path), seed, overrides, allow_unstable_dt)


def case_path(case: str) -> Path:
    """The packaged file of a Fig. 2 case ("a" .. "d").

    Raises:
        ScenarioError: an unknown case.
    """
    if case not in CASES:
        raise ScenarioError("--case", None, None, f"unknown case {case!r}; cases are {', '.join(CASES)}")
    return Path(str(importlib.resources.files("nsb_swarm.world") / "cases" / f"fig2{case}.toml"))


def load_case(
    case: str,
    seed: int | None = None,
    overrides: Mapping[str, Any] | None = None,
    allow_unstable_dt: bool = False,
) -> Scenario:
    """Read the packaged scenario of a Fig. 2 case; see ``parse_scenario`` for the other arguments."""
    return load_scenario(case_path(case), seed, overrides, allow_unstable_dt)


def interaction_reach(scenario: Scenario) -> float:
    """Distance beyond which two robots cannot affect each other's command, m (inf: everyone interacts).

    With a compact-support mu that is its support (or the collision distance d_c, if the collision task
    reaches further) plus a metre of slack, so that a pair at the border is listed whatever rounding the
    two ends use; robots listed but beyond it contribute an exact zero. It is inf, every robot hearing
    every other, when the stack needs the whole swarm: the barycentre task, or any task below the swarm
    task, whose Jacobian has a row towards every heard robot whatever mu gives it (mu = 0 included), so
    that far robots shape the null space left to the tasks below.
    """
    params = scenario.params
    stack = params.stack
    if "barycentre" in stack or ("swarm" in stack and stack[-1] != "swarm"):
        return math.inf
    reach = mu_support(params.mu)
    if "collision" in stack:
        reach = max(reach, params.d_c)
    if not reach < math.hypot(*scenario.arena):
        return math.inf
    return reach + 1.0


def sensed_obstacles(
    positions: np.ndarray, centres: np.ndarray, radii: np.ndarray, sensing_range: float
) -> np.ndarray:
    """(N, K) bool: True where obstacle k's surface is within ``sensing_range`` (m) of robot n."""
    if math.isinf(sensing_range):
        return np.ones((len(positions), len(centres)), dtype=bool)
    gaps = np.linalg.norm(positions[:, None, :] - centres[None], axis=-1) - radii
    return gaps <= sensing_range
