"""The experiment runner: for every seed, a run with the fault schedule and a control run without it.

Each run is a real swarm (``launch.Swarm``: one world and N robot processes forked on loopback, peer
topology, a free port and a fresh run id) written to ``DIR/seed-<s>/faulty`` or ``DIR/seed-<s>/control``,
laid out as ``launch`` writes a run directory, plus:

- ``faults.json``: the resolved schedule given to every process with ``--faults`` (faulty runs only);
- ``tick.json``: the world's tick file (``--tick-file``), which the runner follows;
- ``runner.json``: what the runner saw: status, the faults it applied (``nemesis``) with their wall
  times and ticks, the actions it never reached, the world's ticks against wall time, exit codes;
- ``processes.log``: what the world and the robots wrote on stdout and stderr.

The runner never opens a Zenoh session. It applies the process faults, the world's crash and the kernel
packet drop itself (``deploy.nemesis``), at the scheduled simulated times. A run whose world makes no
progress for ``stall_s`` (or that outlasts ``timeout_s``) is stopped and reported as such; no process is
ever left behind. A schedule with a kernel fault is checked against the machine first (``netfaults.probe``)
and nothing runs when the fault cannot be applied; otherwise each faulty run lives in a network namespace
of its own, where the drop rule acts on the target processes' TCP ports.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import json
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nsb_swarm.deploy.launch import Child, Swarm, pose_deadline_for
from nsb_swarm.deploy.nemesis import CONT, HEAL, Action, Nemesis, TickReading, plan, read_tick_file, tcp_ports
from nsb_swarm.deploy.netfaults import Capabilities, NetNamespace
from nsb_swarm.deploy.schedule import Experiment, FaultEvent

POLL_S = 0.005
"""How often the runner reads the tick file, s: well under a tick, so faults land within a tick or two."""

Progress = Callable[[str], None]


@dataclass(frozen=True)
class RunOptions:
    """How every run of an experiment is started and supervised.

    Attributes:
        lease_s: the Zenoh transport lease of every process: a hung process is noticed after it, s.
        deadline_s: lockstep: the world's longest wait for the commands of one tick, s (the robots'
            for their neighbours' poses: ``pose_deadline_for`` it, half).
        join_timeout_s: the world's longest wait for every robot to join, s.
        stall_s: a run whose world reports no new tick for this long is stopped as stalled, s.
        timeout_s: a run still going after this long is stopped (None: no limit but the stall), s.
        robot_exit_s: after the world ends, how long the robots get to exit on their own, s.
        live_port: serve each faulty run, as it runs, to Foxglove on ws://127.0.0.1:<port> (None: off).
    """

    lease_s: float = 1.5
    deadline_s: float = 2.0
    join_timeout_s: float = 30.0
    stall_s: float = 60.0
    timeout_s: float | None = None
    robot_exit_s: float = 10.0
    live_port: int | None = None


@dataclass(frozen=True)
class RunSpec:
    """One run to make.

    Attributes:
        seed: the scenario's seed.
        kind: ``"faulty"`` or ``"control"``.
        out: its run directory.
        scenario_argv: the scenario flags of the world (``--case a --seed 3 --set ...``).
        n_robots: N.
        dt: the scenario's step, s.
        events: the resolved schedule (empty for the control run).
        kernel: whether the run needs a network namespace (a kernel fault is scheduled).
        options: start and supervision settings.
    """

    seed: int
    kind: str
    out: Path
    scenario_argv: tuple[str, ...]
    n_robots: int
    dt: float
    events: tuple[FaultEvent, ...] = ()
    kernel: bool = False
    options: RunOptions = field(default_factory=RunOptions)

    @property
    def label(self) -> str:
        """``seed 3 faulty``: how progress lines name the run."""
        return f"seed {self.seed} {self.kind}"


def toml_value(value: Any) -> str:
    """``value`` written as a TOML value, for ``--set KEY=VALUE``.

    Raises:
        TypeError: a value TOML cannot hold inline here (a table, None, ...).
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)  # Python's reprs of floats, inf and nan included, are TOML's
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as a TOML value")


