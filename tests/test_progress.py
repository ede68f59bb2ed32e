"""The status line: in place on a terminal, whole lines in a log, throttled either way."""

import io

from nsb_swarm.world.progress import StatusLine, after_status, is_terminal


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_on_a_terminal_the_line_is_redrawn_in_place_at_most_every_refresh():
    stream, clock = Terminal(), Clock()
    status = StatusLine(stream, refresh_s=0.5, log_interval_s=60.0, clock=clock)
    for step in range(6):  # 0.0, 0.2, ... 1.0 s
        status.show(f"tick {step}")
        clock.now += 0.2
    status.show("done", final=True)
    assert stream.getvalue() == "\rtick 0\rtick 3\rdone\n"


def test_in_a_log_each_status_is_a_whole_line_at_most_every_log_interval():
    stream, clock = io.StringIO(), Clock()
    status = StatusLine(stream, refresh_s=0.5, log_interval_s=5.0, clock=clock)
    for step in range(12):  # one a second
        status.show(f"tick {step}")
        clock.now += 1.0
    status.show("done", final=True)
    assert stream.getvalue() == "tick 0\ntick 5\ntick 10\ndone\n"


def test_due_says_whether_a_status_would_be_written():
    clock = Clock()
    status = StatusLine(io.StringIO(), log_interval_s=5.0, clock=clock)
    assert status.due()
    status.show("first")
    clock.now += 1.0
    assert not status.due() and status.due(final=True)
    clock.now += 4.0
    assert status.due()


def test_streams_that_cannot_say_or_are_closed_are_not_terminals():
    closed = io.StringIO()
    closed.close()
    assert not is_terminal(closed)
    assert not is_terminal(object())  # type: ignore[arg-type]
    assert is_terminal(Terminal())


def test_a_message_after_a_status_starts_on_a_line_of_its_own():
    assert after_status(Terminal()) == "\n"  # the status line on a terminal has no line break
    assert after_status(io.StringIO()) == ""  # in a log its lines are whole already
