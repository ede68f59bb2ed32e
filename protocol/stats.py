"""Per-stream counters, and decoding that counts a malformed message instead of crashing on it."""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable

from nsb_swarm.protocol.messages import Message, ProtocolError, decode

_LOG = logging.getLogger("nsb_swarm.protocol")


class StreamStats:
    """Counters of one stream (``"pose"``, ``"command"``, ...) as one process sees it.

    Attributes:
        name: the stream's name, used in warnings.
        sent: messages this process published.
        received: valid messages this process accepted.
        invalid: payloads refused by validation (see ``invalid_by_kind`` for why).
        dropped: valid messages the node discarded (stale tick, duplicate, late: the node decides).
        invalid_by_kind: ``ProtocolError.kind`` -> count.
    """

    def __init__(
        self,
        name: str,
        warn_interval_s: float = 5.0,
        logger: logging.Logger = _LOG,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Start every counter at zero.

        Args:
            name: the stream's name.
            warn_interval_s: at most one warning per this many seconds; the ones held back are counted
                and reported in the next warning.
            logger: where warnings go.
            clock: monotonic clock in seconds (injectable for tests).
        """
        self.name = name
        self.sent = 0
        self.received = 0
        self.invalid = 0
        self.dropped = 0
        self.invalid_by_kind: Counter[str] = Counter()
        self._warn_interval_s = warn_interval_s
        self._logger = logger
        self._clock = clock
        self._last_warning: float | None = None
        self._held_back = 0

    def as_dict(self) -> dict[str, int]:
        """The four counters ``{"sent", "received", "invalid", "dropped"}``, then ``"invalid.<class>"`` for
        each class of ``invalid_by_kind`` that counted any (PROTOCOL.md section 4's classes)."""
        counters = {
            "sent": self.sent,
            "received": self.received,
            "invalid": self.invalid,
            "dropped": self.dropped,
        }
        counters.update({f"invalid.{kind}": n for kind, n in sorted(self.invalid_by_kind.items()) if n})
        return counters

    def decode_or_count(
        self,
        payload: bytes,
        expected: type[Message] | tuple[type[Message], ...] | None = None,
        n_robots: int | None = None,
        key: str = "",
        robot_id: int | None = None,
    ) -> Message | None:
        """Decode ``payload``; count it as received, or as invalid (and warn) and return None.

        Args:
            payload: the bytes received.
            expected: message class(es) acceptable on this stream, as for ``decode``.
            n_robots: swarm size for the robot id check, as for ``decode``.
            key: the key the payload came on, quoted in the warning.
            robot_id: the robot id the message must carry, as for ``decode``.
        """
        try:
            msg = decode(payload, expected, n_robots, robot_id)
        except ProtocolError as error:
            self.invalid += 1
            self.invalid_by_kind[error.kind] += 1
            self._warn(f"{self.name}: dropped invalid message{' on ' + key if key else ''}: {error.reason}")
            return None
        self.received += 1
        return msg

    def refuse(self, kind: str, line: str) -> None:
        """Count a message ``decode_or_count`` received as invalid after all, for a check of the
        receiver's own (class ``kind``), and warn with ``line`` (rate limited)."""
        self.received -= 1
        self.invalid += 1
        self.invalid_by_kind[kind] += 1
        self._warn(f"{self.name}: dropped {line}")

    def _warn(self, line: str) -> None:
        now = self._clock()
        if self._last_warning is not None and now - self._last_warning < self._warn_interval_s:
            self._held_back += 1
            return
        if self._held_back:
            line += f" ({self._held_back} more invalid since the last warning)"
        self._logger.warning(line)
        self._last_warning = now
        self._held_back = 0
