"""The distributed swarm over real Zenoh on loopback: the world and every robot are separate processes
started by the real launcher. These tests check the numbers the pure core produces (the reference
simulator) and the membership rules under real process faults."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time

import msgpack
import numpy as np
import psutil
import pytest
import zenoh
from swarmutil import (
    alive,
    assert_same_arrays,
    finish,
    launch_argv,
    launched,
    reference_positions,
    reference_trajectory,
    trajectory,
    wait_for_manifest,
    world_json,
)

from nsb_swarm.protocol.config import zenoh_config
from nsb_swarm.protocol.keys import PROTOCOL_VERSION, Keys
from nsb_swarm.protocol.messages import Command, Pose, encode
from nsb_swarm.world.recording import read_recording
from nsb_swarm.world.scenario import interaction_reach, load_case

pytestmark = pytest.mark.network

TOLERANT = ["--lease", "5", "--deadline", "10", "--pose-deadline", "5"]
"""Timing for the tests of determinism: on a loaded machine a starved process must not drop out of the
swarm or miss a deadline, which would (rightly) change the run; these tests check the numbers, not speed."""

SMALL = ["robots.count=9"]
"""A 9-robot variant of case (a) for the fault tests: same layout rules and gains, fewer messages."""


def _overrides(settings: list[str]) -> dict:
    from nsb_swarm.deploy.scenario_args import parse_setting

    return dict(parse_setting(s) for s in settings)


def _launched_and_reference(tmp_path, settings: list[str], timeout_s: float) -> tuple[dict, dict]:
    """Launch case a with ``settings`` into tmp_path/run, wait for it to succeed, and return its
    trajectory arrays and the reference simulator's (written to tmp_path/reference)."""
    out = tmp_path / "run"
    with launched(launch_argv(out, "a", settings, TOLERANT)) as proc:
        code, err = finish(proc, timeout_s)
    assert code == 0, err
    return trajectory(out), reference_trajectory("a", _overrides(settings), tmp_path / "reference")


@pytest.mark.timeout(420)
def test_lockstep_case_a_equals_reference_bit_for_bit_peer(tmp_path):
    """Fig. 2(a), 21 robot processes and a world, peer topology, to the horizon: identical trajectory."""
    with launched(launch_argv(tmp_path, "a", extra=TOLERANT)) as proc:
        code, err = finish(proc, 400)
    assert code == 0, err
    got = trajectory(tmp_path)
    assert got["positions"].shape == (2001, 21, 2)
    assert np.array_equal(got["positions"], reference_positions("a", {}))
    world = world_json(tmp_path)
    assert world["deadline_misses"] == 0
    assert sorted(map(int, world["robots"])) == list(range(21))  # every robot's last counters came
    assert {type(value) for counters in world["robots"].values() for value in counters.values()} == {int}


@pytest.mark.timeout(300)
def test_lockstep_case_a_equals_reference_bit_for_bit_router(tmp_path):
    """The same through one router process (every session a client), over the first 40 s of the run, on
    the standard library's event loop (the peer test runs on the default, uvloop)."""
    settings = ["run.horizon=40.0"]
    extra = ["--topology", "router", "--event-loop", "asyncio", *TOLERANT]
    with launched(launch_argv(tmp_path, "a", settings, extra)) as proc:
        code, err = finish(proc, 280)
    assert code == 0, err
    got = trajectory(tmp_path)["positions"]
    assert got.shape == (401, 21, 2)
    assert np.array_equal(got, reference_positions("a", _overrides(settings)))
    assert sorted(map(int, world_json(tmp_path)["robots"])) == list(range(21))


