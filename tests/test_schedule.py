"""Fault schedules and experiment files: every validation error names the file, the entry, the line and
the reason; resolution draws the same targets from the same seed; the packaged experiments load."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from nsb_swarm.agent.params import PRESETS
from nsb_swarm.deploy.schedule import (
    FAULTS,
    DownParams,
    FaultEvent,
    LieParams,
    ScheduleError,
    Targets,
    load_experiment,
    load_schedule,
    packaged_experiments,
    parse_experiment,
    parse_schedule,
    resolve,
    toml_lines,
)
from nsb_swarm.protocol.faults import DelaySpec, DropSpec, PartitionSpec
from nsb_swarm.world.scenario import case_path


def schedule(text: str):
    return parse_schedule(textwrap.dedent(text), "plan.toml")


def refused(text: str, n_robots: int | None = None, dt: float | None = None) -> ScheduleError:
    """The error the schedule raises when read (and, with ``n_robots``, resolved)."""
    with pytest.raises(ScheduleError) as caught:
        plan = schedule(text)
        if n_robots is not None:
            resolve(plan, n_robots, dt=dt)
    return caught.value


def entry(body: str) -> str:
    """A schedule with one ``[[fault]]`` entry whose lines are ``body``; the header is on line 2."""
    return "seed = 1\n[[fault]]\n" + textwrap.dedent(body)


# --- validation errors -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "body, line, reason",
    [
        ('at = 1.0\nfault = "crsh"\ntargets = [1]\n', 4, "unknown fault 'crsh'; did you mean 'crash'?"),
        ("at = 1.0\ntargets = [1]\n", 2, "missing key 'fault'"),
        ('at = 1.0\nfault = "crash"\ntargets = [1]\ndurration = 3.0\n', 6, "unknown key 'durration'"),
        ('at = 1.0\nfault = "drop"\ntargets = "all"\nparams = { p = 0.1, q = 2 }\n', 6, "unknown param 'q'"),
        (
            'at = 1.0\nfault = "drop"\ntargets = "all"\nparams = { streams = "pose" }\n',
            6,
            "missing param 'p'",
        ),
        ('at = 1.0\nfault = "drop"\ntargets = "all"\n', 2, "missing param 'p'"),
        (
            'at = 1.0\nfault = "drop"\ntargets = "all"\nparams = { p = "high" }\n',
            6,
            "param p: expected a number",
        ),
        (
            'at = 1.0\nfault = "drop"\ntargets = "all"\nparams = { p = 1.5 }\n',
            6,
            "param p: 1.5 is outside [0.0, 1.0]",
        ),
        ('at = 1.0\nfault = "drop"\ntargets = "all"\nparams = 0.2\n', 6, "params: expected a table"),
        (
            'at = 1.0\nfault = "lie"\ntargets = [0]\nparams = { offset = [1.0] }\n',
            6,
            "param offset: expected [x, y]",
        ),
        (
            'at = 1.0\nfault = "restart"\ntargets = [0]\nparams = { down_s = true }\n',
            6,
            "param down_s: expected a number",
        ),
        (
            'at = 1.0\nfault = "delay"\ntargets = [0]\nparams = { mean_s = -2.0 }\n',
            6,
            "param mean_s: -2.0 is outside",
        ),
        (
            'at = 1.0\nfault = "drop"\ntargets = [0]\nparams = { p = 0.1, streams = "poses" }\n',
            6,
            "param streams",
        ),
        (
            'at = 1.0\nduration = -5.0\nfault = "pause"\ntargets = [0]\n',
            4,
            "duration: negative duration -5.0",
        ),
        ('at = -1.0\nfault = "pause"\ntargets = [0]\n', 3, "at: negative time -1.0"),
        ('at = 1.0\nat_tick = 10\nfault = "pause"\ntargets = [0]\n', 4, "write at or at_tick, not both"),
        ('fault = "pause"\ntargets = [0]\n', 2, "missing key 'at' (or 'at_tick')"),
        ('at_tick = 1.5\nfault = "pause"\ntargets = [0]\n', 3, "at_tick: expected a whole number of ticks"),
        ('at = "soon"\nfault = "pause"\ntargets = [0]\n', 3, "at: expected a number of seconds"),
        ('at = 1.0\nduration = 2.0\nfault = "crash"\ntargets = [0]\n', 4, "crash is instantaneous"),
        ('at = 1.0\nfault = "crash"\n', 2, "missing key 'targets'"),
        ('at = 1.0\nfault = "crash"\ntargets = "some"\n', 5, "targets must be a list of robot ids"),
        ('at = 1.0\nfault = "crash"\ntargets = "random 0"\n', 5, "targets must be"),
        ('at = 1.0\nfault = "crash"\ntargets = "0%"\n', 5, "targets must be"),
        ('at = 1.0\nfault = "crash"\ntargets = "120%"\n', 5, "targets must be"),
        ('at = 1.0\nfault = "crash"\ntargets = [1, 1]\n', 5, "listed twice"),
        ('at = 1.0\nfault = "crash"\ntargets = [1.0]\n', 5, "must hold robot ids"),
        ('at = 1.0\nfault = "crash"\ntargets = "world"\n', 5, "crash targets robots, not the world"),
        (
            'at = 1.0\nfault = "world_crash"\ntargets = [0]\nparams = { down_s = 1.0 }\n',
            5,
            "targets the world only",
        ),
        (
            'at = 1.0\nfault = "partition"\ntargets = "all"\nparams = { groups = [[0], [1]] }\n',
            5,
            "takes no targets",
        ),
        ('at = 1.0\nfault = "partition"\nparams = { groups = 1 }\n', 5, "param groups: 1 is below 2"),
        ('at = 1.0\nfault = "partition"\nparams = { groups = [[0, 1], [1]] }\n', 5, "more than one group"),
        (
            'at = 1.0\nfault = "partition"\nparams = { groups = 2, world_group = 2 }\n',
            5,
            "world_group: 2 is not",
        ),
    ],
)
def test_entry_errors_name_file_line_entry_and_reason(body, line, reason):
    error = refused(entry(body))
    assert (error.file, error.entry, error.where) == ("plan.toml", 0, "fault[0]")
    assert error.line == line, str(error)
    assert reason in error.reason
    assert str(error) == f"plan.toml:{line}: fault[0]: {error.reason}"


def test_the_entry_index_counts_from_zero_in_file_order():
    error = refused(
        """\
        [[fault]]
        at = 1.0
        fault = "crash"
        targets = [0]

        [[fault]]
        at = 2.0
        fault = "pause"
        targets = [0]
        params = { how = "hard" }
        """
    )
    assert (error.entry, error.line) == (1, 10)


def test_multi_line_params_tables_are_located():
    error = refused(
        """\
        [[fault]]
        at = 1.0
        fault = "delay"
        targets = "all"
        [fault.params]
        mean_s = 0.1
        jitter_s = -0.1
        """
    )
    assert (error.entry, error.line) == (0, 7)
    assert "jitter_s" in error.reason


@pytest.mark.parametrize(
    "text, line, where, reason",
    [
        ("seed = 1\n[[fault]\n", 2, "TOML", ""),
        ("seed = 1\nfaults = []\n", 2, "faults", "unknown key; did you mean 'fault'?"),
        ('seed = "x"\n', 1, "seed", "expected a non-negative integer"),
        ("seed = -3\n", 1, "seed", "expected a non-negative integer"),
        ("fault = 3\n", 1, "fault", "write each fault as a [[fault]] table"),
        ("[heal]\nwhen = 3.0\n", 2, "heal.when", "unknown key"),
        ("[heal]\nat = -3.0\n", 2, "heal", "negative time"),
        ("[heal]\n", 1, "heal", "missing key 'at'"),
        ("heal = 3\n", 1, "heal", "expected a [heal] table"),
    ],
)
def test_schedule_level_errors(text, line, where, reason):
    error = refused(text)
    assert (error.line, error.where, error.entry) == (line, where, None)
    assert reason in error.reason


def test_a_fault_at_or_after_the_heal_is_refused():
    text = entry('at = 150.0\nfault = "crash"\ntargets = [0]\n') + "[heal]\nat = 150.0\n"
    error = refused(text)
    assert (error.entry, error.line) == (0, 3)
    assert error.reason == "at = 150 is not before the heal at 150"


def test_mixed_units_are_checked_against_the_heal_when_resolved():
    text = entry('at_tick = 1600\nfault = "pause"\ntargets = [0]\n') + "[heal]\nat = 150.0\n"
    plan = schedule(text)
    assert resolve(plan, 3, dt=0.05)[0].start_s == 80.0
    error = refused(text, n_robots=3, dt=0.1)
    assert (error.entry, error.line) == (0, 3)
    assert "starts at 160.0 s, not before the heal at 150.0 s" in error.reason


def test_ticks_need_the_step():
    error = refused(entry('at_tick = 10\nfault = "pause"\ntargets = [0]\n'), n_robots=3)
    assert (error.entry, error.line) == (0, 3) and "needs the scenario's step dt" in error.reason
    heal = refused("[heal]\nat_tick = 100\n", n_robots=3)
    assert (heal.where, heal.line) == ("heal", 2)


@pytest.mark.parametrize(
    "targets, n_robots, reason",
    [
        ("[0, 5]", 5, "robot id(s) [5] outside 0..4"),
        ('"random 6"', 5, "6 robots asked for in a swarm of 5"),
    ],
)
def test_targets_outside_the_swarm_are_refused_when_resolved(targets, n_robots, reason):
    error = refused(entry(f'at = 1.0\nfault = "crash"\ntargets = {targets}\n'), n_robots=n_robots)
    assert (error.file, error.entry, error.line, error.reason) == ("plan.toml", 0, 5, reason)


def test_partition_targets_must_fill_the_groups_and_explicit_ids_must_exist():
    few = refused(
        entry('at = 1.0\nfault = "partition"\ntargets = [4]\nparams = { groups = 2 }\n'), n_robots=5
    )
    assert (few.line, few.reason) == (5, "1 robot(s) cannot make 2 groups")
    outside = refused(entry('at = 1.0\nfault = "partition"\nparams = { groups = [[0], [9]] }\n'), n_robots=5)
    assert (outside.line, outside.reason) == (5, "robot id(s) [9] outside 0..4")


def test_every_fault_of_the_catalogue_is_accepted_with_its_params():
    params = {
        "restart": "{ down_s = 2.0 }",
        "drop": "{ p = 0.1 }",
        "delay": "{ mean_s = 0.05, jitter_s = 0.01, distribution = 'normal', fifo = false }",
        "duplicate": "{ p = 0.1 }",
        "reorder": "{ window = 2 }",
        "corrupt": "{ p = 0.1, bytes = 2, mode = 'truncate' }",
        "partition": "{ groups = 2 }",
        "pose_noise": "{ sigma_m = 0.5 }",
        "stuck_velocity": "{ velocity = [1.0, 0.0] }",
        "bias_velocity": "{ bias = [0.0, -0.5] }",
        "lie": "{ offset = [10.0, 10.0] }",
        "world_crash": "{ down_s = 1.0 }",
        "net_drop": "{ p = 0.3 }",
    }
    entries = []
    for name, kind in FAULTS.items():
        targets = "" if kind.default_targets else "targets = [1]\n"
        entries.append(f'[[fault]]\nat = 1.0\nfault = "{name}"\n{targets}params = {params.get(name, "{}")}\n')
    plan = parse_schedule("\n".join(entries), "all.toml")
    assert [e.fault for e in plan.entries] == list(FAULTS)
    assert [e.fault for e in resolve(plan, 4)] == list(FAULTS)


# --- resolution --------------------------------------------------------------------------------------


RANDOM_PLAN = """\
seed = 7

