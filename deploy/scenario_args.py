"""The scenario flags every command that runs a scenario shares: ``SCENARIO.toml | --case X``, ``--seed``,
``--allow-unstable-dt``."""

from __future__ import annotations

import argparse

from nsb_swarm.world.scenario import CASES, DEFAULT_CASE, Scenario, load_case, load_scenario


def add_scenario_arguments(parser: argparse.ArgumentParser, required: bool = True) -> None:
    """Add the scenario source (a file or a packaged case), ``--seed`` and ``--allow-unstable-dt``."""
    source = parser.add_mutually_exclusive_group(required=required)
    source.add_argument(
        "scenario", nargs="?", metavar="SCENARIO.toml", help="a scenario file (schema in the README)"
    )
    source.add_argument(
        "--case", choices=CASES, help=f"a packaged Fig. 2 case instead of a file (the demo: {DEFAULT_CASE})"
    )
    parser.add_argument(
        "--seed", type=int, help="seed for the drawn robots, obstacles and goal (default: the file's)"
    )
    parser.add_argument(
        "--allow-unstable-dt",
        action="store_true",
        help="accept a step dt with |lambda| dt >= 2 for a gain of the stack (refused otherwise)",
    )


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario the flags name.

    Raises:
        ScenarioError: the file is refused (the message names the file, key, line and reason).
    """
    if args.case:
        return load_case(args.case, seed=args.seed, allow_unstable_dt=args.allow_unstable_dt)
    return load_scenario(args.scenario, seed=args.seed, allow_unstable_dt=args.allow_unstable_dt)


def scenario_argv(args: argparse.Namespace) -> list[str]:
    """The same scenario flags as a command line, to hand to a child process."""
    argv = ["--case", args.case] if args.case else [args.scenario]
    if args.seed is not None:
        argv += ["--seed", str(args.seed)]
    if args.allow_unstable_dt:
        argv.append("--allow-unstable-dt")
    return argv