def scenario_argv(experiment: Experiment, seed: int) -> tuple[str, ...]:
    """The world's scenario flags for ``experiment`` with scenario seed ``seed``: the same scenario as
    ``experiment.load_scenario(seed)``."""
    source = experiment.scenario
    argv = ["--case", source.removeprefix("case:")] if source.startswith("case:") else [source]
    argv += ["--seed", str(seed)]
    for key, value in experiment.overrides.items():
        argv += ["--set", f"{key}={toml_value(value)}"]
    return tuple(argv)


def seed_dir(out: Path, seed: int) -> Path:
    """Where the two runs of ``seed`` go."""
    return Path(out) / f"seed-{seed}"


def seeds_in(out: Path) -> tuple[int, ...]:
    """The seeds whose run directories (``seed_dir``) are in ``out``, ascending.

    Raises:
        ValueError: there are none.
    """
    found = sorted(
        int(path.name.removeprefix("seed-"))
        for path in Path(out).glob("seed-*")
        if path.is_dir() and path.name.removeprefix("seed-").isdigit()
    )
    if not found:
        raise ValueError(f"no seed-<s> run directories in {out}")
    return tuple(found)


def check_runs_of(experiment: Experiment, out: Path, seeds: Sequence[int]) -> None:
    """Check that ``out`` holds the runs of ``experiment`` for ``seeds`` before a report is rebuilt from
    them: each seed's directory is there, its faulty run was given the schedule the experiment gives
    that seed, and both its runs played the scenario the experiment gives it.

    Raises:
        ValueError: a seed with no runs in ``out``, or a run made of another schedule or scenario.
    """
    from nsb_swarm.deploy.schedule import faults_to_json
    from nsb_swarm.world.scenario import Scenario

    missing = [seed for seed in seeds if not seed_dir(out, seed).is_dir()]
    if missing:
        there = ", ".join(map(str, seeds_in(out))) if any(Path(out).glob("seed-*")) else "none"
        raise ValueError(f"no runs of seed(s) {missing} in {out} (seeds there: {there})")
    for seed in seeds:
        scenario = experiment.load_scenario(seed)
        given = seed_dir(out, seed) / "faulty" / "faults.json"
        if given.is_file() and given.read_text() != faults_to_json(experiment.events(scenario), seed):
            raise ValueError(
                f"{given} is not the schedule {experiment.file} gives seed {seed}: "
                "were these runs made of another experiment file?"
            )
        for kind in ("faulty", "control"):
            played = seed_dir(out, seed) / kind / "scenario.json"
            if played.is_file() and Scenario.from_dict(json.loads(played.read_text())) != scenario:
                raise ValueError(
                    f"{played} is not the scenario {experiment.file} gives seed {seed}: were these runs "
                    "made of another experiment file, or has its scenario or overrides changed since?"
                )


def plan_runs(
    experiment: Experiment, out: Path, seeds: Sequence[int], options: RunOptions = RunOptions()
) -> list[RunSpec]:
    """The runs of an experiment: for each seed, the faulty run then the control run.

    The targets are drawn from the schedule's seed, so every seed's faulty run hits the same robots.

    Raises:
        ScenarioError: a seed's scenario cannot be built.
        ValueError: the schedule cannot be applied (two kernel drop windows overlap).
    """
    specs = []
    for seed in seeds:
        scenario = experiment.load_scenario(seed)
        events = tuple(experiment.events(scenario))
        plan(events, scenario.dt)  # refuses what the nemesis cannot do, before anything runs
        common = dict(seed=seed, scenario_argv=scenario_argv(experiment, seed), n_robots=scenario.n_robots)
        common.update(dt=scenario.dt, options=options)
        kernel = any(event.fault == "net_drop" for event in events)
        specs.append(
            RunSpec(kind="faulty", out=seed_dir(out, seed) / "faulty", events=events, kernel=kernel, **common)
        )
        specs.append(RunSpec(kind="control", out=seed_dir(out, seed) / "control", **common))
    return specs


