"""The ``nsb-swarm`` command: one sub-command per module, each module adds its own parser."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import nsb_swarm.deploy as _deploy


def command_modules() -> list[str]:
    """The modules ``nsb_swarm.deploy.cmd_*``: each defines ``add_parsers(subparsers)``, and each parser it
    adds sets ``func(args) -> int``. Heavy imports (zenoh, matplotlib) belong inside ``func``."""
    return sorted(m.name for m in pkgutil.iter_modules(_deploy.__path__) if m.name.startswith("cmd_"))


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser of ``nsb-swarm`` with every sub-command."""
    parser = argparse.ArgumentParser(
        prog="nsb-swarm",
        description="Null-Space-based Behavioral swarm control: simulate, launch and test robot swarms "
        "over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in command_modules():
        importlib.import_module(f"nsb_swarm.deploy.{name}").add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code (130 for a Ctrl-C that the
    command did not handle itself: one line, not a traceback from wherever it struck)."""
    try:
        args = build_parser().parse_args(argv)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("nsb-swarm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
