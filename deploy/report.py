"""The report of a fault-injection experiment: report.json (provenance, faults as applied, detection,
recovery, invariant verdicts per seed and their rates) and report.png (timelines, faulty against control).

Everything is read back from the run directories the runner wrote (``deploy.experiment``), so a report
can be rebuilt from DIR alone. The measures, as docs/FAULTS.md defines them:

- detection latency of a fault that removes a robot (crash, pause, leave, restart), per robot: by the
  world, the wall time of its membership ``left`` event minus the wall time the runner applied the fault;
  by the peers, the first tick whose sensed states no longer list the robot (the tick after the first
  recorded step without it in the live mask: the world lists each robot's neighbours among the live
  robots, and a robot's controller uses only the neighbours listed), in ticks after the fault's tick and
  in wall time from the world's tick clock;
- rejoin latency of a robot restarted or resumed: the same, from its start to the world's ``joined``;
- recovery time: from the end of the last fault window (an instantaneous fault's window ends where it
  starts) to the first time after which the mean distance to the goal of the surviving robots in the
  faulty run stays within ``max(5 % of the control run's, 1 m)`` of the control run's mean over the same
  robots at the same time, up to the horizon; None ("never") if it is out of tolerance at the end;
- invariants: safety (no robot ever inside an obstacle; with the collision task in the stack, the
  ``safe`` preset, also no robot-robot contact), liveness (every surviving robot, live at the last tick,
  is within the goal radius at the horizon), data (the recording is complete with every tick 0..S-1 once,
  the run directory holds all S steps, every survivor reported its stream counters).
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import json
import math
import os
import platform
import signal
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nsb_swarm.deploy.schedule import Experiment, FaultEvent
from nsb_swarm.world.metrics import json_safe, summarise
from nsb_swarm.world.run import Run

if TYPE_CHECKING:  # matplotlib is imported where a figure is drawn
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from nsb_swarm.world.figures import Panel

REPORT_FORMAT = 1
RECOVERY_RELATIVE = 0.05
"""Recovery tolerance: a share of the control run's mean distance to the goal..."""
RECOVERY_ABSOLUTE_M = 1.0
"""... or this many metres, whichever is larger."""

DISTRIBUTIONS = (
    "nsb-swarm",
    "eclipse-zenoh",
    "numpy",
    "msgpack",
    "matplotlib",
    "mcap",
    "foxglove-sdk",
    "psutil",
)
"""The packages whose versions the provenance records."""

REMOVING = {"crash": "kill", "pause": "stop", "leave": "term", "restart": "kill"}
"""Faults that take a robot out of the swarm, and the runner's verb that does it."""
RETURNING = {"restart": "start", "pause": "cont"}
"""Faults after which a robot comes back, and the verb that brings it back."""

FIGURE_PANELS = (
    "distance to goal",
    "min obstacle clearance",
    "min inter-robot distance",
    "swarm radius (around the centroid)",
    "live robots",
    "neighbour-data age",
)
"""The timelines of report.png (titles of ``world.figures.timeline_panels``)."""
SURVIVOR_PANELS = ("distance to goal", "swarm radius (around the centroid)")
"""Panels drawn over the robots that survive the faults only (in both runs): a departed robot's body stays
where it stopped, and convergence is the survivors' business. The others show every robot."""


# ---------------------------------------------------------------------------------------------------------
# Reading a run directory.


@dataclass(frozen=True)
class RunData:
    """What a run directory holds, as far as it was written.

    Attributes:
        out: the directory.
        runner: runner.json (the runner's record), or {} when missing.
        world: world.json, or {} when missing.
        run: the run (trajectory.npz), or None when the world wrote no run directory.
        ticks: the tick numbers in run.mcap, or None when it cannot be read.
        recording_complete: run.mcap has its footer (the writer closed it).
        recording_error: why run.mcap could not be read ("" when it could).
    """

    out: Path
    runner: dict
    world: dict
    run: Run | None
    ticks: np.ndarray | None
    recording_complete: bool
    recording_error: str