# ---------------------------------------------------------------------------------------------------------
# Network namespaces for the runner's own thread.

_CLONE_NEWNET = 0x40000000


def _setns(fd: int) -> None:
    if hasattr(os, "setns"):  # Python 3.12+
        os.setns(fd, _CLONE_NEWNET)
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, _CLONE_NEWNET) != 0:
        errno = ctypes.get_errno()
        raise OSError(errno, f"setns: {os.strerror(errno)}")


@contextlib.contextmanager
def inside_namespace(name: str) -> Iterator[None]:
    """Move the calling thread into network namespace ``name`` (``ip netns``) and back on the way out.

    The processes it forks meanwhile are born inside, and so are the sockets it opens (the launcher's
    free-port and listener checks): the whole swarm lives in the namespace.
    """
    with open("/proc/thread-self/ns/net") as own, open(f"/run/netns/{name}") as target:
        _setns(target.fileno())
        try:
            yield
        finally:
            _setns(own.fileno())


# ---------------------------------------------------------------------------------------------------------
# The swarm as the nemesis's target.


@contextlib.contextmanager
def output_to(path: Path) -> Iterator[None]:
    """Send this process's stdout and stderr (file descriptors 1 and 2) to ``path``, appended, and back
    on the way out: the processes forked meanwhile keep writing there, and the runner's own lines stay
    readable."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(path, "ab") as log:
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd, copy in zip((1, 2), saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)


class SwarmTarget:
    """The processes of one launched run, as the nemesis acts on them (see ``nemesis.Target``)."""

    def __init__(
        self,
        swarm: Swarm,
        spec: RunSpec,
        world_args: Sequence[str],
        agent_args: Sequence[str],
        namespace: NetNamespace | None = None,
    ) -> None:
        """Bind to ``swarm``, started from ``spec`` with these world and agent flags; ``namespace`` is the
        network namespace the swarm lives in (kernel faults only)."""
        self.swarm = swarm
        self.spec = spec
        self.world_args = list(world_args)
        self.agent_args = list(agent_args)
        self.namespace = namespace
        self.retired = 0

    @property
    def log(self) -> Path:
        """The run directory's ``processes.log``: what the world and the robots write (stdout, stderr)."""
        return self.spec.out / "processes.log"

    def start_world(self, resume: bool = False) -> Child:
        """Start the world (resuming the run directory's recording with ``resume``)."""
        args = [*self.world_args, "--resume"] if resume else self.world_args
        with output_to(self.log):
            child = self.swarm.start_world(list(self.spec.scenario_argv), args)
        self._manifest()
        return child

    def start_robots(self) -> None:
        """Start every robot's process."""
        with output_to(self.log):
            for i in range(self.spec.n_robots):
                self.swarm.start_agent(i, self.agent_args)
        self._manifest()

    def pid(self, name: str) -> int:
        """The pid of child ``name`` (``world``, ``robot 3``)."""
        return self.swarm.children[name].pid

    def signal_robots(self, robot_ids: Sequence[int], sig: signal.Signals) -> dict[int, int]:
        """Send ``sig`` to each robot whose process is still running; returns robot id -> pid of those
        signalled (a process that has exited is not: its pid may be a zombie's, or another's by now)."""
        children = {i: self.swarm.children[f"robot {i}"] for i in robot_ids}
        pids = {i: child.pid for i, child in children.items() if child.process.is_alive()}
        for pid in pids.values():
            os.kill(pid, sig)
        return pids

    def start_robot(self, robot_id: int) -> int:
        """Start robot ``robot_id`` again with its original flags; its dead process keeps a new name."""
        self._retire(f"robot {robot_id}")
        with output_to(self.log):
            child = self.swarm.start_agent(robot_id, self.agent_args)
        self._manifest()
        return child.pid

    def crash_world(self, down_s: float) -> dict[str, Any]:
        """SIGKILL the world, wait ``down_s`` of wall time, start it again with ``--resume``."""
        killed = self.pid("world")
        os.kill(killed, signal.SIGKILL)
        killed_wall = time.time()
        self._retire("world")
        time.sleep(down_s)
        restarted_wall = time.time()
        child = self.start_world(resume=True)
        return {
            "signal": "SIGKILL",
            "pids": {"world": killed},
            "down_s": down_s,
            "killed_wall": killed_wall,
            "restarted_wall": restarted_wall,
            "restarted_pid": child.pid,
        }

    def drop(self, robot_ids: Sequence[int], world: bool, p: float) -> dict[str, Any]:
        """Install the kernel drop rule on the TCP ports of the world (``world``) or of the robots."""
        names = ["world"] if world else [f"robot {i}" for i in robot_ids]
        ports = sorted(set().union(*(tcp_ports(self.pid(name)) for name in names)))
        if not ports:
            raise RuntimeError(f"no TCP port found for {', '.join(names)}")
        self._namespace().drop_tcp(ports, p)
        return {"p": p, "ports": ports}

    def heal(self) -> dict[str, Any]:
        """Remove the kernel drop rule; returns the packets it matched and dropped."""
        ns = self._namespace()
        matched, dropped = ns.drop_counts()
        ns.clear_drops()
        return {"packets_matched": matched, "packets_dropped": dropped}

    def _namespace(self) -> NetNamespace:
        if self.namespace is None:
            raise RuntimeError("kernel faults need the run to be inside a network namespace")
        return self.namespace

    def _retire(self, name: str) -> None:
        """Reap the killed child ``name`` and keep it under a new name (so the name can be started again)."""
        child = self.swarm.children.pop(name)
        child.process.join(5.0)
        self.retired += 1
        retired = f"{name} (ended {self.retired})"
        self.swarm.children[retired] = dataclasses.replace(child, name=retired, reported=True)

    def _manifest(self) -> None:
        self.swarm.write_manifest(self.spec.out / "launch.json")


