"""The process shells of the nodes: open a Zenoh session, run a node until it ends or a signal comes, and
close the session on every path out.

These functions are what ``nsb-swarm agent``, ``nsb-swarm world`` and ``nsb-swarm router`` run, and what the
launcher runs in its forked children, so a launched swarm and hand-started processes behave the same.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from nsb_swarm.protocol.keys import Keys

_LOG = logging.getLogger("nsb_swarm")

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_JOIN_TIMEOUT = 3


def _on_signals(loop: asyncio.AbstractEventLoop, stop: Callable[[str], None]) -> None:
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop, sig.name)


def _open_transport(config, qos_mode: str):
    from nsb_swarm.protocol.zenoh_transport import ZenohTransport

    return ZenohTransport(config, qos_mode=qos_mode)


def run_agent(config, keys: Keys, options) -> int:
    """Run one robot until the world stops it, a signal arrives or it fails; returns the exit code."""
    from nsb_swarm.agent.node import RobotNode

    async def main() -> int:
        with _open_transport(config, options.mode) as transport:
            node = RobotNode(transport, keys, options)
            _on_signals(asyncio.get_running_loop(), node.stop)
            try:
                reason = await node.run()
            except TimeoutError as error:
                print(f"robot {options.robot_id}: {error}", file=sys.stderr)
                return EXIT_ERROR
            _LOG.info("robot %d stopped: %s", options.robot_id, reason)
            return EXIT_OK

    return asyncio.run(main())


def run_world(
    config, keys: Keys, scenario, options, out_dir: Path | None, live_port: int | None = None
) -> int:
    """Run the world until the horizon (or a signal), stop the swarm and write the run directory.

    With ``out_dir`` the world records ``out_dir/run.mcap`` as it goes (flushed about every second); with
    ``live_port`` it serves the run to Foxglove on ``ws://127.0.0.1:<live_port>``.
    """
    from nsb_swarm.world.node import JoinTimeoutError, WorldNode

    async def main() -> int:
        with contextlib.ExitStack() as stack:
            sinks = _sinks(stack, scenario, out_dir, live_port)
            transport = stack.enter_context(_open_transport(config, options.mode))
            node = WorldNode(transport, keys, scenario, options, sinks=sinks)
            _on_signals(asyncio.get_running_loop(), node.request_stop)
            try:
                result = await node.run()
            except JoinTimeoutError as error:
                print(f"world: {error}", file=sys.stderr)
                return EXIT_JOIN_TIMEOUT
        if out_dir is not None:
            write_world_result(result, out_dir)
        return EXIT_OK

    return asyncio.run(main())


def _sinks(stack: contextlib.ExitStack, scenario, out_dir: Path | None, live_port: int | None) -> list:
    """The recorder and the live view the world feeds, closed by ``stack`` on every path out."""
    sinks = []
    if out_dir is not None:
        from nsb_swarm.world.recording import RunRecorder

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        recorder = RunRecorder(Path(out_dir) / "run.mcap", scenario.to_dict(), scenario.params.stack)
        sinks.append(stack.enter_context(recorder))
    if live_port is not None:
        from nsb_swarm.world.live import LiveView

        view = LiveView(scenario.to_dict(), scenario.params.stack, port=live_port)
        print(f"world: live view on {view.url} (open it in Foxglove)", file=sys.stderr, flush=True)
        sinks.append(stack.enter_context(view))
    return sinks


def write_world_result(result, out_dir: Path) -> dict:
    """The run directory (same layout as ``simulate``) plus ``world.json`` with the network's figures."""
    from nsb_swarm.world.rundir import write_run

    metrics = write_run(result.run, out_dir)
    network = {
        "wall_s": result.wall_s,
        "join_s": result.join_s,
        "ticks": result.run.steps,
        "ticks_per_s": result.ticks_per_s,
        "deadline_misses": int(result.run.extras["deadline_miss"].sum()) if result.run.steps else 0,
        "membership": result.membership,
        "streams": result.stats,
        "robots": {str(i): counters for i, counters in sorted(result.robot_counters.items())},
        "stop_reason": result.stop_reason,
        "tick_wall_s": result.tick_wall_s,
    }
    (Path(out_dir) / "world.json").write_text(json.dumps(network, indent=2))
    return metrics


def run_router(config) -> int:
    """A Zenoh session in router mode that serves until SIGTERM or SIGINT."""
    import zenoh

    async def main() -> int:
        stop = asyncio.Event()
        _on_signals(asyncio.get_running_loop(), lambda _name: stop.set())
        with zenoh.open(config):
            await stop.wait()
        return EXIT_OK

    return asyncio.run(main())
