"""Kernel network faults: the capability probe and its reasons, the commands and the nftables script,
and, where the machine allows it, a namespace whose drop rule really drops and leaves nothing behind."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys

import pytest
from netutil import expect_line

from nsb_swarm.deploy.netfaults import (
    RESOLUTION,
    TABLE,
    Capabilities,
    KernelFaultUnavailable,
    NamespacePlan,
    NetNamespace,
    drop_counts,
    drop_ruleset,
    probe,
    setup_commands,
    teardown_commands,
    used_blocks,
)

# --- pure parts --------------------------------------------------------------------------------------


def test_plan_names_fit_interface_limits_and_addresses_share_a_30():
    plan = NamespacePlan.make("abcdef", 16383)
    assert plan == NamespacePlan("nsb-abcdef", "nsbabcdefh", "nsbabcdefn", "10.213.255.253", "10.213.255.254")
    assert max(len(plan.host_if), len(plan.ns_if)) <= 15
    assert NamespacePlan.make("x", 0).host_addr == "10.213.0.1"
    with pytest.raises(ValueError, match="outside"):
        NamespacePlan.make("x", 16384)


def test_setup_and_teardown_commands():
    plan = NamespacePlan.make("t1", 5)
    commands = setup_commands(plan)
    assert commands[0] == ["ip", "netns", "add", "nsb-t1"]
    assert ["ip", "-n", "nsb-t1", "link", "set", "lo", "up"] in commands
    assert ["ip", "addr", "add", "10.213.0.21/30", "dev", "nsbt1h"] in commands
    assert ["ip", "-n", "nsb-t1", "addr", "add", "10.213.0.22/30", "dev", "nsbt1n"] in commands
    assert teardown_commands(plan) == [["ip", "link", "del", "nsbt1h"], ["ip", "netns", "del", "nsb-t1"]]


def test_drop_ruleset_replaces_the_table_and_matches_both_port_directions():
    script = drop_ruleset([7448, 7447, 7447], 0.25)
    assert script.startswith(f"table inet {TABLE}\ndelete table inet {TABLE}\n")
    assert "type filter hook input priority filter; policy accept;" in script
    assert f"tcp dport {{ 7447, 7448 }} counter numgen random mod {RESOLUTION} < 2500 counter drop" in script
    assert f"tcp sport {{ 7447, 7448 }} counter numgen random mod {RESOLUTION} < 2500 counter drop" in script
    assert "tcp dport { 1 } counter counter drop" in drop_ruleset([1], 1.0)


@pytest.mark.parametrize(
    "ports, p", [([], 0.1), ([0], 0.1), ([70000], 0.1), ([True], 0.1), ([80], 1.1), ([80], -0.1)]
)
def test_drop_ruleset_refuses_bad_ports_and_probabilities(ports, p):
    with pytest.raises(ValueError):
        drop_ruleset(ports, p)


def test_drop_counts_reads_the_two_counters_of_each_rule():
    def rule(seen, dropped):
        return {
            "rule": {
                "expr": [
                    {"match": {}},
                    {"counter": {"packets": seen, "bytes": 0}},
                    {"counter": {"packets": dropped, "bytes": 0}},
                    {"drop": None},
                ]
            }
        }

    listing = {"nftables": [{"metainfo": {}}, {"table": {}}, {"chain": {}}, rule(10, 3), rule(5, 1)]}
    assert drop_counts(json.dumps(listing)) == (15, 4)


def test_used_blocks_reads_ip_addr_output():
    out = (
        "1: lo    inet 127.0.0.1/8 scope host lo\n"
        "7: nsb1h    inet 10.213.0.21/30 scope global nsb1h\n"
        "9: nsb2h    inet 10.213.1.2/30 scope global nsb2h\n"
    )
    assert used_blocks(out) == {5, 64}


# --- the probe and its reasons ---------------------------------------------------------------------


def found(*missing: str):
    return lambda tool: None if tool in missing else f"/usr/sbin/{tool}"


def refuse_to_run(argv, stdin=None):
    raise AssertionError(f"nothing should run, got {argv}")


class FakeShell:
    """Answers commands as a machine whose ``ip netns add`` fails or whose tc lacks netem would."""

    def __init__(self, netns_error: str = "", netem_error: str = "") -> None:
        self.netns_error, self.netem_error = netns_error, netem_error
        self.ran: list[list[str]] = []

    def __call__(self, argv, stdin=None):
        self.ran.append(list(argv))
        error = self.netns_error if argv[:3] == ["ip", "netns", "add"] else ""
        error = error or (self.netem_error if "netem" in argv else "")
        return subprocess.CompletedProcess(argv, 1 if error else 0, "", error)


def test_a_user_without_root_is_told_exactly_why():
    caps = probe(which=found(), geteuid=lambda: 1000, run=refuse_to_run)
    assert not caps.drop_available and not caps.root
    assert caps.reason == "not root (effective uid 1000): namespaces and nftables need CAP_NET_ADMIN"
    assert caps.reasons["netns"] == f"cannot be tried: {caps.reason}"


def test_a_missing_tool_is_named_with_its_package():
    shell = FakeShell()
    caps = probe(which=found("nft"), geteuid=lambda: 0, run=shell)
    assert (caps.root, caps.ip, caps.netns, caps.nft, caps.netem) == (True, True, True, False, True)
    assert caps.reason == "`nft` not found on PATH (apt-get install nftables)"
    assert shell.ran[-1][:3] == ["ip", "netns", "del"], "the probe namespace must be removed"


def test_a_kernel_without_netem_or_namespaces_is_reported():
    caps = probe(
        which=found(), geteuid=lambda: 0, run=FakeShell(netem_error="Error: Specified qdisc kind is unknown.")
    )
    assert caps.drop_available and not caps.netem and caps.reason == ""
    assert caps.reasons["netem"].endswith("failed: Error: Specified qdisc kind is unknown.")
    assert "netem: no (`ip netns exec" in caps.report()
    no_ns = probe(which=found(), geteuid=lambda: 0, run=FakeShell(netns_error="mount --make-shared failed"))
    assert no_ns.reason.startswith("`ip netns add nsb-probe-") and no_ns.reason.endswith(
        "failed: mount --make-shared failed"
    )


def test_an_unavailable_fault_raises_its_exact_reason_and_creates_nothing():
    caps = Capabilities(
        root=True, ip=True, netns=True, nft=False, netem=False, reasons={"nft": "no nft", "netem": "no"}
    )
    with pytest.raises(KernelFaultUnavailable) as caught, NetNamespace(caps, run=refuse_to_run):
        pass
    assert caught.value.reason == "no nft"


def test_the_probe_on_this_machine_is_consistent():
    caps = probe()
    assert caps.drop_available == (caps.reason == "")
    assert set(caps.reasons) == {
        name for name in ("root", "ip", "netns", "nft", "netem") if not getattr(caps, name)
    }
    assert len(caps.report().splitlines()) == 5


# --- the real thing ----------------------------------------------------------------------------------

SERVER = r"""
import socket, sys, threading