# ---------------------------------------------------------------------------------------------------------
# One run.


def _world_args(spec: RunSpec, tick_file: Path, faults_file: Path | None) -> list[str]:
    o = spec.options
    args = ["--out", str(spec.out), "--clock", "lockstep", "--join-timeout", str(o.join_timeout_s)]
    args += ["--deadline", str(o.deadline_s), "--tick-file", str(tick_file)]
    if o.live_port is not None and spec.kind == "faulty":
        args += ["--live", str(o.live_port)]
    return args + (["--faults", str(faults_file)] if faults_file else [])


def _agent_args(spec: RunSpec, faults_file: Path | None) -> list[str]:
    args = ["--clock", "lockstep", "--pose-deadline", str(pose_deadline_for(spec.options.deadline_s))]
    return args + (["--faults", str(faults_file)] if faults_file else [])


def describe_action(record: dict[str, Any]) -> str:
    """One progress line for an applied action."""
    whom = (
        "the world"
        if record["world"] or record["fault"] == "world_crash"
        else f"robots {record['robot_ids']}"
    )
    what = record.get("signal") or record["verb"]
    text = f"t={record['t']:.2f} s (tick {record['tick']}, scheduled {record['scheduled_tick']}): "
    text += f"{record['fault']} {whom}: {what}"
    return text + (f" FAILED ({record['error']})" if "error" in record else "")


@dataclass
class _Watch:
    """What the supervision loop keeps: the world's ticks against wall time, and when it last moved."""

    clock: list[list[float]] = field(default_factory=list)
    last: TickReading | None = None
    moved: float = field(default_factory=time.monotonic)

    def see(self, reading: TickReading | None) -> None:
        if reading is not None and reading != self.last:
            self.last = reading
            self.moved = time.monotonic()
            self.clock.append([reading.tick, reading.t, reading.wall])


