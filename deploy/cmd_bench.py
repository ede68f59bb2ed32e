"""The ``bench`` command group: ``nsb-swarm bench <name>``, one sub-command per benchmark module."""

from __future__ import annotations

import importlib
from typing import Any

BENCHES: dict[str, str] = {
    "controller": "nsb_swarm.deploy.bench_controller",
    "swarm": "nsb_swarm.deploy.bench_swarm",
}
"""Benchmark name -> module. Each module defines ``HELP`` (one line), ``DESCRIPTION``,
``add_arguments(parser)`` and ``run(args) -> int``, and keeps heavy imports (zenoh, matplotlib) inside
``run``. Adding a benchmark is one entry here."""


def add_parsers(subparsers: Any) -> None:
    """Add ``bench`` and its sub-commands to the ``nsb-swarm`` command."""
    bench = subparsers.add_parser(
        "bench",
        help="measure performance (controller, ...)",
        description="Benchmarks. Each prints a table and writes its figures and the machine to JSON.",
    )
    group = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name, module_name in BENCHES.items():
        module = importlib.import_module(module_name)
        parser = group.add_parser(name, help=module.HELP, description=module.DESCRIPTION)
        module.add_arguments(parser)
        parser.set_defaults(func=module.run)
