"""The launcher's supervision loop on stand-ins for its children: what it returns and how long it waits
once a signal has come (the process tests in test_swarm_network.py cover the real thing)."""

from __future__ import annotations

import json
import signal

import pytest

from nsb_swarm.deploy import cmd_swarm
from nsb_swarm.deploy.cmd_swarm import StopSignals, _supervise


@pytest.fixture(autouse=True)
def signals_sent(monkeypatch) -> list[tuple[int, int]]:
    """The signals the launcher sends, recorded instead (the stand-ins have no process to receive them)."""
    sent: list[tuple[int, int]] = []
    monkeypatch.setattr(cmd_swarm.os, "kill", lambda pid, sig: sent.append((pid, sig)))
    return sent


class _Process:
    """A world process that stays alive for ``polls`` joins, then ends with ``exitcode``."""

    pid = 4_000_000  # no process has it: the launcher's signals to it are recorded, not sent

    def __init__(self, polls: int, exitcode: int) -> None:
        self.polls, self.final, self.joins = polls, exitcode, 0

    def is_alive(self) -> bool:
        return self.joins < self.polls

    def join(self, timeout: float | None = None) -> None:
        self.joins += 1

    @property
    def exitcode(self) -> int | None:
        return None if self.is_alive() else self.final


class _World:
    def __init__(self, process: _Process) -> None:
        self.process, self.pid = process, process.pid


class _Swarm:
    children: dict = {}

    def report_deaths(self) -> list:
        return []

    def stop(self, grace_s: float = 5.0) -> None:
        raise AssertionError("nothing to stop")


def _signalled(*signums: signal.Signals, apart_s: float = 1.0) -> StopSignals:
    """Stop signals as if ``signums`` had come ``apart_s`` seconds apart."""
    signals = StopSignals()
    for k, signum in enumerate(signums):
        signals._note(signum, None)
        signals._times[-1] = k * apart_s
    return signals


@pytest.mark.parametrize(("stop_reason", "code"), [("horizon reached", 0), ("SIGINT", 130)])
def test_a_signal_as_the_world_finished_the_run_gives_0_else_128_plus_s(tmp_path, stop_reason, code):
    """A Ctrl-C while the world writes a finished run: the run is complete, and the launcher says so with
    0 (it said 130, and a script would have thrown a complete run away)."""
    (tmp_path / "world.json").write_text(json.dumps({"stop_reason": stop_reason}))
    world = _World(_Process(polls=3, exitcode=0))
    assert _supervise(_Swarm(), world, _signalled(signal.SIGINT), tmp_path) == code


def test_after_a_signal_the_launcher_waits_for_the_world_as_long_as_it_writes(tmp_path):
    """A long run's world takes long to write: the launcher waits for it (it gave it 30 s, and its swarm's
    exit then killed the world while it wrote); a second signal is what kills at once."""
    (tmp_path / "world.json").write_text(json.dumps({"stop_reason": "SIGTERM"}))
    process = _Process(polls=2000, exitcode=0)  # 2000 polls of 0.2 s: 400 s, were they real
    assert _supervise(_Swarm(), _World(process), _signalled(signal.SIGTERM), tmp_path) == 143
    assert process.joins >= 2000


def test_a_second_signal_kills_the_swarm_at_once(tmp_path):
    stopped = []

    class Swarm(_Swarm):
        def stop(self, grace_s: float = 5.0) -> None:
            stopped.append(grace_s)

    world = _World(_Process(polls=10, exitcode=0))
    assert _supervise(Swarm(), world, _signalled(signal.SIGINT, signal.SIGINT), tmp_path) == 130
    assert stopped == [0.0]


def test_a_signal_that_came_as_the_world_ended_counts_as_the_stop(tmp_path):
    """Ctrl-C reaches the launcher and the world at once, and the world is gone before the launcher
    looks: the launch was stopped by the signal (128 + S), not lost with its world (the world's 1)."""
    world = _World(_Process(polls=0, exitcode=1))
    assert _supervise(_Swarm(), world, _signalled(signal.SIGINT), tmp_path) == 130


def test_a_world_signalled_directly_is_a_stopped_run_even_if_the_launcher_heard_nothing(tmp_path):
    """A launcher that ignores SIGINT (a script's background job) while a Ctrl-C reaches its world: the
    world wrote the run so far and exited 0, and the launcher said 0, as for a finished run."""
    (tmp_path / "world.json").write_text(json.dumps({"stop_reason": "SIGINT"}))
    world = _World(_Process(polls=3, exitcode=0))
    assert _supervise(_Swarm(), world, StopSignals(), tmp_path) == 130


def test_two_copies_of_one_signal_back_to_back_are_one_stop_not_a_kill(tmp_path, signals_sent):
    """``timeout`` sends SIGTERM to the launcher and then to its group at once: that is one stop; the
    world (paused, say) is sent SIGCONT and the signal, and is waited for."""
    (tmp_path / "world.json").write_text(json.dumps({"stop_reason": "SIGTERM"}))
    world = _World(_Process(polls=5, exitcode=0))
    signals = _signalled(signal.SIGTERM, signal.SIGTERM, apart_s=0.001)
    assert _supervise(_Swarm(), world, signals, tmp_path) == 143
    assert signals_sent == [(world.pid, signal.SIGCONT), (world.pid, signal.SIGTERM)]


def test_a_world_the_launcher_itself_stopped_for_its_lost_router_gives_1(tmp_path):
    """The router died and the launcher sent the world SIGTERM: world.json says SIGTERM, and the exit is
    the router's 1, not a signal's 143."""

    class Swarm(_Swarm):
        def report_deaths(self) -> list:
            return [type("Child", (), {"name": "router"})()]

        def stop(self, grace_s: float = 5.0) -> None:
            pass

    (tmp_path / "world.json").write_text(json.dumps({"stop_reason": "SIGTERM"}))
    world = _World(_Process(polls=3, exitcode=0))
    assert _supervise(Swarm(), world, StopSignals(), tmp_path) == 1