def _supervise(
    swarm: Swarm, nemesis: Nemesis, spec: RunSpec, tick_file: Path, progress: Progress
) -> tuple[str, _Watch]:
    """Follow the tick file and apply the nemesis until the world ends, stalls or outlasts the timeout."""
    o, watch, started = spec.options, _Watch(), time.monotonic()
    while True:
        watch.see(read_tick_file(tick_file))
        for record in nemesis.poll(watch.last):
            watch.moved = time.monotonic()  # a world restart is progress
            progress(f"{spec.label}: {describe_action(record)}")
        world = swarm.children["world"]
        if not world.process.is_alive():
            return "ended", watch
        now = time.monotonic()
        if now - watch.moved > o.stall_s:
            return "stalled", watch
        if o.timeout_s is not None and now - started > o.timeout_s:
            return "timeout", watch
        world.process.join(POLL_S)


def _await_robots(swarm: Swarm, grace_s: float) -> None:
    deadline = time.monotonic() + grace_s
    for child in swarm.children.values():
        child.process.join(max(0.0, deadline - time.monotonic()))


def _finish_nemesis(nemesis: Nemesis, reading: TickReading | None) -> list[int]:
    """At the end of the run, end what is still in force (a pause, a drop rule: with no end, or one the run
    did not reach), so that its counts are recorded; the other actions never reached stay in ``pending``.
    Returns the robots it continued (paused until now)."""
    ending = [a for a in nemesis.pending if a.verb in (CONT, HEAL)]
    nemesis.pending = [a for a in nemesis.pending if a not in ending]
    for action in ending:
        nemesis.apply(action, reading or TickReading(-1, float("nan"), time.time())).update(at_end=True)
    return sorted({i for action in ending if action.verb == CONT for i in action.event.robot_ids})


def _stop_robots(swarm: Swarm, robots: Sequence[int]) -> None:
    """SIGTERM the ``robots`` still running (each exits as on any SIGTERM, its session closed)."""
    for i in robots:
        child = swarm.children.get(f"robot {i}")
        if child is not None and child.process.is_alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(child.pid, signal.SIGTERM)


def run_one(
    spec: RunSpec, progress: Progress = lambda line: None, capabilities: Capabilities | None = None
) -> dict:
    """Make one run and write its ``runner.json``; returns what it holds.

    Args:
        spec: the run.
        progress: receives one line per event worth telling (start, faults applied, end).
        capabilities: what the machine allows (kernel faults only; default: probe when needed).

    Returns:
        The runner's record: status (``completed``, ``world_failed``, ``stalled``, ``timeout``,
        ``failed``), reason, world exit code, run id, wall times, the applied and pending actions, the
        tick clock and every child's exit code.
    """
    spec.out.mkdir(parents=True, exist_ok=True)
    tick_file = spec.out / "tick.json"
    tick_file.unlink(missing_ok=True)
    faults_file = None
    if spec.kind == "faulty":
        from nsb_swarm.deploy.schedule import faults_to_json

        faults_file = spec.out / "faults.json"
        faults_file.write_text(faults_to_json(list(spec.events), spec.seed))
    record: dict[str, Any] = {"seed": spec.seed, "kind": spec.kind, "started_wall": time.time()}
    started = time.monotonic()
    try:
        record.update(_launch_and_watch(spec, tick_file, faults_file, progress, capabilities))
    except Exception as error:  # the run could not be made: say why, in the record
        record.update(status="failed", reason=f"{type(error).__name__}: {error}")
    record["wall_s"] = time.monotonic() - started
    record["ended_wall"] = time.time()
    (spec.out / "runner.json").write_text(json.dumps(record, indent=2) + "\n")
    progress(f"{spec.label}: {record['status']} in {record['wall_s']:.1f} s{_reason(record)}")
    return record