[[fault]]
at = 5.0
fault = "crash"
targets = "random 3"

[[fault]]
at = 1.0
duration = 2.0
fault = "pause"
targets = "one"

[[fault]]
at = 9.0
fault = "leave"
targets = "30%"
"""


def test_random_targets_are_drawn_from_the_seed_in_entry_order():
    events = {e.entry: e for e in resolve(schedule(RANDOM_PLAN), 20)}
    rng = np.random.default_rng(7)
    expected = [tuple(sorted(rng.choice(20, size=k, replace=False).tolist())) for k in (3, 1, 6)]
    assert [events[i].robot_ids for i in range(3)] == expected
    assert resolve(schedule(RANDOM_PLAN), 20) == resolve(schedule(RANDOM_PLAN), 20)
    assert resolve(schedule(RANDOM_PLAN), 20, seed=8) != resolve(schedule(RANDOM_PLAN), 20)


def test_events_are_ordered_by_start_time():
    events = resolve(schedule(RANDOM_PLAN), 20)
    assert [(e.start_s, e.entry) for e in events] == [(1.0, 1), (5.0, 0), (9.0, 2)]
    assert len({e.fault_id for e in events}) == 3 and events[0].fault_id == "1-pause"


@pytest.mark.parametrize(
    "percent, n_robots, count", [(30, 21, 6), (50, 5, 3), (1, 21, 1), (100, 7, 7), (2.5, 100, 3)]
)
def test_shares_round_to_the_nearest_robot_and_at_least_one(percent, n_robots, count):
    drawn = Targets.parse(f"{percent}%").draw(n_robots, np.random.default_rng(0))
    assert len(drawn) == count and len(set(drawn)) == count and all(0 <= i < n_robots for i in drawn)


def test_all_world_and_explicit_targets():
    rng = np.random.default_rng(0)
    assert Targets.parse("all").draw(4, rng) == (0, 1, 2, 3)
    assert Targets.parse("world").draw(4, rng) == ()
    assert Targets.parse([3, 1]).draw(4, rng) == (1, 3)


def test_ends_follow_durations_downtimes_and_the_heal():
    plan = schedule(
        """\
        [[fault]]
        at = 10.0
        duration = 5.0
        fault = "pause"
        targets = [0]

        [[fault]]
        at = 20.0
        fault = "drop"
        targets = "world"
        params = { p = 0.5, streams = "command" }

        [[fault]]
        at = 30.0
        fault = "crash"
        targets = [1]

        [[fault]]
        at = 40.0
        fault = "restart"
        targets = [2]
        params = { down_s = 4.0 }

        [[fault]]
        at_tick = 900
        duration_ticks = 300
        fault = "pose_noise"
        targets = [3]
        params = { sigma_m = 1.0 }

        [heal]
        at = 100.0
        """
    )
    events = resolve(plan, 4, dt=0.1)
    assert [(e.fault, e.start_s, e.end_s) for e in events] == [
        ("pause", 10.0, 15.0),
        ("drop", 20.0, 100.0),
        ("crash", 30.0, None),
        ("restart", 40.0, 44.0),
        ("pose_noise", 90.0, 100.0),
    ]
    drop = events[1]
    assert drop.world and drop.robot_ids == () and drop.params == DropSpec(p=0.5, streams="command")
    assert events[3].params == DownParams(down_s=4.0)


def test_without_a_heal_a_lasting_fault_runs_to_the_end():
    events = resolve(schedule(entry('at = 1.0\nfault = "pause"\ntargets = [0]\n')), 2)
    assert events == [FaultEvent(1.0, None, "pause", (0,), events[0].params, world=False, entry=0)]


def test_partition_groups_split_the_targets_or_are_written_out():
    halves = resolve(
        schedule(entry('at = 1.0\nfault = "partition"\nparams = { groups = 2, world_group = 1 }\n')), 5
    )
    assert halves[0].params == PartitionSpec(groups=[[0, 1, 2], [3, 4]], world_group=1)
    assert halves[0].robot_ids == (0, 1, 2, 3, 4)
    chosen = resolve(
        schedule(entry('at = 1.0\nfault = "partition"\ntargets = [1, 2, 4]\nparams = { groups = 3 }\n')), 5
    )
    assert chosen[0].params.groups == ((1,), (2,), (4,))
    explicit = resolve(
        schedule(
            entry('at = 1.0\nfault = "partition"\nparams = { groups = [[4, 0], [2]], direction = "in" }\n')
        ),
        5,
    )
    assert explicit[0].params == PartitionSpec(groups=[[4, 0], [2]], direction="in")
    assert explicit[0].robot_ids == (0, 2, 4)


def test_message_fault_params_are_the_specs_to_activate():
    plan = schedule(
        entry('at = 1.0\nfault = "delay"\ntargets = [0]\n[fault.params]\nmean_s = 0.2\nstreams = ["pose"]\n')
    )
    assert plan.entries[0].params == DelaySpec(mean_s=0.2, streams=("pose",))


def test_a_schedule_file_is_read_or_its_absence_reported(tmp_path):
    path = tmp_path / "plan.toml"
    path.write_text(RANDOM_PLAN, encoding="utf-8")
    plan = load_schedule(path)
    assert (plan.file, plan.seed, len(plan.entries)) == (str(path), 7, 3)
    with pytest.raises(ScheduleError, match="cannot read"):
        load_schedule(tmp_path / "missing.toml")


def test_toml_lines_number_array_entries():
    lines = toml_lines(
        "seed = 1\n[[fault]]\nat = 1\n[fault.params]\np = 0.1\n[[fault]]\nat = 2\n[heal]\nat = 3\n"
    )
    assert lines == {
        "seed": 1,
        "fault.0": 2,
        "fault.0.at": 3,
        "fault.0.params": 4,
        "fault.0.params.p": 5,
        "fault.1": 6,
        "fault.1.at": 7,
        "heal": 8,
        "heal.at": 9,
    }


# --- experiments -------------------------------------------------------------------------------------

EXAMPLES = {"crash-30", "loss-20", "partition-10s", "world-restart", "liar"}


@pytest.fixture(scope="module")
def examples():
    """Each packaged experiment, its scenario and its events (loading a scenario takes a moment)."""
    loaded = {}
    for name, path in packaged_experiments().items():
        experiment = load_experiment(path)
        scenario = experiment.load_scenario()
        loaded[name] = (experiment, scenario, experiment.events(scenario))
    return loaded


def test_the_packaged_experiments_are_the_five_examples(examples):
    assert set(examples) == EXAMPLES


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_each_packaged_experiment_loads_and_resolves_for_its_scenario(examples, name):
    experiment, scenario, events = examples[name]
    assert experiment.name == name and experiment.seeds >= 1 and events
    assert all(0 <= i < scenario.n_robots for e in events for i in e.robot_ids)
    assert all(e.end_s is None or e.end_s <= scenario.horizon for e in events)
    assert experiment.expect.safety and experiment.expect.liveliness and experiment.expect.data


def test_the_packaged_experiments_say_what_their_names_say(examples):
    def events(name):
        return examples[name][2]

    (crash,) = events("crash-30")
    assert crash.fault == "crash" and len(crash.robot_ids) == round(0.3 * 21)
    loss = events("loss-20")
    assert {e.world for e in loss} == {True, False} and all(e.params.p == 0.2 for e in loss)
    assert {s for e in loss for s in e.params.streams} == {"state", "pose", "command", "telemetry"}
    (split,) = events("partition-10s")
    assert split.end_s - split.start_s == 10.0 and [len(g) for g in split.params.groups] == [11, 10]
    (world,) = events("world-restart")
    assert world.world and world.fault == "world_crash" and world.end_s - world.start_s == 3.0
    (liar,) = events("liar")
    assert len(liar.robot_ids) == 1 and liar.params == LieParams(offset=(40.0, 0.0))


EXPERIMENT = """\
seed = 3

