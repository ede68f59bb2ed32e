"""The experiment report: fault windows, detection and rejoin latencies, recovery, the three invariants and
their numbers, the aggregate over seeds, provenance, and the figure (it decodes and holds every panel)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from nsb_swarm.deploy.report import (
    FIGURE_PANELS,
    INVARIANTS,
    RECOVERY_ABSOLUTE_M,
    RunData,
    aggregate,
    data,
    detection,
    fault_window,
    git_revision,
    invariants,
    liveness,
    not_run_report,
    processes,
    recovery,
    robot_latency,
    safety,
    save_report_figure,
    stream_totals,
    survivors,
    wall_at,
)
from nsb_swarm.deploy.schedule import DownParams, FaultEvent, NoParams, parse_experiment
from nsb_swarm.protocol.faults import DropSpec
from nsb_swarm.world.metrics import summarise
from nsb_swarm.world.reference import simulate
from nsb_swarm.world.scenario import load_case


def event(fault: str, start: float, end: float | None = None, params=None) -> FaultEvent:
    return FaultEvent(start, end, fault, (1,), params or NoParams())


@pytest.fixture(scope="module")
def small_run():
    """The reference run of a 9-robot case (a) over 30 s, with a distributed run's extras: robot 2 leaves
    at step 100."""
    run = simulate(load_case("a", 0, {"robots.count": 9, "run.horizon": 30.0}))
    live = np.ones((run.steps, 9), dtype=bool)
    live[100:, 2] = False
    age = np.zeros((run.steps, 9))
    return dataclasses.replace(run, extras={"live": live, "data_age": age})


# --- windows, clock, latencies -----------------------------------------------------------------------


def test_fault_windows():
    assert fault_window(event("crash", 5.0), 100.0) == (5.0, 5.0)
    assert fault_window(event("world_crash", 5.0, 8.0, DownParams(3.0)), 100.0) == (5.0, 5.0)
    assert fault_window(event("restart", 5.0, 7.0, DownParams(2.0)), 100.0) == (5.0, 7.0)
    assert fault_window(event("drop", 5.0, None, DropSpec(p=0.1)), 100.0) == (5.0, 100.0)
    assert fault_window(event("pause", 5.0, 150.0), 100.0) == (5.0, 100.0)


CLOCK = [
    [0, 0.0, 100.0],
    [10, 1.0, 100.2],
    [11, 1.1, 100.22],
    [13, 1.3, 100.3],
    [5, 0.5, 105.0],
    [6, 0.6, 105.1],
]


def test_wall_at_reads_the_tick_clock_after_a_given_time():
    assert wall_at(CLOCK, 11, 0.0) == 100.22
    assert wall_at(CLOCK, 12, 0.0) == 100.3  # tick 12 was not seen: the first later one
    assert wall_at(CLOCK, 6, 101.0) == 105.1  # after a world restart the ticks start over
    assert wall_at(CLOCK, 14, 0.0) is None


def test_robot_latency_by_the_world_and_by_the_peers():
    live = np.ones((20, 4), dtype=bool)
    live[11:, 3] = False  # the step of tick 11 is the first without robot 3
    world = {
        "membership": [
            {"robot": 3, "event": "left", "tick": 5, "wall": 99.0},  # an earlier departure
            {"robot": 3, "event": "joined", "tick": 6, "wall": 99.5},
            {"robot": 3, "event": "left", "tick": 11, "wall": 100.25},
            {"robot": 2, "event": "left", "tick": 20, "wall": 100.9},  # the swarm's stop at the end
        ],
        "ticks": 20,
    }
    record = {"wall": 100.21, "tick": 10}
    got = robot_latency(record, 3, world, live, CLOCK, leaving=True)
    assert got["robot"] == 3 and got["world_s"] == pytest.approx(0.04)
    assert got["peers_tick"] == 12 and got["peers_ticks"] == 2
    assert got["peers_s"] == pytest.approx(100.3 - 100.21)
    never = robot_latency(record, 2, world, live, CLOCK, leaving=True)
    assert never["world_s"] is None and never["peers_tick"] is None and never["peers_s"] is None


def test_detection_lists_removals_rejoins_and_world_restarts():
    live = np.ones((30, 3), dtype=bool)
    live[12:20, 1] = False
    runner = {
        "clock": [[k, k * 0.1, 100.0 + k * 0.02] for k in range(30)],
        "nemesis": {
            "applied": [
                {
                    "entry": 0,
                    "fault": "restart",
                    "verb": "kill",
                    "robot_ids": [1],
                    "tick": 11,
                    "wall": 100.21,
                },
                {"entry": 1, "fault": "drop", "verb": "drop", "robot_ids": [0], "tick": 12, "wall": 100.22},
                {
                    "entry": 0,
                    "fault": "restart",
                    "verb": "start",
                    "robot_ids": [1],
                    "tick": 15,
                    "wall": 100.3,
                },
                {
                    "entry": 2,
                    "fault": "world_crash",
                    "verb": "crash_world",
                    "robot_ids": [],
                    "tick": 25,
                    "wall": 100.5,
                    "restarted_wall": 100.55,
                },
            ]
        },
    }
    world = {
        "membership": [
            {"robot": 1, "event": "left", "tick": 11, "wall": 100.23},
            {"robot": 1, "event": "joined", "tick": 19, "wall": 100.37},
        ]
    }
    found = detection(runner, world, live)
    assert [d["what"] for d in found] == ["leave", "rejoin", "world restart"]
    leave, rejoin, restart = found
    assert leave["robots"][0]["world_s"] == pytest.approx(0.02) and leave["robots"][0]["peers_tick"] == 13
    assert rejoin["robots"][0]["world_s"] == pytest.approx(0.07) and rejoin["robots"][0]["peers_tick"] == 21
    assert restart["resumed_tick"] == 28 and restart["resumed_s"] == pytest.approx(100.56 - 100.5)


def test_detection_leaves_out_robots_whose_process_had_already_exited():
    """A pause of robots 1 and 2 after robot 1 crashed reached robot 2 only: robot 1 neither left
    again nor came back; an action that reached nobody is no detection at all."""
    pause = {"entry": 1, "fault": "pause", "robot_ids": [1, 2], "tick": 30, "wall": 101.0}
    runner = {
        "clock": [],
        "nemesis": {
            "applied": [
                {**pause, "verb": "stop", "pids": {"2": 502}, "error": "robot(s) [1] had already exited"},
                {**pause, "verb": "cont", "pids": {"2": 502}, "tick": 40, "wall": 102.0},
                {**pause, "robot_ids": [1], "verb": "stop", "pids": {}, "error": "robot(s) [1] had ..."},
            ]
        },
    }
    found = detection(runner, {"membership": []}, None)
    assert [(d["what"], [r["robot"] for r in d["robots"]]) for d in found] == [
        ("leave", [2]),
        ("rejoin", [2]),
    ]
    assert found[0]["error"].startswith("robot(s) [1]")


# --- recovery ----------------------------------------------------------------------------------------


def test_recovery_is_when_the_faulty_run_settles_within_tolerance_of_the_control_run():
    times = np.arange(11.0)
    control = np.full(11, 100.0)
    faulty = np.array([100, 100, 100, 130, 120, 110, 106, 104, 103, 101, 100], dtype=float)
    got = recovery(times, faulty, control, window_end=3.0)
    assert got["recovered_at"] == 7.0 and got["recovery_s"] == 4.0  # within 5 m (5 %) from t = 7 on
    assert got["max_deviation_m"] == 30.0
    faulty[8] = 110.0  # leaves the tolerance again: settles only after that
    assert recovery(times, faulty, control, 3.0)["recovered_at"] == 9.0
    faulty[-1] = 200.0
    never = recovery(times, faulty, control, 3.0)
    assert never["recovered_at"] is None and never["recovery_s"] is None


def test_recovery_tolerance_is_at_least_one_metre_and_zero_when_never_disturbed():
    times = np.arange(5.0)
    control = np.full(5, 2.0)  # 5 % of 2 m is 0.1 m: the 1 m floor applies
    faulty = control + RECOVERY_ABSOLUTE_M * 0.9
    assert recovery(times, faulty, control, 1.0)["recovery_s"] == 0.0


# --- invariants --------------------------------------------------------------------------------------


def test_safety_counts_obstacle_entries_and_contacts_only_under_the_collision_task(small_run):
    metrics = summarise(small_run)
    verdict = safety(small_run, metrics)
    assert verdict["verdict"] == "pass" and verdict["robots_inside_obstacles"] == 0
    assert not verdict["contacts_checked"] and verdict["min_clearance_m"] > 0
    positions = small_run.positions.copy()
    positions[50:, 4] = small_run.scenario.obstacle_centres[0]
    inside = dataclasses.replace(small_run, positions=positions)
    failed = safety(inside, summarise(inside))
    assert failed["verdict"] == "fail" and failed["robots_inside_obstacles"] == 1
    assert failed["obstacle_events"][0]["robot"] == 4 and failed["obstacle_events"][0]["step"] == 50


def test_safety_under_the_safe_stack_fails_on_a_contact():
    run = simulate(load_case("a", 0, {"robots.count": 5, "run.horizon": 2.0, "controller.preset": "safe"}))
    positions = run.positions.copy()
    positions[-1, 1] = positions[-1, 0] + 0.1
    touching = dataclasses.replace(run, positions=positions)
    got = safety(touching, summarise(touching))
    assert got["contacts_checked"] and got["contact_pairs"] == 1 and got["verdict"] == "fail"
    assert safety(run, summarise(run))["verdict"] == "pass"


def test_liveness_needs_every_survivor_at_the_goal(small_run):
    assert survivors(small_run).tolist() == [0, 1, 3, 4, 5, 6, 7, 8]
    early = liveness(small_run)  # 30 s is too short for case (a)
    assert early["verdict"] == "fail" and early["survivors"] == [0, 1, 3, 4, 5, 6, 7, 8]
    assert early["arrived"] < 8 and set(early["not_arrived"]) <= {"0", "1", "3", "4", "5", "6", "7", "8"}
    positions = small_run.positions.copy()
    positions[-1] = small_run.scenario.goal
    positions[-1, 2] = [0.0, 0.0]  # the departed robot is not a survivor
    arrived = liveness(dataclasses.replace(small_run, positions=positions))
    assert arrived["verdict"] == "pass" and arrived["arrived"] == 8 and arrived["max_final_distance_m"] == 0.0


def world_json(robots: list[int]) -> dict:
    counters = {"pose.sent": 10.0, "pose.received": 80.0, "pose.invalid": 1.0, "pose.dropped": 2.0}
    return {
        "streams": {"command": {"sent": 0, "received": 90, "invalid": 0, "dropped": 1}},
        "robots": {str(i): dict(counters) for i in robots},
        "deadline_misses": 3,
    }


def rundata(run, ticks, complete=True, robots=(0, 1, 3, 4, 5, 6, 7, 8)) -> RunData:
    return RunData(Path("seed-0/faulty"), {}, world_json(list(robots)), run, ticks, complete, "")


def test_data_needs_every_tick_a_complete_recording_and_every_survivors_counters(small_run):
    alive = survivors(small_run)
    steps = small_run.steps
    good = data(rundata(small_run, np.arange(steps)), steps, alive)
    assert good["verdict"] == "pass" and good["ticks_in_recording"] == steps
    assert good["streams"]["robots"]["pose"] == {
        "sent": 80.0,
        "received": 640.0,
        "invalid": 8.0,
        "dropped": 16.0,
    }
    assert good["streams"]["world"]["command"]["received"] == 90 and good["deadline_misses"] == 3
    gap = np.delete(np.arange(steps), 17)
    assert data(rundata(small_run, gap), steps, alive)["verdict"] == "fail"
    assert data(rundata(small_run, np.arange(steps), complete=False), steps, alive)["verdict"] == "fail"
    silent = data(rundata(small_run, np.arange(steps), robots=(0, 1, 3)), steps, alive)
    assert silent["verdict"] == "fail" and silent["survivors_without_counters"] == [4, 5, 6, 7, 8]
    unread = data(rundata(None, None), steps, [])
    assert unread["verdict"] == "fail" and unread["ticks_in_recording"] is None


def test_a_run_without_a_run_directory_fails_every_invariant():
    got = invariants(rundata(None, None), 300, {"safety": True, "liveness": False, "data": True})
    assert {name: v["verdict"] for name, v in got.items()} == {
        "safety": "fail",
        "liveness": "fail",
        "data": "fail",
        "processes": "fail",
    }
    assert got["safety"]["reason"] == "the world wrote no run directory"
    assert [got[name]["expected"] for name in INVARIANTS] == [True, False, True, True]


def test_a_process_that_died_of_anything_but_the_nemesis_fails_the_processes_verdict():
    killed = {"fault": "crash", "signal": "SIGKILL", "robot_ids": [2], "world": False}
    world_killed = {"fault": "world_crash", "signal": "SIGKILL", "world": True}
    runner = {
        "nemesis": {"applied": [killed, world_killed]},
        "exit_codes": {"world (ended 1)": -9, "world": 0, "robot 0": 0, "robot 1": 0, "robot 2": -9},
    }
    assert processes(runner) == {"verdict": "pass", "unexpected_exits": {}}
    runner["exit_codes"] |= {"robot 1": 1, "robot 0": -9}  # a traceback; a SIGKILL nobody sent
    assert processes(runner) == {"verdict": "fail", "unexpected_exits": {"robot 0": -9, "robot 1": 1}}
    assert processes({})["verdict"] == "fail"


def test_stream_totals_sum_the_robots_counters_per_stream():
    totals = stream_totals({"robots": {"0": {"state.received": 3.0}, "1": {"state.received": 4.0, "x": 1.0}}})
    assert totals["robots"] == {"state": {"received": 7.0}, "x": {"x": 1.0}} and totals["world"] == {}
    assert totals["world_faults"] == {}
    lossy = {"fault_counters": {"fault.1-drop.command.dropped": 123}}
    assert stream_totals(lossy)["world_faults"] == {"fault.1-drop.command.dropped": 123}
    by_class = {"0": {"pose.invalid": 2.0, "pose.invalid.clock": 2.0}, "1": {"pose.invalid.clock": 1.0}}
    assert stream_totals({"robots": by_class})["robots"] == {"pose": {"invalid": 2.0, "invalid.clock": 3.0}}


# --- aggregate ---------------------------------------------------------------------------------------


def seed_result(safe: str, live: str, recovery_s, world_s, exits: str = "pass") -> dict:
    verdicts = {
        "safety": {"verdict": safe, "expected": True},
        "liveness": {"verdict": live, "expected": True},
        "data": {"verdict": "pass", "expected": False},
        "processes": {"verdict": exits, "expected": True},
    }
    robots = [{"world_s": world_s, "peers_ticks": 2, "peers_s": 0.05}]
    return {
        "runs": {"faulty": {"status": "completed"}, "control": {"status": "completed"}},
        "invariants": verdicts,
        "control_invariants": verdicts,
        "detection": [{"what": "leave", "robots": robots}, {"what": "world restart", "resumed_s": 4.0}],
        "recovery": {"recovery_s": recovery_s},
    }


def test_aggregate_rates_over_seeds():
    total = aggregate([seed_result("pass", "pass", 2.0, 0.01), seed_result("pass", "fail", None, 0.03)])
    assert total["seeds"] == 2 and total["runs_completed"] == {"faulty": 2, "control": 2}
    assert total["invariants"]["safety"] == {"expected": True, "passed": 2, "rate": 1.0, "control_passed": 2}
    assert total["invariants"]["liveness"]["rate"] == 0.5 and not total["all_expected_hold"]
    assert total["detection"]["leave_world_s"] == {"n": 2, "mean": 0.02, "median": 0.02, "max": 0.03}
    assert total["detection"]["rejoin_world_s"]["n"] == 0
    assert total["detection"]["world_resumed_s"] == {"n": 2, "mean": 4.0, "median": 4.0, "max": 4.0}
    assert total["recovery"] == {
        "recovered": 1,
        "rate": 0.5,
        "recovery_s": {"n": 1, "mean": 2.0, "median": 2.0, "max": 2.0},
    }
    assert aggregate([seed_result("pass", "pass", 1.0, 0.01)])["all_expected_hold"]
    assert not aggregate([seed_result("pass", "pass", 1.0, 0.01, exits="fail")])["all_expected_hold"]


# --- provenance and the not-run report ---------------------------------------------------------------


def test_git_revision_outside_and_inside_a_checkout(tmp_path):
    assert git_revision(tmp_path) is None
    here = git_revision(Path(__file__).resolve().parent)
    if here is not None:  # a source checkout (an installed copy of the tests has none)
        assert len(here["revision"]) == 40 and isinstance(here["dirty"], bool)


EXPERIMENT = """\
seed = 1
[experiment]
name = "drops"
scenario = "case:a"
overrides = { "robots.count" = 5, "run.horizon" = 5.0 }
seeds = 2
[expect]
safety = true
[[fault]]
at = 1.0
duration = 1.0
fault = "net_drop"
targets = "world"
params = { p = 0.1 }
"""


def test_a_report_of_an_experiment_not_run_says_why_and_what_it_was(tmp_path):
    path = tmp_path / "drops.toml"
    path.write_text(EXPERIMENT)
    experiment = parse_experiment(EXPERIMENT, str(path))
    report = json.loads(json.dumps(not_run_report(experiment, (0, 1), "not root")))
    assert report["status"] == "not_run" and report["reason"] == "not root" and report["seeds"] == []
    prov = report["provenance"]
    assert prov["experiment"]["text"] == EXPERIMENT and prov["experiment"]["name"] == "drops"
    assert prov["experiment"]["expect"] == {"safety": True, "liveness": False, "data": False}
    assert prov["seeds"] == [0, 1] and prov["scenario"]["robots"]["count"] == 5
    assert prov["schedule"]["events"][0]["fault"] == "net_drop" and prov["schedule"]["seed"] == 1
    assert prov["versions"]["numpy"] == np.__version__ and prov["machine"]["cpus"] >= 1


# --- the figure --------------------------------------------------------------------------------------


def test_the_figure_decodes_and_overlays_faulty_and_control_with_fault_windows(tmp_path, small_run):
    events = [event("crash", 10.0), event("pause", 15.0, 20.0)]
    path = tmp_path / "report.png"
    drawn = save_report_figure(small_run, small_run, events, path, "test")
    assert drawn == list(FIGURE_PANELS)
    image = imread(path)
    assert image.ndim == 3 and image.shape[0] > 500 and image.shape[1] > 1000
    only_control = save_report_figure(None, small_run, events, tmp_path / "control.png", "control only")
    assert only_control == list(FIGURE_PANELS)
    plain = dataclasses.replace(small_run, extras={})  # a reference run: no live mask, no data ages
    assert save_report_figure(plain, None, [], tmp_path / "plain.png", "plain") == list(FIGURE_PANELS[:4])
    with pytest.raises(ValueError, match="no run"):
        save_report_figure(None, None, events, tmp_path / "none.png", "nothing")