@pytest.mark.timeout(300)
def test_sigkilled_robot_is_noticed_within_a_second_and_the_rest_converge(tmp_path):
    victim, tick_file = 4, tmp_path / "tick.json"
    with launched(launch_argv(tmp_path, "a", SMALL, ["--tick-file", str(tick_file)])) as proc:
        manifest = wait_for_manifest(tmp_path, proc)
        # Well into the run, and at the same moment of it on every machine: killed late (at a wall time
        # that a fast machine reached near the goal), its body, kept as an obstacle, closes the goal.
        _await_tick(tick_file, 150, proc)
        killed_at = time.time()
        os.kill(manifest["pids"][f"robot {victim}"], signal.SIGKILL)
        code, err = finish(proc, 280)
    assert code == 0, err
    assert f"robot {victim}" in err and "SIGKILL" in err  # the launcher reports the death
    left = [e for e in world_json(tmp_path)["membership"] if e["robot"] == victim and e["event"] == "left"]
    assert left, "the world never noticed the crash"
    assert left[0]["wall"] - killed_at < 1.0
    got = trajectory(tmp_path)
    live = got["extra_live"][-1]
    assert not live[victim] and live.sum() == 8
    final = got["positions"][-1]
    distance = np.linalg.norm(final - got["goal"], axis=1)
    assert (distance[live] <= float(got["goal_radius"])).all(), distance
    # the body stays where it stopped
    stopped = left[0]["tick"]
    assert np.array_equal(
        got["positions"][stopped + 1 :, victim],
        np.repeat(final[None, victim], len(got["positions"]) - stopped - 1, 0),
    )


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("signum", "to_group"),
    [(signal.SIGINT, False), (signal.SIGINT, True), (signal.SIGTERM, False)],
    ids=["launcher-alone", "process-group", "sigterm"],
)
def test_a_sigint_or_sigterm_stops_the_swarm_and_writes_the_run_so_far(tmp_path, signum, to_group):
    """Ctrl-C in a terminal reaches every process of the group; a tool may signal the launcher's pid
    alone (SIGINT, or SIGTERM as kill and service managers do), and then the world must hear of it too,
    and the launcher exit only once the run is written."""
    with launched(launch_argv(tmp_path, "a", SMALL), new_session=to_group) as proc:  # 200 s horizon
        manifest = wait_for_manifest(tmp_path, proc)
        time.sleep(3.0)
        if to_group:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        code, err = finish(proc, 20)
    assert code == 128 + signum, err  # the run written so far, not a finished one
    assert f"launcher: {signal.Signals(signum).name}, stopping the swarm" in err
    assert "launcher: the run so far is written" in err
    world = world_json(tmp_path)
    assert world["stop_reason"] == signal.Signals(signum).name and 0 < world["ticks"] < 2000
    assert len(trajectory(tmp_path)["positions"]) == world["ticks"] + 1
    assert not [name for name, pid in manifest["pids"].items() if alive(pid)]


