"""The nemesis: the faults an experiment's runner applies itself, at the scheduled simulated times.

Message, sensing and actuation faults are applied by the processes (``--faults``); process faults, the
world's crash and the kernel's packet drop are applied from outside by the runner, which has no Zenoh
session and follows simulated time through the world's tick file (``world --tick-file``). The plan is
pure: every fault event becomes one or two ``Action`` s, each due at a tick. ``Nemesis`` hands each due
action to a ``Target`` (the running swarm, or a fake in tests) and records what was done, when, at which
tick and to which processes.

| fault | at its start | at its end |
|---|---|---|
| crash | SIGKILL | |
| pause | SIGSTOP | SIGCONT |
| leave | SIGTERM | |
| restart | SIGKILL | the robot is started again with the same flags |
| world_crash | SIGKILL the world, wait ``down_s`` (wall time), start it again with ``--resume`` | |
| net_drop | install the kernel drop rule on the target's TCP ports | remove it |

A restart's downtime ``down_s`` is simulated time (the schedule's ``end_s``): the rest of the swarm runs
on meanwhile. A world crash's downtime is wall time: while the world is down, simulated time stands still.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from nsb_swarm.deploy.schedule import FaultEvent, first_overlap
from nsb_swarm.protocol.faults import first_tick

RUNNER_FAULTS = ("crash", "pause", "leave", "restart", "world_crash", "net_drop")
"""The faults the runner applies; the processes apply every other one themselves."""

KILL, STOP, CONT, TERM, START, CRASH_WORLD, DROP, HEAL = (
    "kill",
    "stop",
    "cont",
    "term",
    "start",
    "crash_world",
    "drop",
    "heal",
)
"""The verbs of the plan's actions."""

_ENDS = (CONT, START, HEAL)

_SIGNALS = {KILL: signal.SIGKILL, STOP: signal.SIGSTOP, CONT: signal.SIGCONT, TERM: signal.SIGTERM}

_VERBS: dict[str, tuple[str, str | None]] = {
    "crash": (KILL, None),
    "pause": (STOP, CONT),
    "leave": (TERM, None),
    "restart": (KILL, START),
    "world_crash": (CRASH_WORLD, None),
    "net_drop": (DROP, HEAL),
}
"""Fault -> (verb at its start, verb at its end or None)."""


@dataclass(frozen=True)
class Action:
    """One thing the runner does to the swarm.

    Attributes:
        tick: due once the world is on this tick or a later one; None: when the run ends (the end of a
            lasting fault that has none, so that what it did is undone and counted).
        t: the scheduled simulated time, seconds (None with ``tick``).
        verb: what is done (``KILL``, ``STOP``, ...).
        event: the fault event it belongs to.
        index: the event's place in the resolved schedule.
    """

    tick: int | None
    t: float | None
    verb: str
    event: FaultEvent
    index: int


def plan(events: Sequence[FaultEvent], dt: float) -> list[Action]:
    """The runner's actions for a resolved schedule, in the order they fall due.

    Args:
        events: the resolved schedule (``schedule.resolve``); faults the processes apply are skipped.
        dt: the scenario's step, seconds.

    Raises:
        ValueError: two faults overlap that may not (``schedule.first_overlap``).
    """
    actions = []
    for index, event in enumerate(events):
        if event.fault not in RUNNER_FAULTS:
            continue
        begin, end = _VERBS[event.fault]
        actions.append(Action(first_tick(event.start_s, dt), event.start_s, begin, event, index))
        if end is not None:
            ends = None if event.end_s is None else first_tick(event.end_s, dt)
            actions.append(Action(ends, event.end_s, end, event, index))
    clash = first_overlap(events)
    if clash is not None:
        first, second, why = clash
        raise ValueError(f"{first.fault} entries {first.entry} and {second.entry} overlap: {why}")
    return sorted(actions, key=lambda a: (math.inf if a.tick is None else a.tick, a.index, a.verb in _ENDS))


@dataclass(frozen=True)
class TickReading:
    """What the world's tick file says: it is on ``tick`` (simulated time ``t``, s) since ``wall``
    (``time.time()``, s)."""

    tick: int
    t: float
    wall: float


def read_tick_file(path: Path) -> TickReading | None:
    """The tick file's content, or None while it does not exist (the world writes it atomically)."""
    try:
        data = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    return TickReading(int(data["tick"]), float(data["t"]), float(data["wall"]))


