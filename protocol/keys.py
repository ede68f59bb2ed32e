"""Key expressions of the protocol, and the small subset of Zenoh's key-expression algebra we rely on.

Every key of a run starts with ``{prefix}/{run_id}`` so that runs (and tests run in parallel) never hear
each other. Robot ids are key chunks: ``{prefix}/{run_id}/robot/*/pose`` is the swarm's pose stream and
``{prefix}/{run_id}/robot/7/**`` is everything robot 7 sends or receives. Liveliness tokens live under
``{prefix}/{run_id}/alive/...``. See PROTOCOL.md for the full table.
"""

from __future__ import annotations

import functools

PROTOCOL_VERSION = 1
"""The protocol's major version, carried in every message as ``"v"``; receivers drop any other value."""

_FORBIDDEN_IN_CHUNK = frozenset("/*$?#")
_FORBIDDEN_ANYWHERE = frozenset("$?#")


def validate_chunk(chunk: str, what: str = "key chunk") -> str:
    """Check that ``chunk`` is a valid literal key chunk (no wildcard, no separator).

    Args:
        chunk: the candidate chunk, for example a run id or a prefix.
        what: what the chunk is, for the error message.

    Returns:
        ``chunk`` unchanged.

    Raises:
        ValueError: if ``chunk`` is not a non-empty string free of ``/ * $ ? #``.
    """
    if not isinstance(chunk, str) or not chunk:
        raise ValueError(f"{what} must be a non-empty string, got {chunk!r}")
    bad = sorted(set(chunk) & _FORBIDDEN_IN_CHUNK)
    if bad:
        raise ValueError(f"{what} {chunk!r} contains forbidden character(s) {' '.join(bad)}")
    if chunk.startswith("@"):
        # Zenoh treats '@' chunks as verbatim: '**' would no longer match across them.
        raise ValueError(f"{what} {chunk!r} must not start with '@'")
    return chunk


def validate_keyexpr(keyexpr: str) -> str:
    """Check that ``keyexpr`` is a canonical key expression of the subset this project uses.

    The subset: non-empty chunks separated by ``/``; a chunk is either a literal (no ``* $ ? #``), ``*``
    (exactly one chunk) or ``**`` (zero or more chunks); ``**/**`` and ``**/*`` are not canonical (Zenoh
    wants ``**`` and ``*/**``). Zenoh's sub-chunk wildcard ``$*`` and verbatim chunks ``@...`` are
    outside the subset.

    Returns:
        ``keyexpr`` unchanged.

    Raises:
        ValueError: with the rule broken.
    """
    if not isinstance(keyexpr, str) or not keyexpr:
        raise ValueError(f"key expression must be a non-empty string, got {keyexpr!r}")
    bad = sorted(set(keyexpr) & _FORBIDDEN_ANYWHERE)
    if bad:
        raise ValueError(f"key expression {keyexpr!r} contains forbidden character(s) {' '.join(bad)}")
    chunks = keyexpr.split("/")
    if "" in chunks:
        raise ValueError(f"key expression {keyexpr!r} has an empty chunk (or a leading/trailing '/')")
    for chunk in chunks:
        if "*" in chunk and chunk not in ("*", "**"):
            raise ValueError(f"key expression {keyexpr!r}: '*' must fill a whole chunk, got {chunk!r}")
        if chunk.startswith("@"):
            raise ValueError(f"key expression {keyexpr!r}: verbatim chunks ('@...') are outside the subset")
    for first, second in zip(chunks, chunks[1:], strict=False):
        if first == "**" and second in ("*", "**"):
            raise ValueError(f"key expression {keyexpr!r} is not canonical: write '*/**' or '**'")
    return keyexpr


def concrete_key(key: str) -> str:
    """Check that ``key`` is a valid key without wildcards (what ``put``, tokens and ``serve`` take).

    Raises:
        ValueError: invalid key expression, or one containing ``*``.
    """
    if "*" in validate_keyexpr(key):
        raise ValueError(f"{key!r} is a key expression with wildcards; a concrete key is needed here")
    return key


def selector_key(selector: str) -> str:
    """The key expression of a selector ``keyexpr[?parameters]``, validated."""
    return validate_keyexpr(selector.split("?", 1)[0])


def intersects(a: str, b: str) -> bool:
    """Whether two key expressions of the subset (see ``validate_keyexpr``) match a common key.

    Same answer as ``zenoh.KeyExpr(a).intersects(b)`` on that subset, without a Zenoh import.
    """
    return _intersects(tuple(validate_keyexpr(a).split("/")), tuple(validate_keyexpr(b).split("/")))


