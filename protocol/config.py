"""Zenoh session configuration shared by every process, and the quality of service of every stream.

Every process takes the same connection flags as zenoh-python's examples (``--mode``, ``-e``, ``-l``,
``-c``, ``--cfg KEY:VALUE``) plus ``--lease``. Defaults are for one machine: multicast scouting off (it
picks a real network interface), listening on ``tcp/127.0.0.1:0`` rather than every interface, and a
1.5 s lease so a hung process leaves the swarm quickly. Gossip scouting stays on: it is how peers
that all connect to one endpoint discover each other and form a mesh.
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # zenoh is imported where a config is built, so argument parsing stays light
    import zenoh

MODES = ("peer", "client", "router")
LOOPBACK_LISTEN = "tcp/127.0.0.1:0"
DEFAULT_LEASE_S = 1.5


def add_zenoh_arguments(parser: argparse.ArgumentParser, with_mode: bool = True) -> None:
    """Add the Zenoh connection flags to ``parser`` (read them back with ``zenoh_config_from_args``);
    without ``with_mode`` there is no ``--mode`` and the parser must set a default ``mode``."""
    group = parser.add_argument_group("zenoh")
    if with_mode:
        group.add_argument(
            "--mode",
            "-m",
            choices=MODES,
            default=None,
            help="Zenoh session mode (default: the file's, else peer)",
        )
    group.add_argument(
        "--connect",
        "-e",
        metavar="ENDPOINT",
        action="append",
        default=[],
        help="endpoint to connect to (repeatable)",
    )
    group.add_argument(
        "--listen",
        "-l",
        metavar="ENDPOINT",
        action="append",
        default=[],
        help=f"endpoint to listen on (repeatable; default {LOOPBACK_LISTEN})",
    )
    group.add_argument("--config", "-c", metavar="FILE", help="a Zenoh JSON5 configuration file")
    group.add_argument(
        "--cfg",
        metavar="KEY:VALUE",
        action="append",
        default=[],
        help="set a Zenoh configuration key to a JSON5 value, e.g. --cfg='transport/unicast/max_links:2' "
        "(repeatable)",
    )
    scouting = group.add_mutually_exclusive_group()
    scouting.add_argument(
        "--no-multicast-scouting",
        dest="multicast_scouting",
        action="store_false",
        help="disable multicast scouting (the default, but for a --config file's own setting)",
    )
    scouting.add_argument(
        "--multicast-scouting",
        dest="multicast_scouting",
        action="store_true",
        help="enable multicast scouting",
    )
    parser.set_defaults(multicast_scouting=None)
    group.add_argument(
        "--lease",
        type=positive_float,
        default=None,
        metavar="SECONDS",
        help=f"transport lease: a silent peer is dropped after this long (default {DEFAULT_LEASE_S}, "
        "or a --config file's own)",
    )


def positive_float(text: str) -> float:
    """An argparse type: a finite number above 0 (durations, rates), else a usage error naming it."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number above 0, got {text}")
    return value