class Target(Protocol):
    """What the nemesis acts on: the processes of a running swarm."""

    def signal_robots(self, robot_ids: Sequence[int], sig: signal.Signals) -> dict[int, int]:
        """Send ``sig`` to each robot's process that is still running; returns robot id -> pid signalled
        (a robot whose process has exited is left out)."""
        ...

    def start_robot(self, robot_id: int) -> int:
        """Start the robot's process again with its original flags; returns the new pid."""
        ...

    def crash_world(self, down_s: float) -> dict[str, Any]:
        """SIGKILL the world, wait ``down_s`` (wall time, s), start it again resuming the run."""
        ...

    def drop(self, robot_ids: Sequence[int], world: bool, p: float) -> dict[str, Any]:
        """Install the kernel drop rule with probability ``p`` on the targets' TCP ports."""
        ...

    def heal(self) -> dict[str, Any]:
        """Remove the kernel drop rule; returns what it matched and dropped."""
        ...


class Nemesis:
    """Applies a plan's actions to a target as the world's ticks reach them, and records each one.

    Attributes:
        pending: the actions not applied yet, in order.
        applied: one record per action applied (see ``apply``).
    """

    def __init__(
        self, actions: Iterable[Action], target: Target, clock: Callable[[], float] = time.time
    ) -> None:
        """Hold ``actions`` (as ``plan`` orders them) for ``target``; ``clock`` gives wall time, s."""
        self.pending = list(actions)
        self.target = target
        self.clock = clock
        self.applied: list[dict[str, Any]] = []

    def due(self, tick: int) -> list[Action]:
        """Take the pending actions due at ``tick`` (the world's current tick) out of ``pending``."""
        ready = [a for a in self.pending if a.tick is not None and a.tick <= tick]
        self.pending = [a for a in self.pending if a not in ready]
        return ready

    def poll(self, reading: TickReading | None) -> list[dict[str, Any]]:
        """Apply every action due at the reading's tick; returns their records (nothing before the first
        reading)."""
        if reading is None:
            return []
        return [self.apply(action, reading) for action in self.due(reading.tick)]

    def apply(self, action: Action, reading: TickReading) -> dict[str, Any]:
        """Do ``action`` now and record it.

        Returns:
            The record: entry, fault, verb, robots, world, the scheduled time and tick, the tick and
            simulated time the world was on, the wall time (s) the action was taken, and what the
            target reported (pids, packet counts, ...). A failure is recorded with its ``error``.
        """
        event = action.event
        record: dict[str, Any] = {
            "entry": event.entry,
            "index": action.index,
            "fault": event.fault,
            "verb": action.verb,
            "robot_ids": list(event.robot_ids),
            "world": event.world,
            "scheduled_t": action.t,
            "scheduled_tick": action.tick,
            "tick": reading.tick,
            "t": reading.t,
            "wall": self.clock(),
        }
        try:
            record.update(self._do(action))
        except (OSError, RuntimeError, ValueError) as error:
            record["error"] = f"{type(error).__name__}: {error}"
        record["done_wall"] = self.clock()
        self.applied.append(record)
        return record

    def _do(self, action: Action) -> dict[str, Any]:
        event, verb = action.event, action.verb
        if verb in _SIGNALS:
            pids = self.target.signal_robots(event.robot_ids, _SIGNALS[verb])
            done = {"signal": _SIGNALS[verb].name, "pids": {str(i): pid for i, pid in pids.items()}}
            gone = [i for i in event.robot_ids if i not in pids]
            if gone:
                done["error"] = f"robot(s) {gone} had already exited: not signalled"
            return done
        if verb == START:
            return {"pids": {str(i): self.target.start_robot(i) for i in event.robot_ids}}
        if verb == CRASH_WORLD:
            return self.target.crash_world(event.params.down_s)
        if verb == DROP:
            return self.target.drop(event.robot_ids, event.world, event.params.p)
        return self.target.heal()


# ---------------------------------------------------------------------------------------------------------
# The TCP ports of a process, for the kernel drop rule.


def socket_inodes(pid: int) -> set[int]:
    """The inodes of the sockets process ``pid`` holds open (from ``/proc/<pid>/fd``)."""
    inodes = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            link = os.readlink(fd)
        except OSError:  # closed while we looked
            continue
        if link.startswith("socket:["):
            inodes.add(int(link[len("socket:[") : -1]))
    return inodes


def local_ports(table: str, inodes: set[int]) -> set[int]:
    """The local ports of the sockets with ``inodes`` in a ``/proc/net/tcp`` (or tcp6) table.

    Args:
        table: the table's text: a header line, then one socket a line, the local address (hex
            ``ADDR:PORT``) second and the inode tenth.
        inodes: the sockets of interest.
    """
    ports = set()
    for line in table.splitlines()[1:]:
        fields = line.split()
        if len(fields) > 9 and int(fields[9]) in inodes:
            ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def tcp_ports(pid: int) -> set[int]:
    """Every local TCP port of process ``pid`` (listening and connected), as its network namespace
    sees them."""
    inodes = socket_inodes(pid)
    ports: set[int] = set()
    for table in ("tcp", "tcp6"):
        path = Path(f"/proc/{pid}/net/{table}")
        if path.exists():
            ports |= local_ports(path.read_text(), inodes)
    return ports