def serve(listener):
    while True:
        conn, _ = listener.accept()
        with conn:
            total = 0
            while chunk := conn.recv(1 << 16):
                total += len(chunk)
            conn.sendall(str(total).encode())

for port in sys.argv[1:]:
    listener = socket.create_server(("0.0.0.0", int(port)), reuse_port=True)
    threading.Thread(target=serve, args=(listener,), daemon=True).start()
print("ready", flush=True)
sys.stdin.read()
"""


@contextlib.contextmanager
def servers(ns: NetNamespace, ports: list[int]):
    proc = subprocess.Popen(
        ns.command([sys.executable, "-u", "-c", SERVER, *map(str, ports)]),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        expect_line(proc, "ready", timeout=10)
        yield
    finally:
        proc.kill()
        proc.wait(timeout=10)
        for pipe in (proc.stdin, proc.stdout, proc.stderr):
            pipe.close()


def transfer(address: str, port: int, size: int, timeout: float) -> int:
    """Send ``size`` bytes and return how many the server says it received."""
    with socket.create_connection((address, port), timeout=timeout) as conn:
        conn.sendall(bytes(size))
        conn.shutdown(socket.SHUT_WR)
        return int(conn.recv(64))


def names_left(plan: NamespacePlan) -> list[str]:
    namespaces = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    return [name for name in (plan.name, plan.host_if) if name in namespaces or f" {name}@" in links]


def test_a_drop_rule_drops_on_its_ports_only_and_teardown_leaves_nothing():
    caps = probe()
    if not caps.drop_available:
        with pytest.raises(KernelFaultUnavailable) as caught:
            NetNamespace(caps).__enter__()
        assert caught.value.reason == caps.reason
        return
    lossy, clean = 7611, 7612
    with NetNamespace(caps) as ns:
        plan = ns.plan
        with servers(ns, [lossy, clean]):
            assert transfer(ns.ns_addr, lossy, 100_000, timeout=5) == 100_000
            ns.drop_tcp([lossy], 1.0)
            with pytest.raises(OSError):
                transfer(ns.ns_addr, lossy, 1000, timeout=0.5)
            assert transfer(ns.ns_addr, clean, 1000, timeout=5) == 1000
            seen, dropped = ns.drop_counts()
            assert seen == dropped >= 1
            ns.drop_tcp([lossy], 0.25)
            assert transfer(ns.ns_addr, lossy, 1_000_000, timeout=30) == 1_000_000
            seen, dropped = ns.drop_counts()
            assert seen >= 10 and abs(dropped - 0.25 * seen) <= 4 * (0.25 * 0.75 * seen) ** 0.5 + 1
            ns.clear_drops()
            assert transfer(ns.ns_addr, lossy, 1000, timeout=5) == 1000
    assert names_left(plan) == []


def test_teardown_happens_when_the_block_fails():
    caps = probe()
    if not caps.drop_available:
        with pytest.raises(KernelFaultUnavailable) as caught:
            NetNamespace(caps).__enter__()
        assert caught.value.reason == caps.reason
        return
    with pytest.raises(ZeroDivisionError), NetNamespace(caps) as ns:
        plan = ns.plan
        ns.drop_tcp([7613], 0.5)
        1 / 0  # noqa: B018 - the failure the teardown must survive
    assert names_left(plan) == []