@functools.lru_cache(maxsize=4096)
def _intersects(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a or not b:
        return all(chunk == "**" for chunk in a + b)
    if a[0] == "**":
        return _intersects(a[1:], b) or _intersects(a, b[1:])
    if b[0] == "**":
        return _intersects(a, b[1:]) or _intersects(a[1:], b)
    if a[0] == b[0] or "*" in (a[0], b[0]):
        return _intersects(a[1:], b[1:])
    return False


def _robot_index(i: int) -> int:
    if isinstance(i, bool) or not isinstance(i, int) or i < 0:
        raise ValueError(f"robot id must be a non-negative integer, got {i!r}")
    return i


class Keys:
    """Every key and key expression of one run.

    Attributes:
        root: ``{prefix}/{run_id}``, the start of every key of the run.
        scenario: the latched scenario, served by the world's queryable.
        tick: world -> all: tick announcements.
        control: world -> all: run control (start, stop, pause, resume).
        world_alive: the world's liveliness token.
        poses: every robot's pose stream (wildcard).
        commands: every robot's velocity commands (wildcard).
        telemetry_all: every robot's telemetry (wildcard).
        robots_alive: every robot's liveliness token (wildcard).
    """

    def __init__(self, run_id: str, prefix: str = "nsb") -> None:
        """Build the keys of run ``run_id``.

        Args:
            run_id: the run's id, a single key chunk (no ``/ * $ ? #``).
            prefix: the project's key prefix, a single key chunk.

        Raises:
            ValueError: if ``run_id`` or ``prefix`` is not a valid single chunk.
        """
        self.run_id = validate_chunk(run_id, "run id")
        self.prefix = validate_chunk(prefix, "key prefix")
        self.root = f"{prefix}/{run_id}"
        self.scenario = f"{self.root}/scenario"
        self.tick = f"{self.root}/tick"
        self.control = f"{self.root}/control"
        self.world_alive = f"{self.root}/alive/world"
        self.poses = f"{self.root}/robot/*/pose"
        self.commands = f"{self.root}/robot/*/command"
        self.telemetry_all = f"{self.root}/robot/*/telemetry"
        self.robots_alive = f"{self.root}/alive/robot/*"
        self._robot_prefix = f"{self.root}/robot/"
        self._alive_prefix = f"{self.root}/alive/robot/"

    def __repr__(self) -> str:
        return f"Keys(run_id={self.run_id!r}, prefix={self.prefix!r})"

    def robot(self, i: int) -> str:
        """``.../robot/{i}/**``: everything sent to or by robot ``i``."""
        return f"{self._robot_prefix}{_robot_index(i)}/**"

    def state(self, i: int) -> str:
        """World -> robot ``i``: its sensed state for a tick."""
        return f"{self._robot_prefix}{_robot_index(i)}/state"

    def pose(self, i: int) -> str:
        """Robot ``i`` -> swarm: its pose."""
        return f"{self._robot_prefix}{_robot_index(i)}/pose"

    def command(self, i: int) -> str:
        """Robot ``i`` -> world: its velocity command."""
        return f"{self._robot_prefix}{_robot_index(i)}/command"

    def telemetry(self, i: int) -> str:
        """Robot ``i`` -> anyone: its telemetry."""
        return f"{self._robot_prefix}{_robot_index(i)}/telemetry"

    def alive(self, i: int) -> str:
        """Robot ``i``'s liveliness token."""
        return f"{self._alive_prefix}{_robot_index(i)}"

    def robot_id(self, key: str) -> int:
        """The robot id in any robot key of this run (``.../robot/{i}/...`` or ``.../alive/robot/{i}``).

        Raises:
            ValueError: if ``key`` is not a robot key of this run, or its id chunk is not a canonical
                non-negative decimal integer (``7``, not ``07`` or ``+7``).
        """
        for start in (self._robot_prefix, self._alive_prefix):
            if key.startswith(start):
                chunk = key[len(start) :].split("/", 1)[0]
                if chunk.isdecimal() and chunk.isascii() and str(int(chunk)) == chunk:
                    return int(chunk)
                raise ValueError(f"key {key!r}: robot id chunk {chunk!r} is not a non-negative integer")
        raise ValueError(f"key {key!r} is not a robot key of run {self.root!r}")


class RobotIds:
    """``Keys.robot_id`` of the keys a process hears, remembered (it hears the same few keys every tick),
    with -1 for a key that is not a robot key of the run."""

    LIMIT = 4096
    """Keys remembered at most: a stream of foreign keys must not grow the memory without bound."""

    def __init__(self, keys: Keys) -> None:
        """Look ids up in ``keys``."""
        self.keys = keys
        self._ids: dict[str, int] = {}

    def __call__(self, key: str) -> int:
        """The robot id in ``key``, or -1."""
        robot = self._ids.get(key)
        if robot is None:
            try:
                robot = self.keys.robot_id(key)
            except ValueError:
                robot = -1
            if len(self._ids) < self.LIMIT:
                self._ids[key] = robot
        return robot