def _json_file(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def written_run(out: Path) -> Run | None:
    """The run of a run directory (trajectory.npz), or None when the world wrote none."""
    from nsb_swarm.world.rundir import read_run

    return read_run(out) if (Path(out) / "trajectory.npz").exists() else None


def load_run(out: Path) -> RunData:
    """Read a run directory (whatever part of it exists)."""
    from nsb_swarm.world.recording import read_recording

    out = Path(out)
    run = written_run(out)
    ticks, complete, error = None, False, ""
    try:
        recording = read_recording(out / "run.mcap")
        ticks, complete = recording.ticks, recording.complete
    except (OSError, ValueError) as problem:
        error = str(problem)
    return RunData(
        out, _json_file(out / "runner.json"), _json_file(out / "world.json"), run, ticks, complete, error
    )


# ---------------------------------------------------------------------------------------------------------
# Pure measures.


def fault_window(event: FaultEvent, horizon: float) -> tuple[float, float]:
    """The span of simulated time a fault is in force, s: an instantaneous one (crash, leave, world_crash)
    ends where it starts; a restart lasts its downtime; a lasting fault with no end lasts to the horizon."""
    if event.fault in ("crash", "leave", "world_crash"):
        return event.start_s, event.start_s
    return event.start_s, horizon if event.end_s is None else min(event.end_s, horizon)


def wall_at(clock: Sequence[Sequence[float]], tick: int, after_wall: float) -> float | None:
    """The wall time (s) the world started ``tick`` (or the first later tick it was seen on), from the
    runner's tick clock ``[[tick, t, wall], ...]``, counting only what happened after ``after_wall``."""
    for k, _, wall in clock:
        if k >= tick and wall >= after_wall:
            return float(wall)
    return None


def first_tick(mask: np.ndarray, start: int) -> int | None:
    """The first index >= ``start`` where ``mask`` (S,) is True, or None."""
    hits = np.flatnonzero(mask[max(start, 0) :])
    return int(hits[0]) + max(start, 0) if hits.size else None


def _membership(world: Mapping[str, Any], robot: int, event: str, after_wall: float) -> dict | None:
    """The robot's first membership ``event`` after ``after_wall``; the departures at the last tick, when
    the world stops the swarm, do not count."""
    end = world.get("ticks", math.inf)
    events = [e for e in world.get("membership", []) if e["robot"] == robot and e["event"] == event]
    return next((e for e in events if e["wall"] >= after_wall and e["tick"] < end), None)


def robot_latency(
    record: Mapping[str, Any],
    robot: int,
    world: Mapping[str, Any],
    live: np.ndarray | None,
    clock: list,
    leaving: bool,
) -> dict[str, Any]:
    """How long the world and the peers took to see ``robot`` leave (``leaving``) or come back after the
    runner's action ``record``.

    Args:
        record: the applied action (wall time ``wall``, tick ``tick``).
        robot: the robot.
        world: world.json (its ``membership`` events).
        live: the run's (S, N) live mask, or None.
        clock: the runner's tick clock.
        leaving: whether the robot is leaving (else rejoining).

    Returns:
        robot; world_s (membership event wall time minus the action's, or None if never seen); peers_tick
        (the first tick whose states reflect the change), peers_ticks (after the action's tick) and peers_s
        (wall time), each None if never.
    """
    event = _membership(world, robot, "left" if leaving else "joined", record["wall"])
    result: dict[str, Any] = {
        "robot": robot,
        "world_s": None if event is None else event["wall"] - record["wall"],
    }
    changed = None
    if live is not None:
        mask = ~live[:, robot] if leaving else live[:, robot]
        changed = first_tick(mask, record["tick"])
    # The states of tick k+1 are built from the live mask recorded with step k (see the module's docstring).
    peers_tick = None if changed is None else changed + 1
    peers_wall = None if peers_tick is None else wall_at(clock, peers_tick, record["wall"])
    result.update(
        peers_tick=peers_tick,
        peers_ticks=None if peers_tick is None else peers_tick - record["tick"],
        peers_s=None if peers_wall is None else peers_wall - record["wall"],
    )
    return result


def detection(runner: Mapping[str, Any], world: Mapping[str, Any], live: np.ndarray | None) -> list[dict]:
    """Detection (and rejoin) latencies of every applied action that removes or returns robots.

    Returns:
        One dict per action: fault, verb, entry, ``what`` ("leave" or "rejoin"), and ``robots``, the
        ``robot_latency`` of each robot the action reached (not one whose process had already
        exited); plus, for a world crash, the wall time from the kill until the resumed world's first
        tick (``resumed_s``) and that tick.
    """
    clock = runner.get("clock", [])
    found = []
    for record in runner.get("nemesis", {}).get("applied", []):
        fault, verb = record["fault"], record["verb"]
        base = {"fault": fault, "verb": verb, "entry": record["entry"], "error": record.get("error")}
        if REMOVING.get(fault) == verb or RETURNING.get(fault) == verb:
            leaving = REMOVING.get(fault) == verb
            acted_on = [i for i in record["robot_ids"] if str(i) in record.get("pids", {str(i): None})]
            if not acted_on:
                continue  # every target had already exited: nothing left or came back
            robots = [robot_latency(record, i, world, live, clock, leaving) for i in acted_on]
            found.append({**base, "what": "leave" if leaving else "rejoin", "robots": robots})
        elif fault == "world_crash":
            found.append({**base, "what": "world restart", **_resumed(record, clock)})
    return found


def _resumed(record: Mapping[str, Any], clock: list) -> dict[str, Any]:
    """When the resumed world first reported a tick after a world crash."""
    restarted = record.get("restarted_wall")
    seen = next((sample for sample in clock if restarted is not None and sample[2] >= restarted), None)
    return {
        "resumed_tick": None if seen is None else int(seen[0]),
        "resumed_s": None if seen is None else seen[2] - record["wall"],
    }


def recovery(times: np.ndarray, faulty: np.ndarray, control: np.ndarray, window_end: float) -> dict[str, Any]:
    """Recovery after the last fault window, on the survivors' mean distance to the goal.

    Args:
        times: (S+1,) sample times, s.
        faulty: (S+1,) the faulty run's mean distance to the goal of the survivors, m.
        control: (S+1,) the control run's over the same robots, m.
        window_end: the end of the last fault window, s.

    Returns:
        recovered_at (s) and recovery_s (from ``window_end``), both None when the faulty run is out of
        tolerance at the end; max_deviation_m after the window end; tolerance parameters.
    """
    tolerance = np.maximum(RECOVERY_RELATIVE * control, RECOVERY_ABSOLUTE_M)
    outside = np.abs(faulty - control) > tolerance
    after = times >= window_end - 1e-9
    result = {
        "window_end": window_end,
        "relative": RECOVERY_RELATIVE,
        "absolute_m": RECOVERY_ABSOLUTE_M,
        "max_deviation_m": float(np.max(np.abs(faulty - control)[after])) if after.any() else None,
    }
    last_outside = np.flatnonzero(outside & after)
    start = int(np.flatnonzero(after)[0]) if after.any() else len(times)
    settle = start if not last_outside.size else int(last_outside[-1]) + 1
    if settle >= len(times):
        return {**result, "recovered_at": None, "recovery_s": None}
    return {**result, "recovered_at": float(times[settle]), "recovery_s": float(times[settle] - window_end)}


def survivors(run: Run) -> np.ndarray:
    """Ids of the robots live at the run's last step (all robots for a run without a live mask)."""
    live = run.extras.get("live")
    if live is None or not len(live):
        return np.arange(run.scenario.n_robots)
    return np.flatnonzero(live[-1])


def safety(run: Run, metrics: Mapping[str, Any]) -> dict[str, Any]:
    """No robot ever inside an obstacle; no robot-robot contact when the stack has the collision task."""
    contacts_checked = "collision" in run.scenario.params.stack
    inside = metrics["collisions"]["obstacle"]
    pairs = metrics["collisions"]["robot"]["pairs"]
    ok = inside["robots"] == 0 and (not contacts_checked or pairs == 0)
    return {
        "verdict": "pass" if ok else "fail",
        "robots_inside_obstacles": inside["robots"],
        "obstacle_events": inside["events"][:10],
        "min_clearance_m": metrics["min_clearance"],
        "contacts_checked": contacts_checked,
        "contact_pairs": pairs,
        "min_inter_robot_distance_m": metrics["min_inter_robot_distance"],
    }


def liveness(run: Run) -> dict[str, Any]:
    """Every surviving robot is within the goal radius at the horizon."""
    alive = survivors(run)
    distances = np.linalg.norm(run.positions[-1, alive] - run.scenario.goal, axis=1)
    arrived = distances < run.scenario.goal_radius
    complete = run.steps == run.scenario.steps
    ok = bool(alive.size and arrived.all() and complete)
    return {
        "verdict": "pass" if ok else "fail",
        "survivors": alive.tolist(),
        "arrived": int(arrived.sum()),
        "not_arrived": {str(i): float(d) for i, d, a in zip(alive, distances, arrived, strict=True) if not a},
        "max_final_distance_m": float(distances.max()) if alive.size else None,
        "goal_radius_m": run.scenario.goal_radius,
        "reached_horizon": complete,
    }


def stream_totals(world: Mapping[str, Any]) -> dict[str, Any]:
    """Per stream the messages sent, received, invalid (and by class) and dropped: the world's, and the
    robots' summed (their fault layers' counters with them); and the world's fault layer's counters."""
    robots: dict[str, dict[str, float]] = {}
    for counters in world.get("robots", {}).values():
        for name, value in counters.items():
            stream, _, counter = name.rpartition(".")
            if stream.endswith(".invalid"):  # one class of the invalid ones: "pose.invalid.encoding"
                stream, counter = stream.removesuffix(".invalid"), f"invalid.{counter}"
            totals = robots.setdefault(stream or name, {})
            totals[counter] = totals.get(counter, 0.0) + value
    return {
        "world": world.get("streams", {}),
        "robots": robots,
        "world_faults": world.get("fault_counters", {}),
    }


def data(got: RunData, steps: int, alive: Sequence[int]) -> dict[str, Any]:
    """The recording holds every tick 0..S-1 once and is complete, the run directory all S steps, and every
    survivor reported its counters."""
    ticks_ok = got.ticks is not None and np.array_equal(got.ticks, np.arange(steps))
    recorded = 0 if got.run is None else got.run.steps
    reported = set(got.world.get("robots", {}))
    missing = [int(i) for i in alive if str(int(i)) not in reported]
    ok = ticks_ok and got.recording_complete and recorded == steps and not missing
    return {
        "verdict": "pass" if ok else "fail",
        "ticks_expected": steps,
        "ticks_in_recording": None if got.ticks is None else len(got.ticks),
        "recording_ticks_consecutive": bool(ticks_ok),
        "recording_complete": got.recording_complete,
        "recording_error": got.recording_error or None,
        "steps_in_run_directory": recorded,
        "survivors_without_counters": missing,
        "deadline_misses": got.world.get("deadline_misses"),
        "deadline_miss_ticks": got.world.get("deadline_miss_ticks"),
        "streams": stream_totals(got.world),
    }


def processes(runner: Mapping[str, Any]) -> dict[str, Any]:
    """Every process ended with exit code 0 unless the nemesis sent it the signal it died of: a robot or
    world that died of anything else (bad input it did not survive, say) is a defect the run exposed.
    A process the runner replaced keeps its name with `` (ended k)`` appended."""
    signalled: dict[str, set[int]] = {}
    for action in runner.get("nemesis", {}).get("applied", []):
        if action.get("signal"):
            names = ["world"] if action.get("world") else [f"robot {i}" for i in action.get("robot_ids", [])]
            for name in names:
                signalled.setdefault(name, set()).add(-int(signal.Signals[action["signal"]]))
    codes = runner.get("exit_codes")
    unexpected = {
        name: code
        for name, code in (codes or {}).items()
        if code != 0 and code not in signalled.get(name.split(" (ended ")[0], ())
    }
    return {
        "verdict": "pass" if codes and not unexpected else "fail",
        "unexpected_exits": unexpected if codes else "no exit codes recorded",
    }


INVARIANTS = ("safety", "liveness", "data", "processes")
"""The verdicts of a run; ``processes`` is always required."""


def invariants(got: RunData, steps: int, expect: Mapping[str, bool]) -> dict[str, Any]:
    """The verdicts of a run (``INVARIANTS``), each with ``expected`` (whether it is required)."""
    if got.run is None:
        missing = {"verdict": "fail", "reason": "the world wrote no run directory"}
        found = {"safety": dict(missing), "liveness": dict(missing), "data": data(got, steps, [])}
    else:
        metrics = summarise(got.run)
        found = {
            "safety": safety(got.run, metrics),
            "liveness": liveness(got.run),
            "data": data(got, steps, survivors(got.run)),
        }
    found["processes"] = processes(got.runner)
    for name, verdict in found.items():
        verdict["expected"] = name == "processes" or bool(expect.get(name, False))
    return found


# ---------------------------------------------------------------------------------------------------------
# Assembling the report.


def expect_table(experiment: Experiment) -> dict[str, bool]:
    """The experiment's ``[expect]`` under the report's names (``liveliness`` is reported as ``liveness``)."""
    e = experiment.expect
    return {"safety": e.safety, "liveness": e.liveliness, "data": e.data}


def _survivor_means(run: Run, alive: np.ndarray) -> np.ndarray:
    return np.linalg.norm(run.positions[:, alive] - run.scenario.goal, axis=-1).mean(axis=1)


def seed_recovery(faulty: Run | None, control: Run | None, events: Sequence[FaultEvent]) -> dict[str, Any]:
    """``recovery`` for one seed, or the reason it cannot be measured."""
    if faulty is None or control is None:
        return {"recovery_s": None, "reason": "a run wrote no run directory"}
    alive = survivors(faulty)
    if not alive.size:
        return {"recovery_s": None, "reason": "no robot survived"}
    horizon = faulty.scenario.horizon
    window_end = max((fault_window(e, horizon)[1] for e in events), default=0.0)
    length = min(len(faulty.positions), len(control.positions))
    times = faulty.times[:length]
    result = recovery(
        times, _survivor_means(faulty, alive)[:length], _survivor_means(control, alive)[:length], window_end
    )
    if length < faulty.scenario.steps + 1:
        result.update(recovered_at=None, recovery_s=None, reason="a run ended before the horizon")
    return result


def world_faults(world: Mapping[str, Any]) -> list:
    """The fault starts and ends the world logged (world.json ``faults``)."""
    return list(world.get("faults", []))


def seed_report(
    seed: int,
    faulty: RunData,
    control: RunData,
    events: Sequence[FaultEvent],
    steps: int,
    expect: Mapping[str, bool],
) -> dict[str, Any]:
    """Everything report.json says about one seed."""
    live = None if faulty.run is None else faulty.run.extras.get("live")
    return {
        "seed": seed,
        "runs": {kind: _run_summary(got) for kind, got in (("faulty", faulty), ("control", control))},
        "faults": {
            "runner": faulty.runner.get("nemesis", {}).get("applied", []),
            "not_applied": faulty.runner.get("nemesis", {}).get("pending", []),
            "world": world_faults(faulty.world),
            "control_world": world_faults(control.world),
        },
        "detection": detection(faulty.runner, faulty.world, live),
        "recovery": seed_recovery(faulty.run, control.run, events),
        "invariants": invariants(faulty, steps, expect),
        "control_invariants": invariants(control, steps, expect),
    }


def _run_summary(got: RunData) -> dict[str, Any]:
    r = got.runner
    return {
        "dir": got.out.name if not got.out.parent.name else f"{got.out.parent.name}/{got.out.name}",
        "status": r.get("status", "missing"),
        "reason": r.get("reason", "no runner record"),
        "run_id": r.get("run_id"),
        "wall_s": r.get("wall_s"),
        "world_exit_code": r.get("world_exit_code"),
        "ticks": None if got.run is None else got.run.steps,
        "ticks_per_s": got.world.get("ticks_per_s"),
        "deadline_misses": got.world.get("deadline_misses"),
        "deadline_miss_ticks": got.world.get("deadline_miss_ticks"),
        "stop_reason": got.world.get("stop_reason"),
    }


def _stats(values: Sequence[float]) -> dict[str, Any]:
    values = [v for v in values if v is not None]
    if not values:
        return {"n": 0, "mean": None, "median": None, "max": None}
    return {
        "n": len(values),
        "mean": float(np.mean(values)),
        "median": float(np.median(values)),
        "max": float(np.max(values)),
    }


def aggregate(seeds: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Rates over the seeds: invariants passed (faulty and control runs), runs completed, detection and
    rejoin latencies, the time a crashed world took to resume, recovery."""
    n = len(seeds)
    table = {}
    for name in INVARIANTS:
        passed = sum(s["invariants"][name]["verdict"] == "pass" for s in seeds)
        control = sum(s["control_invariants"][name]["verdict"] == "pass" for s in seeds)
        expected = bool(seeds and seeds[0]["invariants"][name]["expected"])
        table[name] = {
            "expected": expected,
            "passed": passed,
            "rate": passed / n if n else None,
            "control_passed": control,
        }
    robots = [(d["what"], r) for s in seeds for d in s["detection"] if "robots" in d for r in d["robots"]]
    recovered = [s["recovery"].get("recovery_s") for s in seeds]
    completed = {
        kind: sum(s["runs"][kind]["status"] == "completed" for s in seeds) for kind in ("faulty", "control")
    }
    return {
        "seeds": n,
        "runs_completed": completed,
        "invariants": table,
        "all_expected_hold": all(t["passed"] == n for t in table.values() if t["expected"]),
        "detection": {
            **{
                f"{what}_{by}": _stats([r[by] for w, r in robots if w == what])
                for what in ("leave", "rejoin")
                for by in ("world_s", "peers_ticks", "peers_s")
            },
            "world_resumed_s": _stats(
                [d["resumed_s"] for s in seeds for d in s["detection"] if "resumed_s" in d]
            ),
        },
        "recovery": {
            "recovered": sum(v is not None for v in recovered),
            "rate": sum(v is not None for v in recovered) / n if n else None,
            "recovery_s": _stats(recovered),
        },
    }


def _versions() -> dict[str, str | None]:
    found = {}
    for name in DISTRIBUTIONS:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = None
    return found


def git_revision(folder: Path) -> dict[str, Any] | None:
    """The commit of the git checkout holding ``folder`` and whether tracked files were changed, or None
    when it is not in a checkout (or git is missing). Read only: ``git status`` would otherwise refresh
    the checkout's index as it goes."""

    def git(*argv: str) -> str | None:
        try:
            done = subprocess.run(
                ["git", "--no-optional-locks", "-C", str(folder), *argv],
                capture_output=True,
                text=True,
                timeout=10,
            )
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    revision = git("rev-parse", "HEAD")
    if revision is None:
        return None
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"revision": revision, "dirty": None if status is None else bool(status)}


def provenance(experiment: Experiment, seeds: Sequence[int], events: Sequence[FaultEvent]) -> dict[str, Any]:
    """What was run and where: the experiment file, the scenario, the resolved schedule, the seeds, package
    versions, the git revision of the code, the machine."""
    from nsb_swarm.deploy.schedule import faults_to_json

    text = Path(experiment.file).read_text(encoding="utf-8") if Path(experiment.file).exists() else None
    schedule = experiment.schedule
    return {
        "experiment": {
            "name": experiment.name,
            "description": experiment.description,
            "file": experiment.file,
            "text": text,
            "expect": expect_table(experiment),
        },
        "scenario": experiment.load_scenario(seeds[0] if seeds else None).to_dict(),
        "schedule": {
            "seed": schedule.seed,
            "events": json.loads(faults_to_json(list(events), schedule.seed))["events"],
        },
        "seeds": list(seeds),
        "versions": _versions(),
        "git": git_revision(Path(__file__).resolve().parent),
        "machine": {
            "system": platform.system(),
            "release": platform.release(),
            "machine": platform.machine(),
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
        },
    }


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def build_report(
    experiment: Experiment, out: Path, seeds: Sequence[int], settings: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """report.json's content for an experiment whose runs are in ``out`` (``seed-<s>/faulty``, ``/control``).

    Args:
        experiment: the experiment.
        out: the output directory of the runs.
        seeds: the scenario seeds run.
        settings: how the runs were made (jobs, supervision options), recorded as given.
    """
    scenario = experiment.load_scenario(seeds[0])
    events = experiment.events(scenario)
    runs = []
    for seed in seeds:
        steps = experiment.load_scenario(seed).steps
        faulty, control = (load_run(Path(out) / f"seed-{seed}" / kind) for kind in ("faulty", "control"))
        runs.append(seed_report(seed, faulty, control, events, steps, expect_table(experiment)))
    return json_safe(
        {
            "format": REPORT_FORMAT,
            "status": "completed",
            "reason": "",
            "written": _now(),
            "provenance": provenance(experiment, seeds, events),
            "settings": dict(settings or {}),
            "definitions": _DEFINITIONS,
            "seeds": runs,
            "aggregate": aggregate(runs),
        }
    )


def not_run_report(experiment: Experiment, seeds: Sequence[int], reason: str) -> dict[str, Any]:
    """report.json for an experiment that could not run (a kernel fault this machine cannot apply)."""
    scenario = experiment.load_scenario(seeds[0] if seeds else None)
    return json_safe(
        {
            "format": REPORT_FORMAT,
            "status": "not_run",
            "reason": reason,
            "written": _now(),
            "provenance": provenance(experiment, seeds, experiment.events(scenario)),
            "seeds": [],
        }
    )


_DEFINITIONS = {
    "detection": "world_s: membership 'left' wall time minus the wall time the fault was applied; "
    "peers_tick: the first tick whose sensed states no longer list the robot, peers_ticks after the "
    "fault's tick, peers_s in wall time",
    "rejoin": "the same for a robot started again (restart) or continued (pause): 'joined', and listed again",
    "recovery": "from the end of the last fault window to the first time after which the survivors' mean "
    f"distance to the goal stays within max({RECOVERY_RELATIVE:.0%} of the control run's, "
    f"{RECOVERY_ABSOLUTE_M} m) of the control run's over the same robots, up to the horizon; null: never",
    "safety": "no robot ever inside an obstacle; with the collision task in the stack (safe) no robot-robot "
    "contact",
    "liveness": "every robot live at the last tick is within the goal radius at the horizon",
    "data": "run.mcap complete with ticks 0..S-1 once, S steps in the run directory, counters of every "
    "survivor",
}


def write_report(report: Mapping[str, Any], out: Path) -> Path:
    """Write ``out/report.json``; returns its path."""
    path = Path(out) / "report.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    return path


# ---------------------------------------------------------------------------------------------------------
# The figure.


def _panels(run: Run, alive: np.ndarray) -> dict[str, Any]:
    """The figure's panels of ``run``, those of ``SURVIVOR_PANELS`` over the robots ``alive`` only."""
    from nsb_swarm.world.figures import timeline_panels

    panels = {panel.title: panel for panel in timeline_panels(run) if panel.title in FIGURE_PANELS}
    # Only positions matter to these panels: the rest of the run may keep every robot.
    of_survivors = dataclasses.replace(run, positions=run.positions[:, alive])
    panels.update({p.title: p for p in timeline_panels(of_survivors) if p.title in SURVIVOR_PANELS})
    return panels


def save_report_figure(
    faulty: Run | None, control: Run | None, events: Sequence[FaultEvent], path: Path, title: str
) -> list[str]:
    """report.png: the timelines of ``FIGURE_PANELS``, the faulty run solid, the control run dashed, the
    fault windows shaded (instantaneous faults as vertical lines). ``SURVIVOR_PANELS`` show the robots live
    at the faulty run's end, in both runs.

    Returns:
        The titles of the panels drawn.

    Raises:
        ValueError: both runs are missing.
    """
    runs = [
        (run, label, style) for run, label, style in ((faulty, "faulty", "-"), (control, "control", "--"))
    ]
    runs = [entry for entry in runs if entry[0] is not None]
    if not runs:
        raise ValueError("there is no run to draw")
    everyone = np.arange(runs[0][0].scenario.n_robots)
    alive = survivors(faulty) if faulty is not None else everyone
    shown = [(_panels(run, alive if alive.size else everyone), label, style) for run, label, style in runs]
    titles = [name for name in FIGURE_PANELS if any(name in panels for panels, _, _ in shown)]
    fig, axes = _grid(len(titles))
    for ax, name in zip(axes, titles, strict=True):
        for panels, label, style in shown:
            _draw_curves(ax, panels.get(name), style, label)
        _shade(ax, events, runs[0][0].scenario.horizon)
        ax.set_title(name + (" (survivors)" if name in SURVIVOR_PANELS else ""), fontsize=9)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110)
    return titles


def _grid(n: int) -> tuple[Figure, list[Axes]]:
    """A figure with ``n`` panels in two columns sharing the time axis, labelled under the lowest ones."""
    from matplotlib.figure import Figure

    rows = max(1, math.ceil(n / 2))
    fig = Figure(figsize=(11, 2.4 * rows), layout="constrained")
    axes = list(fig.subplots(rows, 2, sharex=True, squeeze=False).flat)
    for ax in axes[n:]:
        ax.set_visible(False)
    for ax in axes[max(0, n - 2) : n]:
        ax.set_xlabel("t (s)", fontsize=8)
        ax.xaxis.set_tick_params(labelbottom=True)
    return fig, axes[:n]


def _draw_curves(ax: Axes, panel: Panel | None, style: str, label: str) -> None:
    if panel is None:
        return
    ax.set_ylabel(panel.unit, fontsize=8)
    for i, curve in enumerate(panel.curves):
        ax.plot(
            curve.times, curve.values, style, color=f"C{i}", linewidth=1.0, label=f"{label} {curve.label}"
        )


def _shade(ax: Axes, events: Sequence[FaultEvent], horizon: float) -> None:
    for i, event in enumerate(events):
        start, end = fault_window(event, horizon)
        whom = "world" if event.world else ", ".join(map(str, event.robot_ids))
        label = f"fault[{event.entry}] {event.fault} ({'robots ' if not event.world else ''}{whom})"
        colour = f"C{(i + 3) % 10}"
        if end > start:
            ax.axvspan(start, end, color=colour, alpha=0.15, label=label)
        else:
            ax.axvline(start, color=colour, linestyle=":", linewidth=1.2, label=label)
