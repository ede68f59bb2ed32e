"""Kernel network faults, for users with root: a private network namespace joined to the host by a veth
pair, and an nftables rule on its input hook that drops a share of the packets of given TCP ports.

Processes started inside the namespace (``NetNamespace.command``) reach the host through the veth pair;
every TCP packet that enters the namespace from or to one of the ports is dropped with probability p, and
TCP retransmits as it would on a lossy link. The kernel's netem queueing discipline (delay, duplication,
reordering) is missing from some kernels: ``probe`` reports whether it is there, and those faults live
in the project's own fault layer (``protocol.faults``) instead.

Nothing here runs silently without its fault: whatever cannot be applied raises
``KernelFaultUnavailable`` with the exact reason. ``NetNamespace`` is a context manager that removes
the namespace, the veth pair and the rules on every path out. It needs the ``ip`` (iproute2) and ``nft``
(nftables) commands.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType

from nsb_swarm.protocol.faults import check_real

TABLE = "nsb_faults"
"""The nftables table (family inet) that holds the drop rules inside a namespace."""

RESOLUTION = 10_000
"""Drop probabilities are applied in steps of 1 / RESOLUTION (``numgen random mod RESOLUTION``)."""

SUBNET = "10.213"
"""The first two octets of the /30 networks given to veth pairs."""

_names = itertools.count()


class KernelFaultUnavailable(RuntimeError):  # noqa: N818 - the name experiments and docs use
    """A kernel fault that cannot be applied on this machine.

    Attributes:
        reason: exactly why, in words (what is missing and how to get it).
    """

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


# ---------------------------------------------------------------------------------------------------------
# Pure core: what to run.


@dataclass(frozen=True)
class NamespacePlan:
    """The names and addresses of one namespace and its veth pair.

    Attributes:
        name: the namespace's name (``ip netns``).
        host_if: the veth end left on the host.
        ns_if: the veth end moved into the namespace.
        host_addr: the host end's IPv4 address (the namespace reaches the host there).
        ns_addr: the namespace end's IPv4 address (the host reaches the namespace there).
    """

    name: str
    host_if: str
    ns_if: str
    host_addr: str
    ns_addr: str

    @classmethod
    def make(cls, tag: str, block: int) -> NamespacePlan:
        """The plan for ``tag`` (<= 10 characters, unique on the machine) on /30 network ``block``
        (0 <= block < 16384) of ``SUBNET``."""
        if not 0 <= block < 16384:
            raise ValueError(f"block {block} outside 0..16383")
        base = block * 4
        prefix = f"{SUBNET}.{base // 256}"
        return cls(
            f"nsb-{tag}",
            f"nsb{tag}h",
            f"nsb{tag}n",
            f"{prefix}.{base % 256 + 1}",
            f"{prefix}.{base % 256 + 2}",
        )


def setup_commands(plan: NamespacePlan) -> list[list[str]]:
    """The ``ip`` commands that create the namespace, its loopback and the addressed veth pair."""
    return [
        ["ip", "netns", "add", plan.name],
        ["ip", "-n", plan.name, "link", "set", "lo", "up"],
        ["ip", "link", "add", plan.host_if, "type", "veth", "peer", "name", plan.ns_if, "netns", plan.name],
        ["ip", "addr", "add", f"{plan.host_addr}/30", "dev", plan.host_if],
        ["ip", "link", "set", plan.host_if, "up"],
        ["ip", "-n", plan.name, "addr", "add", f"{plan.ns_addr}/30", "dev", plan.ns_if],
        ["ip", "-n", plan.name, "link", "set", plan.ns_if, "up"],
    ]


def teardown_commands(plan: NamespacePlan) -> list[list[str]]:
    """The commands that remove the veth pair and the namespace (with its rules); each may find nothing."""
    return [["ip", "link", "del", plan.host_if], ["ip", "netns", "del", plan.name]]


def drop_ruleset(ports: Sequence[int], p: float) -> str:
    """The nftables script that (re)defines ``TABLE`` with one input chain dropping packets to or from
    ``ports`` with probability ``p``.

    Each rule counts the packets it matches, then the ones it drops. The script first declares and deletes
    the table, so applying it replaces any earlier drop rule atomically.

    Raises:
        ValueError: no ports, a port outside 1..65535, or ``p`` outside [0, 1].
    """
    threshold = round(check_real("p", p, 0.0, 1.0) * RESOLUTION)
    if not ports or any(
        isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536 for port in ports
    ):
        raise ValueError(f"ports must be a non-empty list of TCP ports 1..65535, got {list(ports)!r}")
    group = "{ " + ", ".join(str(port) for port in sorted(set(ports))) + " }"
    # numgen yields 0..RESOLUTION-1 and nft refuses a bound beyond that: certain loss needs no draw.
    chance = "" if threshold == RESOLUTION else f"numgen random mod {RESOLUTION} < {threshold} "
    drop = f"counter {chance}counter drop"
    return (
        f"table inet {TABLE}\n"
        f"delete table inet {TABLE}\n"
        f"table inet {TABLE} {{\n"
        "  chain input {\n"
        "    type filter hook input priority filter; policy accept;\n"
        f"    tcp dport {group} {drop}\n"
        f"    tcp sport {group} {drop}\n"
        "  }\n"
        "}\n"
    )


def drop_counts(listing: str) -> tuple[int, int]:
    """(packets matched, packets dropped) from ``nft -j list table inet TABLE`` output."""
    seen = dropped = 0
    for item in json.loads(listing)["nftables"]:
        counters = [e["counter"]["packets"] for e in item.get("rule", {}).get("expr", []) if "counter" in e]
        if len(counters) == 2:
            seen += counters[0]
            dropped += counters[1]
    return seen, dropped


def used_blocks(addresses: str) -> set[int]:
    """The ``SUBNET`` /30 blocks that hold an address in ``ip -o -4 addr show`` output."""
    blocks = set()
    for line in addresses.splitlines():
        for word in line.split():
            if word.startswith(f"{SUBNET}.") and "/" in word:
                third, fourth = (int(part) for part in word.split("/")[0].split(".")[2:4])
                blocks.add((third * 256 + fourth) // 4)
    return blocks


# ---------------------------------------------------------------------------------------------------------
# What this machine can do.

_NEEDS = ("root", "ip", "netns", "nft")


@dataclass(frozen=True)
class Capabilities:
    """What the kernel and the installed tools allow, with the reason for each thing missing.

    Attributes:
        root: running with effective uid 0.
        ip: the ``ip`` command (iproute2) is installed.
        netns: a network namespace could be created.
        nft: the ``nft`` command is installed and could make a table inside a namespace.
        netem: the netem queueing discipline could be added (``tc qdisc add ... netem``).
        reasons: feature name -> why it is missing (only for the missing ones).
    """

    root: bool
    ip: bool
    netns: bool
    nft: bool
    netem: bool
    reasons: Mapping[str, str] = field(default_factory=dict)

    @property
    def drop_available(self) -> bool:
        """Whether ``NetNamespace`` with ``drop_tcp`` can work here."""
        return all(getattr(self, need) for need in _NEEDS)

    @property
    def reason(self) -> str:
        """Why the drop fault cannot work, from the first thing missing; empty when it can."""
        return next((self.reasons[need] for need in _NEEDS if not getattr(self, need)), "")

    def require_drop(self) -> None:
        """Raise ``KernelFaultUnavailable`` with ``reason`` unless the drop fault can work here."""
        if not self.drop_available:
            raise KernelFaultUnavailable(self.reason)

    def report(self) -> str:
        """One line per feature: ``name: yes`` or ``name: no (reason)``."""
        names = (*_NEEDS, "netem")
        return "\n".join(
            f"{name}: yes" if getattr(self, name) else f"{name}: no ({self.reasons[name]})" for name in names
        )


Runner = Callable[..., subprocess.CompletedProcess]


def _run(argv: Sequence[str], stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(list(argv), input=stdin, capture_output=True, text=True, timeout=30, check=False)


def _failure(argv: Sequence[str], done: subprocess.CompletedProcess) -> str:
    said = (done.stderr or done.stdout).strip() or f"exit code {done.returncode}"
    return f"`{' '.join(argv)}` failed: {said}"


def probe(
    which: Callable[[str], str | None] = shutil.which,
    geteuid: Callable[[], int] = os.geteuid,
    run: Runner = _run,
) -> Capabilities:
    """Find out what this machine allows, by trying it in a throw-away namespace.

    Args:
        which: finds a command on PATH (injectable for tests).
        geteuid: the effective user id (injectable for tests).
        run: runs one command, ``run(argv, stdin=None) -> CompletedProcess`` (injectable for tests).
    """
    reasons: dict[str, str] = {}
    euid = geteuid()
    if euid != 0:
        reasons["root"] = f"not root (effective uid {euid}): namespaces and nftables need CAP_NET_ADMIN"
    for tool, package in (("ip", "iproute2"), ("nft", "nftables"), ("tc", "iproute2")):
        if which(tool) is None:
            reasons[tool] = f"`{tool}` not found on PATH (apt-get install {package})"
    if "root" in reasons or "ip" in reasons:
        blocked = reasons.get("root") or reasons["ip"]
        for feature in ("netns", "nft", "netem"):
            reasons.setdefault(feature, f"cannot be tried: {blocked}")
    else:
        reasons.update(_try_in_namespace(f"nsb-probe-{os.getpid()}-{next(_names)}", reasons, run))
    return Capabilities(
        root="root" not in reasons,
        ip="ip" not in reasons,
        netns="netns" not in reasons,
        nft="nft" not in reasons,
        netem="netem" not in reasons,
        reasons={name: reasons[name] for name in (*_NEEDS, "netem") if name in reasons},
    )


def _try_in_namespace(name: str, known: Mapping[str, str], run: Runner) -> dict[str, str]:
    """Reasons for netns, nft and netem, found by trying them inside a namespace created for the purpose."""
    create = ["ip", "netns", "add", name]
    done = run(create)
    if done.returncode != 0:
        reason = _failure(create, done)
        return {"netns": reason, "nft": f"cannot be tried: {reason}", "netem": f"cannot be tried: {reason}"}
    reasons = {}
    try:
        tries = {
            "nft": ["ip", "netns", "exec", name, "nft", "add", "table", "inet", "nsb_probe"],
            "netem": [
                "ip",
                "netns",
                "exec",
                name,
                "tc",
                "qdisc",
                "add",
                "dev",
                "lo",
                "root",
                "netem",
                "delay",
                "1ms",
            ],
        }
        for feature, argv in tries.items():
            tool = argv[4]
            if tool in known:
                reasons[feature] = known[tool]
                continue
            done = run(argv)
            if done.returncode != 0:
                reasons[feature] = _failure(argv, done)
    finally:
        run(["ip", "netns", "del", name])
    return reasons


# ---------------------------------------------------------------------------------------------------------
# The namespace.


class NetNamespace:
    """A network namespace with loopback and a veth pair to the host; drop rules on its input hook.

    Use it as a context manager: entering creates everything (or raises ``KernelFaultUnavailable``),
    leaving removes everything, whatever happened inside. End the processes started in it first: a
    namespace lives on as long as a process is inside it.

    Attributes:
        plan: the names and addresses in use (set once entered).
    """

    def __init__(self, capabilities: Capabilities | None = None, run: Runner = _run) -> None:
        """Prepare a namespace.

        Args:
            capabilities: what the machine allows (default: ``probe()`` when entering).
            run: runs one command, as for ``probe``.
        """
        self._capabilities = capabilities
        self._run = run
        self.plan: NamespacePlan | None = None

    def __enter__(self) -> NetNamespace:
        (self._capabilities or probe(run=self._run)).require_drop()
        self.plan = NamespacePlan.make(
            f"{os.getpid() % 0x100000:x}{next(_names) % 0x10:x}", self._free_block()
        )
        try:
            for argv in setup_commands(self.plan):
                self._check(argv)
        except BaseException:
            self._teardown()
            raise
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._teardown()

    @property
    def host_addr(self) -> str:
        """The host's address on the veth pair, as seen from inside the namespace."""
        return self._entered().host_addr

    @property
    def ns_addr(self) -> str:
        """The namespace's address on the veth pair, as seen from the host."""
        return self._entered().ns_addr

    def command(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside the namespace (``ip netns exec``)."""
        return ["ip", "netns", "exec", self._entered().name, *argv]

    def drop_tcp(self, ports: Sequence[int], p: float) -> None:
        """Drop TCP packets entering the namespace to or from ``ports`` with probability ``p``, replacing
        any earlier drop rule.

        Raises:
            ValueError: bad ports or probability.
            KernelFaultUnavailable: nft refused the rule (the reason quotes it).
        """
        self._check(self.command(["nft", "-f", "-"]), stdin=drop_ruleset(ports, p))

    def clear_drops(self) -> None:
        """Remove the drop rule (nothing happens if there is none)."""
        script = f"table inet {TABLE}\ndelete table inet {TABLE}\n"
        self._check(self.command(["nft", "-f", "-"]), stdin=script)

    def drop_counts(self) -> tuple[int, int]:
        """(packets matched, packets dropped) by the current drop rule since it was installed."""
        argv = self.command(["nft", "-j", "list", "table", "inet", TABLE])
        done = self._run(argv)
        if done.returncode != 0:
            raise KernelFaultUnavailable(_failure(argv, done))
        return drop_counts(done.stdout)

    def _entered(self) -> NamespacePlan:
        if self.plan is None:
            raise RuntimeError("the namespace exists only inside its `with` block")
        return self.plan

    def _check(self, argv: Sequence[str], stdin: str | None = None) -> None:
        done = self._run(argv, stdin=stdin)
        if done.returncode != 0:
            raise KernelFaultUnavailable(_failure(argv, done))

    def _free_block(self) -> int:
        done = self._run(["ip", "-o", "-4", "addr", "show"])
        used = used_blocks(done.stdout)
        start = (os.getpid() * 61 + next(_names)) % 16384
        block = next((b % 16384 for b in range(start, start + 16384) if b % 16384 not in used), None)
        if block is None:
            raise KernelFaultUnavailable(f"every /30 network of {SUBNET}.0.0/16 is in use")
        return block

    def _teardown(self) -> None:
        """Remove what exists; raise if the namespace is still there afterwards."""
        if self.plan is None:
            return
        plan, self.plan = self.plan, None
        for argv in teardown_commands(plan):
            self._run(argv)
        listing = self._run(["ip", "netns", "list"]).stdout.split()
        if plan.name in listing:
            raise RuntimeError(f"network namespace {plan.name} could not be removed")
