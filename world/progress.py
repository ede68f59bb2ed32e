"""A status line that suits where it goes: redrawn in place on a terminal, whole lines in a log.

A carriage-return progress display is right on a terminal and wrong anywhere else: piped to a file or
a CI log it becomes one endless line. ``StatusLine`` redraws in place only when its stream is a
terminal; elsewhere it writes a complete line now and then.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import TextIO

TERMINAL_REFRESH_S = 0.25
"""Default: the shortest interval between two redraws on a terminal, seconds."""

LOG_INTERVAL_S = 5.0
"""Default: the shortest interval between two lines written to a file or pipe, seconds."""


class StatusLine:
    """One line of status on a stream (stderr by default).

    On a terminal the line is redrawn in place at most every ``refresh_s``; on anything else it is
    written as a whole line at most every ``log_interval_s``. A final status is always written and ends
    the line.
    """

    def __init__(
        self,
        stream: TextIO | None = None,
        refresh_s: float = TERMINAL_REFRESH_S,
        log_interval_s: float = LOG_INTERVAL_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.terminal = is_terminal(self.stream)
        self.interval = refresh_s if self.terminal else log_interval_s
        self.clock = clock
        self.shown = -math.inf

    def due(self, final: bool = False) -> bool:
        """Whether a status given now would be written (so that it need not be built when it would not)."""
        return final or self.clock() - self.shown >= self.interval

    def show(self, text: str, final: bool = False) -> None:
        """Write ``text`` if it is ``due``."""
        if not self.due(final):
            return
        self.shown = self.clock()
        if self.terminal:
            self.stream.write(f"\r{text}\n" if final else f"\r{text}")
        else:
            self.stream.write(f"{text}\n")
        self.stream.flush()


def is_terminal(stream: TextIO) -> bool:
    """Whether ``stream`` is an interactive terminal (False for files, pipes and closed streams)."""
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def after_status(stream: TextIO) -> str:
    """What to write before a message on ``stream`` that may hold a ``StatusLine``: a line break on a
    terminal (the status line there has none), nothing elsewhere (its lines are whole)."""
    return "\n" if is_terminal(stream) else ""