def counting_from(low: int, high: int | None = None):
    """An argparse type: an integer of at least ``low`` (and at most ``high``), else a usage error
    naming it."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be at most {high}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}" if high is None else f"integer in {low}..{high}"
    return parse


def parse_override(text: str) -> tuple[str, str]:
    """Split one ``KEY:VALUE`` override at its first colon (values such as endpoints contain colons).

    Raises:
        ValueError: if there is no colon or the key is empty.
    """
    key, sep, value = text.partition(":")
    if not sep or not key:
        raise ValueError(f"expected KEY:VALUE (VALUE in JSON5), got {text!r}")
    return key, value


SWARM_SETTINGS: Mapping[str, Any] = {
    "transport/shared_memory/enabled": False,
    "transport/link/tx/batch_size": 16384,
    "transport/link/rx/buffer_size": 16384,
}
"""Zenoh settings a swarm session changes from Zenoh's defaults when no configuration file is given (a
file is taken as it is, Zenoh's defaults filling what it leaves out; ``--cfg`` wins either way). The
protocol's messages are a few hundred bytes: far below the 3 KB from which Zenoh would carry a message in
shared memory, and a tick's burst on one link (a robot's state; through a router, the poses of 100
robots) fits a 16 KB batch. Each peer link otherwise gets shared-memory support and 64 KB buffers: at 41
robots (41 links each) these settings take about 4 MB off each process's resident memory, with no change
in ticks per second measured at 21, 41 and 100 robots."""


def zenoh_config(
    mode: str | None = "peer",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    overrides: Iterable[str | tuple[str, str]] = (),
    multicast: bool | None = None,
    lease_s: float | None = None,
) -> zenoh.Config:
    """Build a Zenoh configuration.

    Applied in this order, later winning: the file (or Zenoh's defaults and ``SWARM_SETTINGS``), ``mode``,
    endpoints, multicast, lease, then ``overrides``. A file is taken as it is (Zenoh's defaults filling
    what it leaves out, such as multicast scouting on and a 10 s lease); only the arguments given change
    it.

    Args:
        mode: ``"peer"``, ``"client"`` or ``"router"``; None keeps the file's (Zenoh's default: peer).
        connect: endpoints to connect to, e.g. ``tcp/127.0.0.1:7447``.
        listen: endpoints to listen on; when empty and the file sets none, ``tcp/127.0.0.1:0``.
        config_file: a Zenoh JSON5 configuration file.
        overrides: ``"KEY:VALUE"`` strings or ``(key, json5_value)`` pairs.
        multicast: enable multicast scouting; None: the file's, else off.
        lease_s: transport lease in seconds (``transport/link/tx/lease``); None: the file's, else
            ``DEFAULT_LEASE_S``.

    Raises:
        ValueError: unknown mode, non-positive lease, a malformed override, an unreadable file, an
            unknown key or an invalid value (``zenoh_reason`` of Zenoh's own message).
    """
    import zenoh

    if mode is not None and mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if lease_s is not None and not lease_s > 0:
        raise ValueError(f"lease must be positive, got {lease_s} s")
    if config_file is not None:
        try:
            config = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as error:
            raise ValueError(f"config file {config_file}: {zenoh_reason(error)}") from None
    else:
        config = zenoh.Config()
        for key, value in SWARM_SETTINGS.items():
            config.insert_json5(key, json.dumps(value))
    if mode is not None:
        config.insert_json5("mode", json.dumps(mode))
    for endpoint in connect:
        check_endpoint(endpoint, connecting=True)
    for endpoint in listen:
        check_endpoint(endpoint, connecting=False)
    if connect:
        _insert(config, "connect/endpoints", json.dumps(list(connect)), "connect endpoint")
    if listen:
        _insert(config, "listen/endpoints", json.dumps(list(listen)), "listen endpoint")
    elif config.get_json("listen/endpoints") == zenoh.Config().get_json("listen/endpoints"):
        # Zenoh's own default listens on every interface ([::]); a local swarm must not.
        config.insert_json5("listen/endpoints", json.dumps([LOOPBACK_LISTEN]))
    if multicast is not None or config_file is None:
        config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if lease_s is not None or config_file is None:
        lease_ms = round((DEFAULT_LEASE_S if lease_s is None else lease_s) * 1000)
        config.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    for override in overrides:
        key, value = parse_override(override) if isinstance(override, str) else override
        _insert(config, key, value, f"override {key}:{value}")
    return config


_PORTED = re.compile(r"[^/]+/(?P<host>.+):(?P<port>\d+)(?:[?#].*)?")
"""An endpoint with a port: ``proto/HOST:PORT``, maybe followed by ``?metadata`` or ``#config``."""


def session_endpoints(config: zenoh.Config, which: str) -> list[str]:
    """The ``"listen"`` or ``"connect"`` endpoints a session of ``config`` uses in its own mode (the
    plain list, or its mode's entry of Zenoh's per-mode form ``{"peer": [...], "client": [...]}``)."""
    endpoints = json.loads(config.get_json(f"{which}/endpoints"))
    if isinstance(endpoints, dict):
        endpoints = endpoints.get(json.loads(config.get_json("mode")), [])
    return list(endpoints)


def endpoint_port(endpoint: str) -> int | None:
    """The port of an endpoint of the form ``proto/HOST:PORT[?metadata][#config]``, None if it has none."""
    match = _PORTED.fullmatch(endpoint)
    return None if match is None else int(match["port"])


ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock", "shm")
"""Every link protocol of Zenoh's releases (which ones a build has depends on its features)."""


def check_endpoint(endpoint: str, connecting: bool) -> None:
    """Refuse what Zenoh takes without a word and then never connects to (a peer keeps trying,
    silently; a client for its whole wait): a protocol no Zenoh has (``tpc/...``), or an IP endpoint
    (tcp, udp, tls, quic) without a port or with one out of range; ``connecting``: port 0 (a free
    port, for listening) cannot be connected to. The rest of other protocols' endpoints is left to Zenoh.

    Raises:
        ValueError: saying what is wrong with ``endpoint``.
    """
    protocol, slash, _ = endpoint.partition("/")
    what = "connect" if connecting else "listen"
    if slash and protocol not in ZENOH_PROTOCOLS:  # without one, Zenoh's own message says the form
        raise ValueError(
            f"{what} endpoint {endpoint}: {protocol!r} is not a Zenoh protocol ({', '.join(ZENOH_PROTOCOLS)})"
        )
    if protocol not in ("tcp", "udp", "tls", "quic"):
        return
    port = endpoint_port(endpoint)
    if port is None:
        raise ValueError(f"{what} endpoint {endpoint}: expected {protocol}/HOST:PORT")
    if not (1 if connecting else 0) <= port <= 65535:
        raise ValueError(f"{what} endpoint {endpoint}: port {port} is not one to {what} to")


def _insert(config: zenoh.Config, key: str, value: str, what: str) -> None:
    """``config.insert_json5(key, value)``; a refusal becomes a ValueError about ``what``."""
    import zenoh

    try:
        config.insert_json5(key, value)
    except zenoh.ZError as error:
        raise ValueError(f"{what}: {zenoh_reason(error)}") from None


def zenoh_reason(error: Exception) -> str:
    """Zenoh's message for ``error`` in one line: without its Rust source location and its parsers'
    debug wrapping (``Str(...)``, ``Json5Err(Message { msg: ... })``), with a hint where JSON5 wanted a
    quoted string."""
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", str(error))
    if message := re.search(
        r'msg: "((?:[^"\\]|\\.)*)"(?:, location: Some\(Location \{ line: (\d+), column: (\d+))?', text
    ):
        text = message.group(1).replace('\\"', '"').replace("\\n", "\n")
        if message.group(2):
            text += f" (line {message.group(2)}, column {message.group(3)})"
    elif quoted := re.fullmatch(r'Str\("(.*)"\)', text):
        text = quoted.group(1)
    if expected := re.search(r"= (expected [^\n(]*)", text):
        where = re.search(r"--> (\d+):(\d+)", text)
        at = f" at line {where.group(1)}, column {where.group(2)}" if where else ""
        if "expected array, boolean, null, number, object, or string" in text:
            return f'not a JSON5 value{at} (strings need quotes, e.g. "peer")'
        return f"not valid JSON5{at}: {expected.group(1).strip()}"
    return " ".join(text.split())


class ZenohSetupError(Exception):
    """A Zenoh configuration or session that cannot be made as asked (a malformed endpoint or override, an
    unreadable file, a port already taken), said in one line."""


def zenoh_setup_error(error: Exception, what: str) -> ZenohSetupError:
    """``error`` (Zenoh's, or a ValueError of ours) as a ``ZenohSetupError`` about ``what``, in one line
    (``zenoh_reason``)."""
    return ZenohSetupError(f"{what}: {zenoh_reason(error)}")


def zenoh_config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The configuration described by the flags of ``add_zenoh_arguments``.

    Raises:
        ZenohSetupError: a flag or file that cannot be used.
    """
    import zenoh

    try:
        return zenoh_config(
            mode=args.mode,
            connect=args.connect,
            listen=args.listen,
            config_file=args.config,
            overrides=args.cfg,
            multicast=args.multicast_scouting,
            lease_s=args.lease,
        )
    except (ValueError, zenoh.ZError) as error:
        raise zenoh_setup_error(error, "Zenoh configuration") from None


@dataclass(frozen=True)
class StreamQoS:
    """How one stream is published.

    Attributes:
        congestion: ``"block"`` (wait for the queue; never lose) or ``"drop"`` (discard when full).
        priority: a Zenoh priority name in lower case: ``"interactive_high"``, ``"data"``,
            ``"data_low"``, ...
        express: send at once instead of batching.
        reliable: ask for reliable links (``False``: best effort is acceptable).
    """

    congestion: str
    priority: str
    express: bool
    reliable: bool


STREAMS = ("state", "pose", "command", "tick", "control", "telemetry", "scenario")
"""Every stream name ``Transport.put`` accepts. ``scenario`` is the QoS of queries and their replies."""

_BARRIER = StreamQoS("block", "data", express=False, reliable=True)
_LATEST = StreamQoS("drop", "data", express=True, reliable=False)
_CONTROL = StreamQoS("block", "interactive_high", express=False, reliable=True)

QOS: Mapping[str, Mapping[str, StreamQoS]] = {
    # A message lost in lockstep costs a whole deadline, so nothing may be dropped.
    "lockstep": {
        "state": _BARRIER,
        "pose": _BARRIER,
        "command": _BARRIER,
        "tick": _BARRIER,
        "control": _CONTROL,
        "telemetry": StreamQoS("block", "data_low", express=False, reliable=True),
        "scenario": _CONTROL,
    },
    # Free-running: fresher data replaces older, so a dropped sample is only a stale one.
    "realtime": {
        "state": _LATEST,
        "pose": _LATEST,
        "command": _LATEST,
        "tick": _LATEST,
        "control": _CONTROL,
        "telemetry": StreamQoS("drop", "data_low", express=False, reliable=False),
        "scenario": _CONTROL,
    },
}
"""Stream QoS by mode, then by stream; control and configuration ride a higher priority, always BLOCK."""


QOS_MODES = tuple(QOS)


def check_qos_mode(mode: str) -> str:
    """Return ``mode`` if it is one of ``QOS_MODES``.

    Raises:
        ValueError: otherwise.
    """
    if mode not in QOS:
        raise ValueError(f"QoS mode must be one of {', '.join(QOS_MODES)}, got {mode!r}")
    return mode


def stream_qos(mode: str, stream: str) -> StreamQoS:
    """The QoS of ``stream`` in ``mode``.

    Raises:
        ValueError: unknown mode or stream.
    """
    check_qos_mode(mode)
    if stream not in QOS[mode]:
        raise ValueError(f"unknown stream {stream!r}; streams are {', '.join(STREAMS)}")
    return QOS[mode][stream]


class UsualTick:
    """How long a tick usually takes, s: a running mean that only ticks needing no retry teach (a lossy
    stretch must not lengthen the delay retries are timed by). World and robots time their retries by it.
    """

    def __init__(self) -> None:
        self.period = 0.0

    def learn(self, seconds: float) -> None:
        """Fold in one clean tick's length, s."""
        self.period = 0.8 * self.period + 0.2 * seconds if self.period else seconds

    def retry_delay(self, floor_s: float, stalled: int = 0) -> float:
        """``retry_delay`` of this usual tick."""
        return retry_delay(floor_s, self.period, stalled)


def retry_delay(floor_s: float, usual_s: float, stalled: int = 0) -> float:
    """Delay before a retry, seconds: twice the usual tick ``usual_s``, never below ``floor_s``, doubled
    for each of the ``stalled`` retries in a row that recovered nothing, up to 10 ``floor_s``.

    A retry that recovers something shows that messages are being lost, not merely late: the next one
    comes as soon as the first (``stalled`` back to 0), so a lossy tick costs a few short delays. Retries
    that bring nothing (a slow swarm, a peer that has not sent yet) back off, so a merely slow swarm is not
    flooded; the cap keeps a lost message cheap even then."""
    return min(max(floor_s, 2.0 * usual_s) * 2.0**stalled, 10.0 * floor_s)
