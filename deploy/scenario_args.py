"""The scenario flags every command that runs a scenario shares: ``SCENARIO.toml | --case X``, ``--seed``,
``--allow-unstable-dt``."""

from __future__ import annotations

import argparse
import sys

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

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
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        type=_checked_setting,
        help="override one scenario key with a TOML value, e.g. --set run.horizon=30 --set "
        "controller.preset='\"safe\"' (repeatable; strings need TOML quotes)",
    )
    parser.add_argument(
        "--allow-unstable-dt",
        action="store_true",
        help="accept a step dt with |lambda| dt >= 2 for a gain of the stack (refused otherwise)",
    )


def parse_setting(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` with VALUE in TOML syntax (``30``, ``-0.5``, ``"safe"``, ``[1, 2]``) -> (key, value)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), tomllib.loads(f"value = {value}")["value"]
    except tomllib.TOMLDecodeError as error:
        raise argparse.ArgumentTypeError(f"{key}: {value!r} is not a TOML value ({error})") from None


def _checked_setting(text: str) -> str:
    parse_setting(text)
    return text


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario the flags name.

    Raises:
        ScenarioError: the file is refused (the message names the file, key, line and reason).
    """
    overrides = dict(parse_setting(text) for text in args.set) or None
    if args.case:
        return load_case(args.case, args.seed, overrides, allow_unstable_dt=args.allow_unstable_dt)
    return load_scenario(args.scenario, args.seed, overrides, allow_unstable_dt=args.allow_unstable_dt)


def scenario_argv(args: argparse.Namespace) -> list[str]:
    """The same scenario flags as a command line, to hand to a child process."""
    argv = ["--case", args.case] if args.case else [args.scenario]
    if args.seed is not None:
        argv += ["--seed", str(args.seed)]
    for text in args.set:
        argv += ["--set", text]
    if args.allow_unstable_dt:
        argv.append("--allow-unstable-dt")
    return argv