[experiment]
name = "mine"
scenario = "{scenario}"
overrides = {{ "run.horizon" = 20.0 }}
stack = "safe"
seeds = 2

[expect]
liveliness = true

[[fault]]
at = 5.0
fault = "crash"
targets = {targets}
"""


def test_an_experiment_applies_its_overrides_and_stack_and_finds_a_relative_scenario(tmp_path):
    (tmp_path / "scenarios").mkdir()
    (tmp_path / "scenarios" / "small.toml").write_text(
        case_path("a").read_text().replace("count = 21", "count = 5"), encoding="utf-8"
    )
    path = tmp_path / "mine.toml"
    path.write_text(
        EXPERIMENT.format(scenario="scenarios/small.toml", targets='"random 2"'), encoding="utf-8"
    )
    experiment = load_experiment(path)
    assert experiment.overrides == {"run.horizon": 20.0, "controller.preset": "safe"}
    assert experiment.run_seeds == (0, 1) and experiment.schedule.seed == 3
    assert (experiment.expect.liveliness, experiment.expect.safety) == (True, False)
    scenario = experiment.load_scenario(seed=1)
    assert (scenario.n_robots, scenario.horizon, scenario.seed) == (5, 20.0, 1)
    assert scenario.params.stack == PRESETS["safe"]
    (event,) = experiment.events(scenario)
    assert event.robot_ids == tuple(sorted(np.random.default_rng(3).choice(5, 2, replace=False).tolist()))


def experiment_error(text: str) -> ScheduleError:
    with pytest.raises(ScheduleError) as caught:
        parse_experiment(textwrap.dedent(text), "exp.toml")
    return caught.value


@pytest.mark.parametrize(
    "old, new, line, where, reason",
    [
        ('name = "mine"\n', "", 3, "experiment.name", "required key is missing"),
        (
            'name = "mine"',
            'name = "mine"\ndescription = 3',
            5,
            "experiment.description",
            "expected a string, got 3",
        ),
        ('stack = "safe"', 'stack = "fast"', 7, "experiment.stack", "'fast' is not one of paper, safe"),
        ("seeds = 2", "seeds = 0", 8, "experiment.seeds", "expected a positive integer"),
        ("seeds = 2", "seedz = 2", 8, "experiment.seedz", "unknown key; did you mean 'seeds'?"),
        ("liveliness = true", "liveliness = 1", 11, "expect.liveliness", "expected true or false"),
        ("liveliness = true", "lively = true", 11, "expect.lively", "unknown key"),
        ('"run.horizon" = 20.0', '"run.horizon" = -1.0', 6, "experiment.scenario", "run.horizon"),
        ('"run.horizon" = 20.0', "run = { horizon = 20.0 }", 6, "experiment.overrides", "write dotted keys"),
        ("targets = [3]", "targets = [21]", 16, "fault[0]", "robot id(s) [21] outside 0..20"),
        (
            "at = 5.0",
            "at = 20.0",
            14,
            "fault[0]",
            "at = 20 is due at tick 200, after the run's last tick 199",
        ),
        (
            "at = 5.0",
            "at_tick = 250",
            14,
            "fault[0]",
            "at_tick = 250 is due at tick 250, after the run's last",
        ),
        # Before the horizon but after the last tick's time: no tick is ever due for it.
        (
            "at = 5.0",
            "at = 19.95",
            14,
            "fault[0]",
            "at = 19.95 is due at tick 200, after the run's last tick",
        ),
    ],
)
def test_experiment_errors(old, new, line, where, reason):
    text = EXPERIMENT.format(scenario="case:a", targets="[3]")
    assert old in text
    error = experiment_error(text.replace(old, new))
    assert (error.file, error.line, error.where) == ("exp.toml", line, where), str(error)
    assert reason in error.reason


@pytest.mark.parametrize(
    "fault, reason",
    [
        ('fault = "pause"\nduration = 5.0', "pause from 3 s overlaps fault[0] (pause 2 s to 7 s): the first"),
        ('fault = "net_drop"\nduration = 5.0\nparams = { p = 0.5 }', "one kernel drop rule is in force"),
    ],
)
def test_overlapping_faults_that_may_not_overlap_are_refused_with_the_line(fault, reason):
    """Two pauses of one robot (the first one's SIGCONT would end the second early) or two kernel drop
    rules at once: refused when the file is read, at the second one's line."""
    text = EXPERIMENT.format(scenario="case:a", targets="[3]").replace(
        'at = 5.0\nfault = "crash"', "at = 2.0\n" + fault
    )
    second = "\n[[fault]]\nat = 3.0\n" + fault + "\ntargets = [3]\n"
    if "net_drop" in fault:
        text, second = text.replace("targets = [3]", 'targets = "world"'), second.replace("[3]", '"world"')
    error = experiment_error(text + second)
    assert (error.line, error.where) == (text.count("\n") + 3, "fault[1]"), str(error)
    assert reason in error.reason


def test_a_fault_due_at_the_last_tick_is_taken():
    text = EXPERIMENT.format(scenario="case:a", targets="[3]").replace("at = 5.0", "at = 19.9")
    experiment = parse_experiment(textwrap.dedent(text), "exp.toml")
    (event,) = experiment.events(experiment.load_scenario())
    assert event.start_s == 19.9


def test_an_experiment_needs_its_table_and_a_known_scenario():
    missing = experiment_error("seed = 1\n[expect]\nsafety = true\n")
    assert (missing.where, missing.reason) == ("experiment", "expected a [experiment] table")
    unknown = experiment_error('[experiment]\nname = "x"\nscenario = "case:z"\n')
    assert (unknown.line, unknown.where) == (
        3,
        "experiment.scenario",
    ) and "unknown case 'z'" in unknown.reason
