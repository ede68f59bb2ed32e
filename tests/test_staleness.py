"""The staleness summary of world.json and the warning for a realtime swarm that fell behind its clock."""

import numpy as np
import pytest

from nsb_swarm.world.metrics import BEHIND_TICKS, age_summary, fell_behind, staleness, world_behind
from nsb_swarm.world.run import RunBuilder
from nsb_swarm.world.scenario import load_case


def test_age_summary_skips_robot_ticks_without_a_command():
    ages = np.array([[0.0, np.nan], [1.0, 2.0], [np.nan, 3.0]])
    summary = age_summary(ages)
    assert summary == pytest.approx({"mean": 1.5, "p50": 1.5, "p90": 2.7, "p99": 2.97, "max": 3.0})
    assert age_summary(np.full((2, 3), np.nan)) is None


def test_staleness_of_a_run_without_network_extras_is_empty():
    run = RunBuilder(load_case("a", overrides={"run.horizon": 0.5})).build()
    assert staleness(run) == {"data_age_ticks": None, "command_age_ticks": None}


def _ages(command_p90: float) -> dict:
    command = {"mean": 1.0, "p50": 1.0, "p90": command_p90, "p99": command_p90 + 5, "max": command_p90 + 10}
    return {"data_age_ticks": None, "command_age_ticks": command}


def test_a_swarm_that_keeps_up_gets_no_warning_and_one_that_fell_behind_is_told_what_to_do():
    assert fell_behind(_ages(BEHIND_TICKS)) is None
    assert fell_behind({"data_age_ticks": None, "command_age_ticks": None}) is None
    warning = fell_behind(_ages(6.0))
    assert warning is not None
    assert "6 or more ticks old (the oldest 16)" in warning and "--realtime-factor" in warning


def test_a_realtime_world_that_could_not_play_the_ticks_asked_says_how_far_behind_it_was():
    kept = [0.0, 5.0, 5.1, 5.2, 5.3]  # a 5 s first tick (the barrier), then 10 ticks/s
    assert world_behind(kept, 10.0) is None and world_behind(kept[:2], 80.0) is None
    warning = world_behind(kept, 40.0)
    assert warning.startswith("the world fell behind its own clock: it played 10.0 ticks/s of the 40.0")
    assert "0.25 of the speed asked" in warning