def _await_tick(tick_file, tick: int, proc, timeout_s: float = 120.0) -> None:
    """Wait until the world's tick file says ``tick`` or later."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        with contextlib.suppress(OSError, ValueError, KeyError):
            if json.loads(tick_file.read_text())["tick"] >= tick:
                return
        time.sleep(0.005)
    raise AssertionError(f"the world did not reach tick {tick}")


def _running_with(text: str) -> list[int]:
    """Pids of the processes whose command line holds ``text`` (a launcher's forked children keep its)."""
    return [
        p.info["pid"]
        for p in psutil.process_iter(["pid", "cmdline"])
        if any(text in part for part in p.info["cmdline"] or ())
    ]


@pytest.mark.timeout(300)
def test_a_signal_at_any_moment_of_the_start_up_stops_the_launch_and_leaves_nothing(tmp_path):
    """SIGINT or SIGTERM to the launcher alone, or to its whole group (Ctrl-C), while it imports, forks the
    world and the robots, or waits for them to join: the launch stops with 128 + S (or, before the launcher
    runs at all, the interpreter's own death by the signal) within seconds and leaves no process. One that
    came while the robots were being forked was lost in the fork's code (the run went on to its end and
    exited 0), or left a half-forked robot waiting out its 30 s start-up timeout."""
    outcomes = []
    for k, delay in enumerate(np.arange(0.2, 1.7, 0.15)):
        signum = (signal.SIGINT, signal.SIGTERM)[k % 2]
        to_group = k % 3 == 2
        out = tmp_path / f"run{k}"
        settings = ["robots.count=12", "run.horizon=200"]
        with launched(launch_argv(out, "a", settings), new_session=to_group) as proc:
            time.sleep(delay)
            (os.killpg if to_group else os.kill)(proc.pid, signum)
            sent = time.monotonic()
            code, err = finish(proc, 60)
            outcomes.append((round(delay, 2), signum.name, to_group, code, round(time.monotonic() - sent, 1)))
        assert code in (128 + signum, -signum), (outcomes, err)
        assert outcomes[-1][-1] < 15, (outcomes, err)
        assert "Traceback" not in err, (outcomes, err)
        deadline = time.monotonic() + 5
        while _running_with(str(out)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _running_with(str(out)), outcomes
        assert not (out / "launch.tmp").exists(), outcomes
        if not (out / "run.mcap").exists():  # stopped before its first tick: nothing, not an empty directory
            assert not out.exists(), (outcomes, sorted(p.name for p in out.iterdir()))


@pytest.mark.timeout(120)
def test_a_launcher_started_with_sigint_ignored_keeps_ignoring_it(tmp_path):
    """A shell runs a background job with SIGINT ignored (the README: send such a job SIGTERM): the
    launcher leaves it so, at every moment; it ignored it early and then took it up as a stop."""
    argv = launch_argv(tmp_path, "a", ["robots.count=4", "run.horizon=20"])
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        for _ in range(10):
            time.sleep(0.1)
            proc.send_signal(signal.SIGINT)
        code, err = finish(proc, 60)
    finally:
        if proc.poll() is None:  # SIGINT would not stop it
            proc.terminate()
            proc.wait(30)
    assert code == 0, err
    assert world_json(tmp_path)["stop_reason"] == "horizon reached"


@pytest.mark.timeout(120)
def test_a_signal_before_the_swarm_has_joined_stops_it_within_seconds(tmp_path):
    """Robots still starting when the world stops have not heard its stop: the launcher stops them two
    seconds after the world has ended (it waited ten, in silence)."""
    argv = [arg for arg in launch_argv(tmp_path, "a", ["run.horizon=200"]) if arg != "--quiet"]
    with launched(argv) as proc:
        for line in proc.stderr:
            if "started in" in line:
                break
        proc.send_signal(signal.SIGTERM)
        sent = time.monotonic()
        code, err = finish(proc, 60)
    assert code == 128 + signal.SIGTERM, err
    assert time.monotonic() - sent < 8, err


@pytest.mark.timeout(120)
def test_a_second_sigint_kills_the_swarm_at_once_without_a_traceback(tmp_path):
    """An impatient second Ctrl-C while the world writes the run: every child is killed, the launcher
    says so and exits with 130 (it used to die with two tracebacks)."""
    with launched(launch_argv(tmp_path, "a", SMALL)) as proc:
        manifest = wait_for_manifest(tmp_path, proc)
        time.sleep(3.0)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        code, err = finish(proc, 20)
    assert code == 128 + signal.SIGINT, err
    assert "launcher: SIGINT again, killing the swarm" in err
    assert "Traceback" not in err
    assert not [name for name, pid in manifest["pids"].items() if alive(pid)]


@pytest.mark.timeout(120)
def test_a_launcher_killed_outright_takes_its_swarm_with_it(tmp_path):
    with launched(launch_argv(tmp_path, "a", SMALL)) as proc:
        manifest = wait_for_manifest(tmp_path, proc)
        time.sleep(3.0)
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 15.0
        while [pid for pid in manifest["pids"].values() if alive(pid)] and time.monotonic() < deadline:
            time.sleep(0.1)
    assert not [name for name, pid in manifest["pids"].items() if alive(pid)]
    world = world_json(tmp_path)  # each child ended as on SIGTERM: the world wrote the run so far
    assert world["stop_reason"] == "SIGTERM" and 0 < world["ticks"] < 2000


@pytest.mark.timeout(120)
def test_a_world_that_dies_mid_run_has_its_robots_stopped_at_once_and_its_recording_kept(tmp_path):
    with launched(launch_argv(tmp_path, "a", SMALL)) as proc:
        manifest = wait_for_manifest(tmp_path, proc)
        time.sleep(3.0)
        killed = time.monotonic()
        os.kill(manifest["pids"]["world"], signal.SIGKILL)
        code, err = finish(proc, 30)
        took = time.monotonic() - killed
    assert code == 128 + signal.SIGKILL, err
    assert "launcher: the world is gone: stopping the robots" in err
    assert took < 9.0, took  # the robots would wait 30 s for a world to come back; the launcher waited 10
    assert not [name for name, pid in manifest["pids"].items() if alive(pid)]
    assert (tmp_path / "launch.json").exists()  # beside the recording a `world --resume` takes up
    assert read_recording(tmp_path / "run.mcap").ticks.size > 0


@pytest.mark.timeout(120)
def test_a_router_that_dies_ends_the_run_written_so_far_with_exit_1(tmp_path):
    with launched(launch_argv(tmp_path, "a", SMALL, ["--topology", "router"])) as proc:
        manifest = wait_for_manifest(tmp_path, proc)
        time.sleep(3.0)
        os.kill(manifest["pids"]["router"], signal.SIGKILL)
        code, err = finish(proc, 60)
    assert code == 1, err
    assert "launcher: the router is gone" in err and "launcher: the run so far is written" in err
    world = world_json(tmp_path)
    assert world["stop_reason"] == "SIGTERM" and 0 < world["ticks"] < 2000
    assert not [name for name, pid in manifest["pids"].items() if alive(pid)]


@pytest.mark.timeout(240)
def test_sigstopped_robot_is_noticed_within_its_lease(tmp_path):
    lease = 1.0
    victim = 2
    settings = [*SMALL, "run.horizon=200.0"]  # 2000 ticks: still running at the SIGSTOP on a fast machine
    with launched(launch_argv(tmp_path, "a", settings, ["--lease", str(lease)])) as proc:
        manifest = wait_for_manifest(tmp_path, proc)
        pid = manifest["pids"][f"robot {victim}"]
        time.sleep(3.0)
        stopped_at = time.time()
        os.kill(pid, signal.SIGSTOP)
        time.sleep(lease * 3)
        os.kill(pid, signal.SIGCONT)
        code, err = finish(proc, 220)
    assert code == 0, err
    events = [e for e in world_json(tmp_path)["membership"] if e["robot"] == victim]
    left = [e for e in events if e["event"] == "left"]
    assert left, "the world never noticed the hung robot"
    latency = left[0]["wall"] - stopped_at
    assert lease * 0.5 < latency < lease + 1.0, latency
    assert not alive(pid)


def _garbage(keys: Keys) -> list[tuple[str, bytes]]:
    """Malformed, wrong-version and non-finite messages on the run's own keys."""
    pose = msgpack.packb(
        {
            "v": PROTOCOL_VERSION,
            "type": "pose",
            "robot_id": 3,
            "tick": 1,
            "t": 0.1,
            "position": [float("nan"), 1.0],
            "stamp": 0.0,
        }
    )
    wrong_version = bytearray(
        encode(Pose(robot_id=3, tick=1, t=0.1, position=np.array([1.0, 2.0]), stamp=0.0))
    )
    old = msgpack.unpackb(bytes(wrong_version))
    old["v"] = PROTOCOL_VERSION + 1
    command = msgpack.unpackb(
        encode(
            Command(
                robot_id=2,
                tick=0,
                velocity=np.zeros(2),
                active=np.zeros(3, bool),
                V=0.0,
                independence=1.0,
                singular=False,
                stalled=False,
                neighbours_heard=0,
                max_age=0.0,
                saturated=False,
                sigma_o=None,
                stamp=0.0,
            )
        )
    )
    command["velocity"] = [float("inf"), 0.0]
    return [
        (keys.pose(3), b"\x00\xffnot msgpack at all"),
        (keys.pose(3), pose),
        (keys.pose(3), msgpack.packb(old)),
        (keys.command(2), msgpack.packb(command)),
        (keys.command(2), b"\xc1"),
        (keys.control, msgpack.packb([1, 2, 3])),
        (keys.state(1), msgpack.packb({"v": PROTOCOL_VERSION, "type": "sensed_state"})),
    ]


def _await_robot_tokens(session, keys: Keys, count: int, timeout_s: float = 60.0) -> None:
    """Until ``session`` sees ``count`` robot tokens: directly, so it is linked to every robot."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        replies = session.liveliness().get(keys.robots_alive, timeout=1.0)
        if sum(reply.ok is not None for reply in replies) >= count:
            return
        time.sleep(0.1)
    raise AssertionError(f"fewer than {count} robot tokens seen within {timeout_s} s")


@pytest.mark.timeout(240)
def test_foreign_garbage_is_counted_and_dropped_and_the_run_is_unchanged(tmp_path):
    settings = [*SMALL, "run.horizon=30.0"]
    with launched(launch_argv(tmp_path, "a", settings, TOLERANT)) as proc:
        manifest = wait_for_manifest(tmp_path, proc)
        keys = Keys(manifest["run_id"])
        conf = zenoh_config(connect=[manifest["endpoint"]], multicast=False, lease_s=1.0)
        with zenoh.open(conf) as session:
            _await_robot_tokens(session, keys, 9)  # every robot listens (its token comes last)
            for _ in range(20):
                for key, payload in _garbage(keys):
                    session.put(key, payload)
                time.sleep(0.05)
        code, err = finish(proc, 220)
    assert code == 0, err
    assert np.array_equal(trajectory(tmp_path)["positions"], reference_positions("a", _overrides(settings)))
    world = world_json(tmp_path)
    assert world["streams"]["command"]["invalid"] >= 20
    robots = world["robots"]
    # robot 3 ignores what comes on its own pose key; every other robot checks it
    assert all(robots[str(i)]["pose.invalid"] >= 20 for i in range(9) if i != 3)
    assert all(robots[str(i)]["control.invalid"] >= 20 for i in range(9))
    assert robots["1"]["state.invalid"] >= 20


COMPACT = [
    "controller.mu.centres=[-20.0, -10.0, -5.0, 0.0, 40.0, 80.0]",
    "controller.mu.outputs=[-4.0, -1.5, -0.5, 0.0, 0.4, 0.0]",
]
"""A fuzzy mu with compact support sigma* + 80 m = 100 m: robots further apart do not interact."""


@pytest.mark.timeout(300)
def test_compact_support_neighbourhoods_are_exact_and_carry_fewer_poses(tmp_path):
    """Every array of the run is the reference's but the one PROTOCOL.md names: the swarm task of a robot
    with nobody within reach is inactive (it hears no robot; the reference's hears all, at mu = 0)."""
    settings = [*COMPACT, "run.horizon=30.0"]
    got, expected = _launched_and_reference(tmp_path, settings, timeout_s=280)
    assert_same_arrays(got, expected, leave_out=["active"])
    positions = expected["positions"][:-1]  # those the commands of each tick were computed from
    gaps = np.linalg.norm(positions[:, :, None] - positions[:, None], axis=-1)
    reach = interaction_reach(load_case("a", overrides=_overrides(settings)))
    alone = (gaps < reach).sum(axis=-1) == 1
    active = expected["active"].copy()
    active[..., list(expected["tasks"]).index("swarm")] &= ~alone
    assert np.array_equal(got["active"], active)
    world = world_json(tmp_path / "run")
    heard = sum(counters["pose.received"] for counters in world["robots"].values())
    all_to_all = 300 * 21 * 20
    assert heard < 0.8 * all_to_all, heard


VARIANTS = {
    "sensing-range": ["robots.sensing_range=60.0"],
    "safe-v-max": ['controller.preset="safe"', "controller.v_max=4.0"],
    "all-obstacles-dls": ['controller.obstacle_mode="all"', 'controller.pinv="dls"'],
    "gazi-passino": ['controller.mu.kind="gazi-passino"'],
    "whole-swarm-stack": ['controller.stack=["obstacle", "swarm", "goal"]', *COMPACT],
}
"""Controller options and scenario settings that take other paths through the world and the robots: the
world's per-robot obstacle sensing, the collision task and saturation, every obstacle stacked with
damped least squares, a mu other than the fuzzy one, and a compact mu whose stack needs the whole swarm."""


@pytest.mark.timeout(180)
@pytest.mark.parametrize("variant", VARIANTS)
def test_options_of_the_controller_run_distributed_exactly_as_in_the_reference(tmp_path, variant):
    settings = [*VARIANTS[variant], "robots.count=6", "run.horizon=15.0"]
    got, expected = _launched_and_reference(tmp_path, settings, timeout_s=150)
    assert_same_arrays(got, expected)
    assert world_json(tmp_path / "run")["deadline_misses"] == 0


@pytest.mark.timeout(240)
def test_recording_of_a_sigkilled_world_holds_every_tick_up_to_the_last_flush(tmp_path):
    """run.mcap is readable after the world dies mid-run, and what it holds is the reference's run."""
    from nsb_swarm.world.recording import read_recording

    settings = [*SMALL, "run.horizon=600.0"]  # 6000 ticks: well beyond the kill on a fast machine too
    with launched(launch_argv(tmp_path, "a", settings, TOLERANT)) as proc:
        manifest = wait_for_manifest(tmp_path, proc)
        time.sleep(4.0)
        os.kill(manifest["pids"]["world"], signal.SIGKILL)
        code, err = finish(proc, 120)
    assert code == 128 + signal.SIGKILL  # the world did not finish its run, and the shell is told why
    assert "world" in err and "SIGKILL" in err
    rec = read_recording(tmp_path / "run.mcap")
    assert not rec.complete
    ticks = len(rec.ticks)
    assert ticks >= 5, ticks
    assert np.array_equal(rec.ticks, np.arange(ticks))
    reference = reference_positions("a", _overrides(settings))
    assert rec.positions.shape == (ticks, 9, 2)
    assert np.array_equal(rec.positions, reference[:ticks])
