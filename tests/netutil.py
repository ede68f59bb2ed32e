"""Helpers for tests that use real Zenoh sessions and child processes on the loopback interface.

Every session is configured with multicast scouting off and explicit ``tcp/127.0.0.1:<port>``
endpoints; every run uses its own run id so tests running side by side never hear each other; every
child process is killed and reaped when its ``with`` block ends, however the test ends.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import select
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence

import zenoh

from nsb_swarm.protocol.config import zenoh_config

_handed_out: set[int] = set()
_run_counter = itertools.count()

TEST_LEASE_S = 1.0
"""Lease of every test session, seconds: a stopped process leaves the swarm within about this long."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago and was not handed out before by this process."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        if port not in _handed_out:
            _handed_out.add(port)
            return port


def endpoint(port: int) -> str:
    """The loopback TCP endpoint of ``port``."""
    return f"tcp/127.0.0.1:{port}"


def unique_run_id(tag: str = "t") -> str:
    """A run id (a valid key chunk) unique across the processes running on this machine."""
    return f"{tag}{os.getpid()}x{next(_run_counter)}x{time.monotonic_ns()}"


def peer_config(
    listen_port: int | None = None,
    connect_ports: Sequence[int] = (),
    lease_s: float = TEST_LEASE_S,
    mode: str = "peer",
) -> zenoh.Config:
    """A loopback session configuration: listen on ``listen_port`` (default: an ephemeral port) and
    connect to ``connect_ports``; multicast scouting off."""
    listen = [endpoint(listen_port)] if listen_port is not None else []
    return zenoh_config(
        mode=mode,
        connect=[endpoint(p) for p in connect_ports],
        listen=listen,
        multicast=False,
        lease_s=lease_s,
    )


@contextlib.contextmanager
def child_process(code: str, *args: str) -> Iterator[subprocess.Popen]:
    """Run ``python -u -c code args...`` with pipes for stdin, stdout and stderr; kill and reap it at exit.

    Yields:
        The running process (``sys.argv[1:]`` in the child are ``args``).
    """
    proc = subprocess.Popen(
        [sys.executable, "-u", "-c", code, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        for pipe in (proc.stdin, proc.stdout, proc.stderr):
            pipe.close()


def expect_line(proc: subprocess.Popen, expected: str, timeout: float) -> None:
    """Read the child's stdout until a line equal to ``expected`` arrives.

    Raises:
        AssertionError: on timeout or if the child exits first, with what it printed.
    """
    deadline = time.monotonic() + timeout
    buffer = b""
    fd = proc.stdout.fileno()
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            break
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        buffer += chunk
        if expected in buffer.decode(errors="replace").splitlines():
            return
    stderr = _read_available(proc.stderr.fileno())
    raise AssertionError(f"child did not print {expected!r}; stdout={buffer!r} stderr={stderr!r}")


def _read_available(fd: int) -> bytes:
    data = b""
    while select.select([fd], [], [], 0.2)[0]:
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        data += chunk
    return data
