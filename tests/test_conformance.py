"""PROTOCOL.md is enough to write a compatible robot or world: ``foreign_robot.py``, written from it
alone (its own keys, encoding, validation, liveliness, scenario query and lockstep sequence), takes
part in a world's run, alone or beside the project's robots, and ``foreign_world.py``, likewise, plays
a run with the project's robots; each run equals the reference simulator's."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from netutil import endpoint, free_port, unique_run_id
from swarmutil import assert_same_arrays, reference_trajectory, trajectory, world_json

from nsb_swarm.deploy.launch import interrupt

pytestmark = pytest.mark.network

FOREIGN = Path(__file__).with_name("foreign_robot.py")
FOREIGN_WORLD = Path(__file__).with_name("foreign_world.py")
ROBOTS = 5
SETTINGS = {"robots.count": ROBOTS, "run.horizon": 10.0}
TOLERANT = ["--lease", "5"]
"""A starved process must not drop out of the swarm, which would (rightly) change the run."""


def run_to_the_end(logs: Path, argvs: list[list[str]], timeout_s: float = 200.0) -> dict[str, str]:
    """Start every command (stderr to ``logs``/<k>.log), wait for all and check each exited with 0;
    returns what each wrote on stderr. However the test ends, a process still running is interrupted
    like Ctrl-C, then killed."""
    logs.mkdir()
    started: list[subprocess.Popen] = []
    try:
        for k, argv in enumerate(argvs):
            with open(logs / f"{k}.log", "w") as log:
                started.append(
                    subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log)
                )
        codes = [process.wait(timeout=timeout_s) for process in started]
    finally:
        for process in started:
            interrupt(process, grace_s=10.0)
    stderr = {path.name: path.read_text() for path in sorted(logs.iterdir())}
    assert codes == [0] * len(argvs), {name: text[-2000:] for name, text in stderr.items()}
    return stderr


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "nsb_swarm.deploy.cli", *args]


def _sets(settings: dict = SETTINGS) -> list[str]:
    return [f"--set={key}={value!r}" for key, value in settings.items()]


def _robot_argv(i: int, foreign: bool, run: str, port: int, clock: str = "lockstep") -> list[str]:
    network = ["--run", run, "--connect", endpoint(port), *TOLERANT, "--clock", clock]
    if foreign:
        return [sys.executable, str(FOREIGN), "--id", str(i), *network, "--pose-deadline", "10"]
    return _cli("agent", "--id", str(i), *network, "--pose-deadline", "10")


def _no_invalid_message(network: dict) -> None:
    """No stream of the world's and none of any robot's (each reports its counters) counted an invalid
    message."""
    assert {stream: counts["invalid"] for stream, counts in network["streams"].items()} == dict.fromkeys(
        network["streams"], 0
    )
    reports = network["robots"]
    assert sorted(map(int, reports)) == list(range(ROBOTS))  # every robot's counters came
    for robot, counters in reports.items():
        invalid = {name: value for name, value in counters.items() if name.endswith(".invalid") and value}
        assert not invalid, (robot, invalid)


@pytest.mark.timeout(240)
@pytest.mark.parametrize("foreign", [(0, 2, 4), tuple(range(ROBOTS))], ids=["mixed", "all-foreign"])
def test_a_robot_written_from_the_spec_alone_takes_part_and_the_run_equals_the_reference(tmp_path, foreign):
    run, port, out = unique_run_id("conf"), free_port(), tmp_path / "run"
    world = _cli("world", "--case", "a", *_sets(), "--run", run, "--listen", endpoint(port))
    world += ["--out", str(out), *TOLERANT, "--deadline", "10"]
    run_to_the_end(
        tmp_path / "logs", [world, *(_robot_argv(i, i in foreign, run, port) for i in range(ROBOTS))]
    )

    expected, got = reference_trajectory("a", SETTINGS, tmp_path / "reference"), trajectory(out)
    assert {"positions", "velocities", "active", "V", "sigma_o"} <= expected.keys()
    assert_same_arrays(got, expected)

    network = world_json(out)
    assert network["deadline_misses"] == 0
    _no_invalid_message(network)
    for robot, counters in network["robots"].items():
        assert counters["pose.received"] >= (ROBOTS - 1) * 100, (robot, counters)


@pytest.mark.timeout(240)
def test_a_realtime_robot_written_from_the_spec_alone_takes_part_in_a_realtime_run(tmp_path):
    """Realtime (PROTOCOL.md section 6), three foreign robots beside two of the project's, 4x faster
    than real time: the first tick, played as in lockstep, is the reference's bit for bit; from then on
    every robot's command is in force at every tick (zero-order hold) and no message is invalid."""
    run, port, out = unique_run_id("confrt"), free_port(), tmp_path / "run"
    world = _cli("world", "--case", "a", *_sets(), "--run", run, "--listen", endpoint(port))
    world += ["--out", str(out), *TOLERANT, "--clock", "realtime", "--realtime-factor", "4"]
    robots = [_robot_argv(i, i in (0, 2, 4), run, port, clock="realtime") for i in range(ROBOTS)]
    run_to_the_end(tmp_path / "logs", [world, *robots])

    expected, got = reference_trajectory("a", SETTINGS, tmp_path / "reference"), trajectory(out)
    assert np.array_equal(got["velocities"][0], expected["velocities"][0])
    assert np.array_equal(got["positions"][:2], expected["positions"][:2])
    assert not got["extra_deadline_miss"].any()
    network = world_json(out)
    _no_invalid_message(network)
    for robot, counters in network["robots"].items():
        assert counters["command.sent"] >= 10, (robot, counters)


@pytest.mark.timeout(240)
@pytest.mark.parametrize(
    ("case", "extra"), [("a", {}), ("b", {"robots.sensing_range": 20.0})], ids=["a", "b-sensing-range"]
)
def test_a_world_written_from_the_spec_alone_plays_the_reference_run_with_the_projects_robots(
    tmp_path, case, extra
):
    settings = {**SETTINGS, **extra}
    run, port, out = unique_run_id("confw"), free_port(), tmp_path / "run.npz"
    world = [sys.executable, str(FOREIGN_WORLD), "--case", case, *_sets(settings), "--run", run]
    world += ["--listen", endpoint(port), "--out", str(out), *TOLERANT, "--deadline", "10"]
    stderr = run_to_the_end(
        tmp_path / "logs", [world, *(_robot_argv(i, False, run, port) for i in range(ROBOTS))]
    )
    assert not [name for name, text in stderr.items() if "invalid" in text], stderr  # robots warn on any

    expected = reference_trajectory(case, settings, tmp_path / "reference")
    with np.load(out) as got:
        assert got["deadline_misses"] == 0
        for name in ("positions", "velocities"):
            assert np.array_equal(got[name], expected[name]), name