def _reason(record: dict[str, Any]) -> str:
    return f" ({record['reason']})" if record.get("reason") else ""


def _launch_and_watch(
    spec: RunSpec,
    tick_file: Path,
    faults_file: Path | None,
    progress: Progress,
    capabilities: Capabilities | None,
) -> dict[str, Any]:
    with contextlib.ExitStack() as stack:
        namespace = stack.enter_context(NetNamespace(capabilities)) if spec.kernel else None
        if namespace is not None:
            stack.enter_context(inside_namespace(namespace.plan.name))
        swarm = stack.enter_context(Swarm(extra=["--lease", str(spec.options.lease_s)]))
        target = SwarmTarget(
            swarm, spec, _world_args(spec, tick_file, faults_file), _agent_args(spec, faults_file), namespace
        )
        nemesis = Nemesis(plan(spec.events, spec.dt), target)
        target.start_world()
        target.start_robots()
        where = f" in network namespace {namespace.plan.name}" if namespace else ""
        progress(f"{spec.label}: run {swarm.run_id}, world and {spec.n_robots} robots started{where}")
        outcome, watch = _supervise(swarm, nemesis, spec, tick_file, progress)
        resumed = _finish_nemesis(nemesis, watch.last)
        if outcome == "ended":
            _stop_robots(swarm, resumed)  # they slept through the world's stop: they would wait for it
            _await_robots(swarm, spec.options.robot_exit_s)
        code = swarm.children["world"].process.exitcode
        result = {
            "run_id": swarm.run_id,
            "namespace": namespace.plan.name if namespace else None,
            **_status(outcome, code, spec.options),
            "world_exit_code": code,
            "nemesis": {"applied": nemesis.applied, "pending": [_pending(a) for a in nemesis.pending]},
            "clock": watch.clock,
        }
    # After the swarm's stop: every child has been reaped, a world stopped by it (stalled, timed out) too.
    result["exit_codes"] = {name: child.process.exitcode for name, child in swarm.children.items()}
    if result["world_exit_code"] is None:
        result["world_exit_code"] = result["exit_codes"]["world"]
    return result


def _status(outcome: str, code: int | None, options: RunOptions) -> dict[str, str]:
    if outcome == "stalled":
        return {"status": "stalled", "reason": f"the world made no progress for {options.stall_s} s"}
    if outcome == "timeout":
        return {"status": "timeout", "reason": f"the run outlasted its timeout of {options.timeout_s} s"}
    if code != 0:
        how = f"signal {signal.Signals(-code).name}" if code is not None and code < 0 else f"code {code}"
        return {"status": "world_failed", "reason": f"the world exited with {how}"}
    return {"status": "completed", "reason": ""}


def _pending(action: Action) -> dict[str, Any]:
    return {
        "fault": action.event.fault,
        "verb": action.verb,
        "scheduled_t": action.t,
        "scheduled_tick": action.tick,
    }


# ---------------------------------------------------------------------------------------------------------
# Every run of an experiment.


def _worker(spec: RunSpec, capabilities: Capabilities | None) -> None:
    """Body of a forked worker (``jobs`` > 1): one run, then exit."""
    # Stopped by the parent: unwind, so that the run's swarm is stopped too.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    code = 1
    try:
        run_one(spec, lambda line: print(line, file=sys.stderr, flush=True), capabilities)
        code = 0
    finally:
        os._exit(code)


