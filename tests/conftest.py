"""Shared fixtures. Every test has a timeout (pytest-timeout, set in pyproject.toml), and every test is
checked for processes it left behind: a test that leaves a child process running fails."""

from __future__ import annotations

import time

import psutil
import pytest


def _children() -> list[psutil.Process]:
    try:
        return psutil.Process().children(recursive=True)
    except psutil.Error:
        return []


@pytest.fixture(autouse=True)
def no_process_left_behind():
    """Fail the test if it leaves a child process running (after a short grace period to exit)."""
    before = {p.pid for p in _children()}
    yield
    deadline = time.monotonic() + 5.0
    leftover = [p for p in _children() if p.pid not in before]
    while leftover and time.monotonic() < deadline:
        time.sleep(0.05)
        leftover = [p for p in leftover if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    for p in leftover:
        p.kill()
    assert not leftover, f"processes left behind: {[(p.pid, p.cmdline()) for p in leftover]}"
