"""The project's own seeded message faults: a ``TransportWrapper`` that drops, delays, duplicates, reorders,
corrupts and partitions traffic, switched on and off while the node runs.

Each fault is described by a ``FaultSpec`` (pure, validated, frozen dataclasses) and switched on under
an id of the caller's choosing::

    transport = FaultyTransport(inner, robot_id=3, rng=np.random.default_rng(seed))
    transport.activate("loss", DropSpec(p=0.2, streams="pose"))
    ...
    transport.deactivate("loss")

Which traffic a fault touches: ``streams`` (``"all"``, one name of ``config.STREAMS`` or a tuple of
them) and ``direction``: ``"out"`` (this process's ``put``), ``"in"`` (delivery to this process's
callbacks and inboxes) or ``"both"``. An incoming message's stream is the last chunk of its key.

Composition: a message meets the active faults in a fixed order of kinds (``COMPOSITION_ORDER``), and in
activation order within a kind: partition, drop, corrupt, duplicate, reorder, delay. What is cut or lost
never exists; what survives may be damaged, then copied (a copy carries the same damage), then retimed.

Delivery: a message that no fault retimes is delivered at once, in the caller's thread. A delayed or
held-back message is delivered later by the transport's timer thread, so a Zenoh callback never waits.
Messages of one key in one direction (and, incoming, to one subscription) keep their order unless a
``ReorderSpec``, or a ``DelaySpec`` with ``fifo=False``, reorders them. Deactivating a fault releases what
it holds back; what is already delayed still lands at its time; closing discards everything pending.

Determinism: each activation takes its own child generator from ``rng`` (``Generator.spawn``) and every
decision of that fault is drawn from it, so a fault's decisions depend only on the seed, the activation
order and the messages it examines, in the order it examines them.

Queries: the replies a query gathers meet the faults as incoming messages of their key's stream (a
partition cuts the replies from the other side, a drop loses some); a reply a fault retimes comes too
late for its query and is lost. The query itself, queryables and liveliness tokens pass untouched,
except that a partition also hides the tokens of the other side: they are reported gone when it starts
and back when it ends.

Switching by simulated time: ``ScheduledFaults`` holds the faults of a schedule (any objects shaped like
``ScheduledFault``) and, told the tick a process is on, switches on exactly those whose window holds it.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from nsb_swarm.protocol.codec import peek_map
from nsb_swarm.protocol.config import STREAMS
from nsb_swarm.protocol.transport import Handle, LivelinessEvent, Sample, Transport, TransportWrapper

_LOG = logging.getLogger("nsb_swarm.protocol")

DIRECTIONS = ("out", "in", "both")
"""Values of ``FaultSpec.direction``."""

ALL_STREAMS = "all"
"""``FaultSpec.streams`` value selecting every stream."""

COUNTERS = ("seen", "dropped", "delayed", "duplicated", "reordered", "corrupted")
"""The counters each fault keeps per stream (see ``FaultyTransport.counters``)."""

DELAY_DISTRIBUTIONS = ("uniform", "normal")
"""``DelaySpec.distribution``: mean +- jitter uniformly, or normal with standard deviation jitter."""

CORRUPT_MODES = ("flip", "truncate")
"""``CorruptSpec.mode``: change ``bytes`` random bytes, or cut the payload at a random length."""


# ---------------------------------------------------------------------------------------------------------
# Specifications: pure data, validated on construction.


class FaultSpecError(ValueError):
    """A fault parameter that cannot be used.

    Attributes:
        param: the parameter's name.
        reason: what is wrong with it.
    """

    def __init__(self, param: str, reason: str) -> None:
        super().__init__(f"{param}: {reason}")
        self.param = param
        self.reason = reason


def check_real(param: str, value: Any, low: float | None = None, high: float | None = None) -> float:
    """``value`` as a finite float within [low, high] (None: unbounded).

    Raises:
        FaultSpecError: not a number (booleans are not numbers), not finite, or out of range.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise FaultSpecError(param, f"expected a number, got {type(value).__name__} {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise FaultSpecError(param, f"{number} is not finite")
    if (low is not None and number < low) or (high is not None and number > high):
        bounds = f"[{'-inf' if low is None else low}, {'inf' if high is None else high}]"
        raise FaultSpecError(param, f"{number} is outside {bounds}")
    return number


def check_integer(param: str, value: Any, low: int) -> int:
    """``value`` as an int >= ``low``.

    Raises:
        FaultSpecError: not an integer (booleans are not integers) or below ``low``.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise FaultSpecError(param, f"expected an integer, got {type(value).__name__} {value!r}")
    if value < low:
        raise FaultSpecError(param, f"{value} is below {low}")
    return int(value)


def check_choice(param: str, value: Any, choices: Sequence[str]) -> str:
    """``value`` if it is one of ``choices``.

    Raises:
        FaultSpecError: otherwise.
    """
    if value not in choices:
        raise FaultSpecError(param, f"{value!r} is not one of {', '.join(choices)}")
    return value


def check_flag(param: str, value: Any) -> bool:
    """``value`` if it is a boolean.

    Raises:
        FaultSpecError: otherwise.
    """
    if not isinstance(value, bool):
        raise FaultSpecError(param, f"expected true or false, got {type(value).__name__} {value!r}")
    return value


def check_streams(value: Any) -> str | tuple[str, ...]:
    """``"all"``, or a stream name or list of names as a tuple of names of ``config.STREAMS``.

    Raises:
        FaultSpecError: anything else.
    """
    if value == ALL_STREAMS:
        return ALL_STREAMS
    names = (value,) if isinstance(value, str) else value
    if not isinstance(names, (list, tuple)) or not names:
        raise FaultSpecError("streams", f"expected 'all', a stream name or a list of them, got {value!r}")
    for name in names:
        check_choice("streams", name, STREAMS)
    return tuple(names)


@dataclass(frozen=True, kw_only=True)
class FaultSpec:
    """What every message fault has: which traffic it touches.

    Attributes:
        streams: ``"all"``, a stream name of ``config.STREAMS`` or a tuple of them (a list is accepted).
        direction: ``"out"``, ``"in"`` or ``"both"``. The default ``"in"`` hits every receiver
            independently, as a lossy link would; ``"out"`` hits a message once for all its receivers.
    """

    streams: str | tuple[str, ...] = ALL_STREAMS
    direction: str = "in"

    def __post_init__(self) -> None:
        object.__setattr__(self, "streams", check_streams(self.streams))
        check_choice("direction", self.direction, DIRECTIONS)
        self._check()

    def _check(self) -> None:
        """Validate (and normalise) the fault's own parameters."""

    def applies(self, direction: str, stream: str) -> bool:
        """Whether a message going ``direction`` (``"out"`` or ``"in"``) on ``stream`` meets this fault."""
        return self.direction in (direction, "both") and (
            self.streams == ALL_STREAMS or stream in self.streams
        )


@dataclass(frozen=True, kw_only=True)
class DropSpec(FaultSpec):
    """Lose each message with probability ``p``.

    Attributes:
        p: drop probability, in [0, 1].
    """

    p: float

    def _check(self) -> None:
        object.__setattr__(self, "p", check_real("p", self.p, 0.0, 1.0))


@dataclass(frozen=True, kw_only=True)
class DelaySpec(FaultSpec):
    """Hold each message back for a random time, truncated at 0.

    Attributes:
        mean_s: mean delay, seconds, >= 0.
        jitter_s: spread, seconds, >= 0: the half-width of a uniform draw, or the standard deviation of a
            normal one.
        distribution: ``"uniform"`` or ``"normal"``.
        fifo: keep the messages of a key in order (a message waits for the one before it); False lets a
            short delay overtake a long one.
    """

    mean_s: float
    jitter_s: float = 0.0
    distribution: str = "uniform"
    fifo: bool = True

    def _check(self) -> None:
        object.__setattr__(self, "mean_s", check_real("mean_s", self.mean_s, 0.0))
        object.__setattr__(self, "jitter_s", check_real("jitter_s", self.jitter_s, 0.0))
        check_choice("distribution", self.distribution, DELAY_DISTRIBUTIONS)
        check_flag("fifo", self.fifo)


@dataclass(frozen=True, kw_only=True)
class DuplicateSpec(FaultSpec):
    """Deliver each message twice with probability ``p`` (the copy right after the original).

    Attributes:
        p: duplication probability, in [0, 1].
    """

    p: float

    def _check(self) -> None:
        object.__setattr__(self, "p", check_real("p", self.p, 0.0, 1.0))


@dataclass(frozen=True, kw_only=True)
class ReorderSpec(FaultSpec):
    """Hold a message back until ``window`` later messages of its key have overtaken it.

    While one message of a key is held, later ones pass (and count down its window); a held message is
    released after at most ``max_hold_s`` even if nothing follows, so nothing is held for ever.

    Attributes:
        window: how many later messages overtake the held one; 1 swaps it with the next.
        p: probability that a message (when none of its key is held) is held back, in [0, 1].
        max_hold_s: longest hold, seconds, > 0.
    """

    window: int = 1
    p: float = 1.0
    max_hold_s: float = 0.1

    def _check(self) -> None:
        object.__setattr__(self, "window", check_integer("window", self.window, 1))
        object.__setattr__(self, "p", check_real("p", self.p, 0.0, 1.0))
        object.__setattr__(self, "max_hold_s", check_real("max_hold_s", self.max_hold_s, 0.0))
        if self.max_hold_s == 0.0:
            raise FaultSpecError("max_hold_s", "must be positive")


@dataclass(frozen=True, kw_only=True)
class CorruptSpec(FaultSpec):
    """Damage each message with probability ``p``.

    A truncated payload never decodes (every strict prefix of a msgpack map is incomplete). A flipped byte
    may land inside a number and still decode, to a wrong value: the receivers' validation catches what
    it can (structure, types, shapes, ranges, non-finite numbers); the rest is a silent value error.

    Attributes:
        p: corruption probability, in [0, 1].
        bytes: how many distinct bytes ``"flip"`` changes (each XORed with a random non-zero byte), >= 1.
        mode: ``"flip"`` or ``"truncate"``.
    """

    p: float
    bytes: int = 1
    mode: str = "flip"

    def _check(self) -> None:
        object.__setattr__(self, "p", check_real("p", self.p, 0.0, 1.0))
        object.__setattr__(self, "bytes", check_integer("bytes", self.bytes, 1))
        check_choice("mode", self.mode, CORRUPT_MODES)


def _groups(value: Any) -> tuple[tuple[int, ...], ...]:
    if not isinstance(value, (list, tuple)) or len(value) < 2:
        raise FaultSpecError("groups", f"expected at least two lists of robot ids, got {value!r}")
    groups = []
    for members in value:
        if not isinstance(members, (list, tuple)) or not members:
            raise FaultSpecError("groups", f"each group is a non-empty list of robot ids, got {members!r}")
        groups.append(tuple(check_integer("groups", i, 0) for i in members))
    ids = [i for members in groups for i in members]
    twice = sorted({i for i in ids if ids.count(i) > 1})
    if twice:
        raise FaultSpecError("groups", f"robot(s) {twice} are in more than one group")
    return tuple(groups)


@dataclass(frozen=True, kw_only=True)
class PartitionSpec(FaultSpec):
    """Cut every message between processes of different groups.

    The process at the other end of a message is the robot named in its key, or the world when the key
    names this process's own robot or no robot at all (tick, control). A message is cut when both ends
    have a group and the groups differ: a robot listed in no group, and the world unless
    ``world_group`` is given, is never cut off.

    Attributes:
        groups: two or more disjoint, non-empty tuples of robot ids (lists are accepted).
        world_group: index in ``groups`` of the world's side, or None to leave the world whole.
        direction: defaults to ``"both"``.
    """

    groups: tuple[tuple[int, ...], ...]
    world_group: int | None = None
    direction: str = "both"

    def _check(self) -> None:
        object.__setattr__(self, "groups", _groups(self.groups))
        if self.world_group is not None:
            check_integer("world_group", self.world_group, 0)
            if self.world_group >= len(self.groups):
                raise FaultSpecError("world_group", f"{self.world_group} is not a group index")

    def group_of(self, robot_id: int | None) -> int | None:
        """The group index of robot ``robot_id`` (None: the world), or None when it has no group."""
        if robot_id is None:
            return self.world_group
        return next((g for g, members in enumerate(self.groups) if robot_id in members), None)

    def cuts(self, own: int | None, peer: int | None) -> bool:
        """Whether traffic between ``own`` and ``peer`` (robot ids; None: the world) is cut."""
        mine, theirs = self.group_of(own), self.group_of(peer)
        return mine is not None and theirs is not None and mine != theirs


# ---------------------------------------------------------------------------------------------------------
# Keys: which robot a key names, and which stream it carries.


def robot_in_key(key: str) -> int | None:
    """The robot id named by a key of the protocol (``{p}/{run}/robot/{i}/...`` or
    ``{p}/{run}/alive/robot/{i}``), or None for any other key."""
    chunks = key.split("/")
    at = 4 if chunks[2:4] == ["alive", "robot"] else 3 if chunks[2:3] == ["robot"] else None
    if at is None or len(chunks) <= at:
        return None
    chunk = chunks[at]
    return int(chunk) if chunk.isdecimal() and chunk.isascii() and str(int(chunk)) == chunk else None


def stream_of_key(key: str) -> str:
    """The stream of a message key: its last chunk (``.../pose`` -> ``"pose"``)."""
    return key.rsplit("/", 1)[-1]


# ---------------------------------------------------------------------------------------------------------
# The pipeline: each active fault is a stage that maps one message to zero or more.


@dataclass
class _Item:
    """One message on its way: where it goes and when.

    ``lane`` names the FIFO it belongs to (direction, key and, incoming, the subscription).
    """

    payload: bytes
    stream: str
    lane: tuple
    deliver: Callable[[bytes], None]
    delay_s: float = 0.0
    fifo: bool = True


class _Stage:
    """An active fault. ``apply`` returns what continues down the pipeline; the caller holds the lock."""

    RANK: ClassVar[int]

    def __init__(self, fault_id: str, spec: FaultSpec, rng: np.random.Generator, order: int) -> None:
        self.fault_id = fault_id
        self.spec = spec
        self.rng = rng
        self.order = (self.RANK, order)
        self.counts: defaultdict[str, Counter[str]] = defaultdict(Counter)

    def run(self, item: _Item) -> list[_Item]:
        """Count ``item`` as seen and apply the fault to it."""
        self.counts[item.stream]["seen"] += 1
        return self.apply(item)

    def apply(self, item: _Item) -> list[_Item]:
        """The fault's effect on one message."""
        raise NotImplementedError

    def count(self, item: _Item, what: str) -> None:
        self.counts[item.stream][what] += 1

    def release(self) -> list[_Item]:
        """Messages held back, handed on when the fault is deactivated."""
        return []


class _Partition(_Stage):
    RANK = 0

    def __init__(self, *args: Any, own: int | None, until_tick: int | None) -> None:
        super().__init__(*args)
        self.own = own
        self.until_tick = until_tick

    def apply(self, item: _Item) -> list[_Item]:
        # The other end is the robot in the key, or the world when the key names none or this very robot.
        peer = robot_in_key(item.lane[-1])
        peer = None if peer == self.own else peer
        if not self.spec.cuts(self.own, peer) or (peer is None and self._past_the_window(item)):
            return [item]
        self.count(item, "dropped")
        return []

    def _past_the_window(self, item: _Item) -> bool:
        """Whether ``item`` comes from the world for a tick after this partition's window. The world is
        the run's clock: a robot cut off from it gets no tick to switch its faults by, and would keep
        its side of the cut for ever; the world's first message past the window, sent once the world
        has healed its own side, heals this one (the robot switches its faults by that tick)."""
        if self.until_tick is None or item.lane[0] != "in":
            return False
        fields = peek_map(item.payload)
        tick = None if fields is None else fields.get("tick")
        return type(tick) is int and tick >= self.until_tick


class _Drop(_Stage):
    RANK = 1

    def apply(self, item: _Item) -> list[_Item]:
        if self.rng.random() < self.spec.p:
            self.count(item, "dropped")
            return []
        return [item]


class _Corrupt(_Stage):
    RANK = 2

    def apply(self, item: _Item) -> list[_Item]:
        if self.rng.random() >= self.spec.p or not item.payload:
            return [item]
        self.count(item, "corrupted")
        damaged = self._truncate(item.payload) if self.spec.mode == "truncate" else self._flip(item.payload)
        return [_replace(item, payload=damaged)]

    def _truncate(self, payload: bytes) -> bytes:
        return payload[: int(self.rng.integers(0, len(payload)))]

    def _flip(self, payload: bytes) -> bytes:
        buffer = bytearray(payload)
        k = min(self.spec.bytes, len(buffer))
        positions = self.rng.choice(len(buffer), size=k, replace=False)
        masks = self.rng.integers(1, 256, size=k)
        for position, mask in zip(positions, masks, strict=True):
            buffer[position] ^= int(mask)
        return bytes(buffer)


class _Duplicate(_Stage):
    RANK = 3

    def apply(self, item: _Item) -> list[_Item]:
        if self.rng.random() < self.spec.p:
            self.count(item, "duplicated")
            return [item, _replace(item)]
        return [item]


@dataclass
class _Held:
    item: _Item
    remaining: int
    token: object = field(default_factory=object)


class _Reorder(_Stage):
    RANK = 4

    def __init__(self, *args: Any, on_timeout: Callable[[_Reorder, tuple, object], None]) -> None:
        super().__init__(*args)
        self.held: dict[tuple, _Held] = {}
        self.on_timeout = on_timeout

    def apply(self, item: _Item) -> list[_Item]:
        held = self.held.get(item.lane)
        if held is not None:
            held.remaining -= 1
            if held.remaining > 0:
                return [item]
            del self.held[item.lane]
            return [item, held.item]
        if self.rng.random() < self.spec.p:
            self.count(item, "reordered")
            held = self.held[item.lane] = _Held(item, self.spec.window)
            self.on_timeout(self, item.lane, held.token)
            return []
        return [item]

    def expire(self, lane: tuple, token: object) -> list[_Item]:
        """The message held on ``lane`` if it is still the one the timer was set for."""
        held = self.held.get(lane)
        if held is None or held.token is not token:
            return []
        del self.held[lane]
        return [held.item]

    def release(self) -> list[_Item]:
        items = [held.item for held in self.held.values()]
        self.held.clear()
        return items


class _Delay(_Stage):
    RANK = 5

    def apply(self, item: _Item) -> list[_Item]:
        spec = self.spec
        if spec.distribution == "uniform":
            draw = spec.mean_s + spec.jitter_s * (2.0 * self.rng.random() - 1.0)
        else:
            draw = spec.mean_s + spec.jitter_s * self.rng.standard_normal()
        delay = max(0.0, float(draw))
        if delay > 0.0:
            self.count(item, "delayed")
        return [_replace(item, delay_s=item.delay_s + delay, fifo=item.fifo and spec.fifo)]


def _replace(item: _Item, **changes: Any) -> _Item:
    return _Item(**{**item.__dict__, **changes})


_STAGES: dict[type[FaultSpec], type[_Stage]] = {
    PartitionSpec: _Partition,
    DropSpec: _Drop,
    CorruptSpec: _Corrupt,
    DuplicateSpec: _Duplicate,
    ReorderSpec: _Reorder,
    DelaySpec: _Delay,
}

COMPOSITION_ORDER: tuple[type[FaultSpec], ...] = tuple(sorted(_STAGES, key=lambda spec: _STAGES[spec].RANK))
"""The order in which faults of different kinds meet a message."""


# ---------------------------------------------------------------------------------------------------------
# Timer thread.


class _Timer:
    """One daemon thread running callbacks at their due times (seconds of ``clock``), outside its lock."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self._clock = clock
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stopped = False

    def call_at(self, due: float, callback: Callable[[], None]) -> None:
        """Run ``callback`` at ``due``; ties run in the order they were set. Ignored once closed."""
        with self._cond:
            if self._stopped:
                return
            heapq.heappush(self._heap, (due, next(self._seq), callback))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="nsb-faults", daemon=True)
                self._thread.start()
            self._cond.notify()

    def close(self) -> None:
        """Stop the thread and discard what is pending; waits for a callback in progress."""
        with self._cond:
            self._stopped = True
            self._heap.clear()
            self._cond.notify()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)

    def _run(self) -> None:
        while (callback := self._next()) is not None:
            try:
                callback()
            except Exception:
                _LOG.warning("a delayed delivery failed", exc_info=True)

    def _next(self) -> Callable[[], None] | None:
        with self._cond:
            while not self._stopped:
                if not self._heap:
                    self._cond.wait()
                    continue
                wait = self._heap[0][0] - self._clock()
                if wait > 0:
                    self._cond.wait(wait)
                    continue
                return heapq.heappop(self._heap)[2]
            return None


# ---------------------------------------------------------------------------------------------------------
# The transport.


class FaultyTransport(TransportWrapper):
    """A transport whose traffic suffers the faults activated on it (see the module docstring)."""

    def __init__(
        self,
        inner: Transport,
        robot_id: int | None,
        rng: np.random.Generator,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Wrap ``inner`` (which this transport now owns).

        Args:
            inner: the transport that carries the bytes.
            robot_id: the robot this process is, or None for the world (used by partitions).
            rng: the seeded generator every decision comes from.
            clock: monotonic clock in seconds, running at the rate of real time (delays are real time).
        """
        super().__init__(inner)
        self.robot_id = robot_id
        self._rng = rng
        self._clock = clock
        self._lock = threading.Lock()
        self._put_lock = threading.Lock()
        self._timer = _Timer(clock)
        self._stages: list[_Stage] = []
        self._retired: list[_Stage] = []
        self._activations = itertools.count()
        self._lanes = itertools.count()
        self._pending: Counter[tuple] = Counter()
        self._last_due: dict[tuple, float] = {}
        self._watchers: list[_Watcher] = []

    # --- switching faults ---

    def activate(self, fault_id: str, spec: FaultSpec, until_tick: int | None = None) -> None:
        """Switch ``spec`` on under ``fault_id``; ``until_tick``: a partition's first tick after its window,
        from which on the world's messages pass (None: until it is switched off).

        Raises:
            ValueError: ``fault_id`` is already active.
            TypeError: ``spec`` is not one of the fault specifications of this module.
        """
        if type(spec) not in _STAGES:
            raise TypeError(f"not a fault specification: {spec!r}")
        with self._lock:
            if any(stage.fault_id == fault_id for stage in self._stages):
                raise ValueError(f"fault {fault_id!r} is already active")
            stage = self._new_stage(fault_id, spec, until_tick)
            hidden = self._hidden_tokens()
            self._stages = sorted([*self._stages, stage], key=lambda s: s.order)
            events = self._visibility_changes(hidden)
        self._notify(events)

    def deactivate(self, fault_id: str) -> bool:
        """Switch fault ``fault_id`` off; messages it holds back go on at once. Returns whether it was on."""
        with self._lock:
            stage = next((s for s in self._stages if s.fault_id == fault_id), None)
            if stage is None:
                return False
            hidden = self._hidden_tokens()
            self._stages = [s for s in self._stages if s is not stage]
            self._retired.append(stage)
            now = self._flow(stage.release(), after=stage.order)
            events = self._visibility_changes(hidden)
        _deliver(now)
        self._notify(events)
        return True

    @property
    def active(self) -> dict[str, FaultSpec]:
        """The faults switched on now, by id, in the order they meet a message."""
        with self._lock:
            return {stage.fault_id: stage.spec for stage in self._stages}

    def counters(self) -> dict[str, dict[str, dict[str, int]]]:
        """fault id -> stream -> counter (every name of ``COUNTERS``) -> count, for every fault ever
        activated on this transport (a fault activated twice under one id adds up)."""
        out: dict[str, dict[str, dict[str, int]]] = {}
        with self._lock:
            for stage in [*self._retired, *self._stages]:
                streams = out.setdefault(stage.fault_id, {})
                for stream, counts in stage.counts.items():
                    total = streams.setdefault(stream, dict.fromkeys(COUNTERS, 0))
                    for name in COUNTERS:
                        total[name] += counts[name]
        return out

    def _new_stage(self, fault_id: str, spec: FaultSpec, until_tick: int | None) -> _Stage:
        args = (fault_id, spec, self._rng.spawn(1)[0], next(self._activations))
        if isinstance(spec, PartitionSpec):
            return _Partition(*args, own=self.robot_id, until_tick=until_tick)
        if isinstance(spec, ReorderSpec):
            return _Reorder(*args, on_timeout=self._hold_timer)
        return _STAGES[type(spec)](*args)

    # --- traffic ---

    def put(self, key: str, payload: bytes, stream: str) -> None:
        self._check_open()
        item = _Item(payload, stream, ("out", key), lambda data: self._inner_put(key, data, stream))
        _deliver(self._enter(item))

    def subscribe_callback(self, keyexpr: str, callback: Callable[[Sample], None]) -> Handle:
        self._check_open()
        lane = next(self._lanes)

        def on_sample(sample: Sample) -> None:
            key = sample.key
            item = _Item(
                sample.payload,
                stream_of_key(key),
                ("in", lane, key),
                lambda data: callback(Sample(key, data)),
            )
            _deliver(self._enter(item))

        return self.inner.subscribe_callback(keyexpr, on_sample)

    def liveliness_callback(self, keyexpr: str, callback: Callable[[LivelinessEvent], None]) -> Handle:
        self._check_open()
        watcher = _Watcher(callback)
        with self._lock:
            self._watchers.append(watcher)

        def on_event(event: LivelinessEvent) -> None:
            with self._lock:
                forward = watcher.update(event, self._token_hidden(event.key))
            if forward:
                callback(event)

        handle = self.inner.liveliness_callback(keyexpr, on_event)
        handle.also(lambda: self._forget(watcher))
        return handle

    async def query(self, selector: str, timeout: float) -> list[Sample]:
        self._check_open()
        replies = await self.inner.query(selector, timeout)
        heard: list[Sample] = []
        lane = next(self._lanes)
        for sample in replies:
            key = sample.key
            item = _Item(
                sample.payload,
                stream_of_key(key),
                ("in", lane, key),
                lambda data, key=key: heard.append(Sample(key, data)),
            )
            _deliver(self._enter(item))
        return list(heard)  # a copy: what a fault delivers later is not for this query

    def _inner_put(self, key: str, payload: bytes, stream: str) -> None:
        # Delayed puts come from the timer thread while the loop puts too; publisher caches are not locked.
        with self._put_lock:
            self.inner.put(key, payload, stream)

    def _enter(self, item: _Item) -> list[_Item]:
        """Run a new message through the faults; returns what is due now (to deliver outside the lock)."""
        with self._lock:
            if not self._stages and not self._pending:
                return [item]
            return self._flow([item], after=None)

    def _flow(self, items: list[_Item], after: tuple | None) -> list[_Item]:
        """Pass ``items`` through the stages ordered after ``after`` (all when None); lock held."""
        for stage in self._stages:
            if after is not None and stage.order <= after:
                continue
            flowing = []
            for item in items:
                flowing += stage.run(item) if stage.spec.applies(item.lane[0], item.stream) else [item]
            items = flowing
        return self._dispatch(items)

    def _dispatch(self, items: list[_Item]) -> list[_Item]:
        """Deliver now what is due and has nothing before it on its lane; time the rest. Lock held."""
        now = self._clock()
        immediate = []
        for item in items:
            due = now + item.delay_s
            if item.fifo:
                due = max(due, self._last_due.get(item.lane, due))
            if due <= now and not self._pending[item.lane]:
                immediate.append(item)
                continue
            if item.fifo:
                self._last_due[item.lane] = due
            self._pending[item.lane] += 1
            self._timer.call_at(due, lambda item=item: self._deliver_late(item))
        return immediate

    def _deliver_late(self, item: _Item) -> None:
        try:
            item.deliver(item.payload)
        finally:
            with self._lock:
                self._pending[item.lane] -= 1
                if not self._pending[item.lane]:
                    del self._pending[item.lane]
                    self._last_due.pop(item.lane, None)

    def _hold_timer(self, stage: _Reorder, lane: tuple, token: object) -> None:
        due = self._clock() + stage.spec.max_hold_s
        self._timer.call_at(due, lambda: self._expire(stage, lane, token))

    def _expire(self, stage: _Reorder, lane: tuple, token: object) -> None:
        with self._lock:
            now = self._flow(stage.expire(lane, token), after=stage.order)
        _deliver(now)

    # --- liveliness under partitions ---

    def _token_hidden(self, key: str) -> bool:
        peer = robot_in_key(key)
        return any(
            isinstance(stage.spec, PartitionSpec) and stage.spec.cuts(self.robot_id, peer)
            for stage in self._stages
        )

    def _hidden_tokens(self) -> list[set[str]]:
        return [{key for key in watcher.alive if self._token_hidden(key)} for watcher in self._watchers]

    def _visibility_changes(self, hidden_before: list[set[str]]) -> list[tuple[_Watcher, LivelinessEvent]]:
        """Events that tell each watcher about tokens a change of partitions hid or showed; lock held."""
        events = []
        for watcher, before in zip(self._watchers, hidden_before, strict=True):
            after = {key for key in watcher.alive if self._token_hidden(key)}
            events += [(watcher, LivelinessEvent(key, alive=False)) for key in sorted(after - before)]
            events += [(watcher, LivelinessEvent(key, alive=True)) for key in sorted(before - after)]
        return events

    @staticmethod
    def _notify(events: list[tuple[_Watcher, LivelinessEvent]]) -> None:
        for watcher, event in events:
            watcher.callback(event)

    def _forget(self, watcher: _Watcher) -> None:
        with self._lock:
            self._watchers = [w for w in self._watchers if w is not watcher]

    def _shutdown(self) -> None:
        self._timer.close()
        super()._shutdown()


class _Watcher:
    """A liveliness callback and the tokens it would see without partitions."""

    def __init__(self, callback: Callable[[LivelinessEvent], None]) -> None:
        self.callback = callback
        self.alive: set[str] = set()

    def update(self, event: LivelinessEvent, hidden: bool) -> bool:
        """Record ``event``; returns whether to pass it on (not while a partition hides its key)."""
        if event.alive:
            self.alive.add(event.key)
        else:
            self.alive.discard(event.key)
        return not hidden


def _deliver(items: list[_Item]) -> None:
    for item in items:
        item.deliver(item.payload)


# ---------------------------------------------------------------------------------------------------------
# Switching faults by simulated time.

TICK_TOLERANCE = 1e-9
"""Fraction of a step forgiven when a time is turned into a tick (``10.0 / 0.1`` is not exactly 100)."""


def first_tick(t: float, dt: float) -> int:
    """The first tick whose simulated time k dt is at or after ``t`` (both seconds)."""
    return max(0, math.ceil(t / dt - TICK_TOLERANCE))


class ScheduledFault(Protocol):
    """A fault of a resolved schedule as a process sees it; ``deploy.schedule.FaultEvent`` is one.

    Attributes:
        fault_id: unique within the schedule.
        fault: the fault's name.
        start_s: start, seconds of simulated time.
        end_s: end, seconds of simulated time; None: never.
        robot_ids: the robots it names.
        params: its parameters (a ``FaultSpec`` for a message fault).
        world: whether it targets the world.
        entry: the schedule entry it came from.
    """

    @property
    def fault_id(self) -> str: ...
    @property
    def fault(self) -> str: ...
    @property
    def start_s(self) -> float: ...
    @property
    def end_s(self) -> float | None: ...
    @property
    def robot_ids(self) -> tuple[int, ...]: ...
    @property
    def params(self) -> Any: ...
    @property
    def world(self) -> bool: ...
    @property
    def entry(self) -> int: ...


def is_active(event: ScheduledFault, tick: int, dt: float) -> bool:
    """Whether ``event`` is in force at ``tick`` (step ``dt``, s): from the first tick at or after its start
    up to, not including, the first tick at or after its end."""
    if tick < first_tick(event.start_s, dt):
        return False
    return event.end_s is None or tick < first_tick(event.end_s, dt)


class ScheduledFaults:
    """The message faults of a schedule, switched on a ``FaultyTransport`` as simulated time goes.

    ``advance(tick)`` leaves exactly the faults in force at ``tick`` switched on, whichever tick came
    before: a run that goes back to an earlier tick (a world that resumes) switches back too.
    """

    def __init__(self, transport: FaultyTransport, events: Sequence[ScheduledFault], dt: float) -> None:
        """Hold ``events`` (their ``params`` are ``FaultSpec``s) for ``transport``; ``dt`` is the step, s.

        Raises:
            TypeError: an event whose params are not a message fault's specification.
        """
        for event in events:
            if type(event.params) not in _STAGES:
                raise TypeError(f"{event.fault_id}: not a message fault: {event.params!r}")
        self.transport = transport
        self.events = tuple(events)
        self.dt = dt
        self._on: set[str] = set()

    def advance(self, tick: int) -> tuple[list[ScheduledFault], list[ScheduledFault]]:
        """Switch the faults for ``tick``; returns the events switched on and those switched off."""
        started, ended = [], []
        for event in self.events:
            wanted = is_active(event, tick, self.dt)
            if wanted and event.fault_id not in self._on:
                until = None if event.end_s is None else first_tick(event.end_s, self.dt)
                self.transport.activate(event.fault_id, event.params, until)
                self._on.add(event.fault_id)
                started.append(event)
            elif not wanted and event.fault_id in self._on:
                self.transport.deactivate(event.fault_id)
                self._on.discard(event.fault_id)
                ended.append(event)
        return started, ended

    def counters(self) -> dict[str, float]:
        """The transport's counters flattened for telemetry: ``fault.<id>.<stream>.<counter>`` -> count."""
        return {
            f"fault.{fault_id}.{stream}.{name}": float(count)
            for fault_id, streams in self.transport.counters().items()
            for stream, counts in streams.items()
            for name, count in counts.items()
        }