def run_all(
    specs: Sequence[RunSpec],
    jobs: int = 1,
    progress: Progress = lambda line: None,
    capabilities: Capabilities | None = None,
) -> list[dict]:
    """Make every run, ``jobs`` at a time; returns their runner records in the order of ``specs``.

    With ``jobs`` > 1 each run is made by a forked worker process (which prints its progress on stderr).
    Runs made at the same time share the machine's processors: on a small machine, lockstep deadlines and
    detection latencies then measure the contention too.
    """
    if jobs == 1:
        return [run_one(spec, progress, capabilities) for spec in specs]
    context = multiprocessing.get_context("fork")
    queue, running = list(specs), []
    try:
        while queue or running:
            while queue and len(running) < jobs:
                worker = context.Process(target=_worker, args=(queue.pop(0), capabilities), daemon=False)
                worker.start()
                running.append(worker)
            running[0].join(0.2)
            running = [w for w in running if w.is_alive()]
    finally:
        for worker in running:
            worker.terminate()
            worker.join()
    return [_read_record(spec) for spec in specs]


def _read_record(spec: RunSpec) -> dict:
    try:
        return json.loads((spec.out / "runner.json").read_text())
    except (OSError, json.JSONDecodeError) as error:
        return {
            "seed": spec.seed,
            "kind": spec.kind,
            "status": "failed",
            "reason": f"no runner record: {error}",
        }


# ---------------------------------------------------------------------------------------------------------
# The experiment.


def run_experiment(
    experiment: Experiment,
    out: Path,
    seeds: Sequence[int] | None = None,
    jobs: int = 1,
    options: RunOptions = RunOptions(),
    progress: Progress = lambda line: None,
    probe: Callable[[], Capabilities] | None = None,
) -> dict[str, Any]:
    """Run an experiment and write ``out/report.json`` and ``out/report.png``; returns the report.

    When the schedule holds a kernel fault the machine cannot apply, nothing runs: report.json says why
    (``status`` ``"not_run"`` and ``reason``), and there is no figure.

    Args:
        experiment: the experiment (``schedule.load_experiment``).
        out: the output directory.
        seeds: the scenario seeds (default the experiment's 0 .. seeds-1).
        jobs: runs made at the same time.
        options: start and supervision settings of every run.
        progress: receives the progress lines.
        probe: finds what the machine allows (default ``netfaults.probe``; injectable for tests).
    """
    from nsb_swarm.deploy import report as reports
    from nsb_swarm.deploy.netfaults import probe as probe_machine

    out = Path(out)
    seeds = tuple(experiment.run_seeds if seeds is None else seeds)
    specs = plan_runs(experiment, out, seeds, options)
    capabilities = None
    if any(spec.kernel for spec in specs):
        capabilities = (probe or probe_machine)()
        if not capabilities.drop_available:
            reason = f"kernel fault net_drop cannot be applied on this machine: {capabilities.reason}"
            progress(f"{experiment.name}: not run: {reason}")
            report = reports.not_run_report(experiment, seeds, reason)
            reports.write_report(report, out)
            return report
    progress(
        f"{experiment.name}: {len(specs)} runs ({len(seeds)} seeds, faulty and control), {jobs} at a time"
    )
    run_all(specs, jobs, progress, capabilities)
    return report_experiment(experiment, out, seeds, {"jobs": jobs, "options": dataclasses.asdict(options)})


def report_experiment(
    experiment: Experiment, out: Path, seeds: Sequence[int], settings: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Write ``out/report.json`` and ``out/report.png`` from the runs already in ``out``; returns the
    report.

    Args:
        experiment: the experiment the runs were made of.
        out: the output directory (``seed-<s>/faulty`` and ``seed-<s>/control`` for every seed).
        seeds: the scenario seeds run.
        settings: how the runs were made, recorded as given.
    """
    from nsb_swarm.deploy import report as reports

    out = Path(out)
    report = reports.build_report(experiment, out, seeds, settings)
    reports.write_report(report, out)
    faulty, control = (reports.written_run(seed_dir(out, seeds[0]) / kind) for kind in ("faulty", "control"))
    if faulty is not None or control is not None:
        events = experiment.events(experiment.load_scenario(seeds[0]))
        title = f"{experiment.name}, seed {seeds[0]}: faulty (solid) and control (dashed)"
        reports.save_report_figure(faulty, control, events, out / "report.png", title)
    return report
