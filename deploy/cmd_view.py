"""The ``plot``, ``animate`` and ``replay`` commands: figures of a run directory, and a run rebuilt from its
MCAP recording alone."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from nsb_swarm.world.run import Run


def _at_least(minimum: float, kind: type) -> Callable[[str], Any]:
    """An argparse type: a number of ``kind`` no smaller than ``minimum``."""

    def parse(text: str) -> float | int:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a {kind.__name__}") from None
        if not value >= minimum:
            raise argparse.ArgumentTypeError(f"{text} is below {minimum:g}")
        return value

    return parse


def add_parsers(subparsers: Any) -> None:
    """Add ``plot``, ``animate`` and ``replay`` to the ``nsb-swarm`` command."""
    plot = subparsers.add_parser(
        "plot",
        help="draw a run directory's trajectories and metric timelines",
        description="Draw trajectories.png and timelines.png (distance to goal, obstacle clearance, "
        "inter-robot distance, swarm radius, live robots and neighbour-data age when recorded, the "
        "monitor's V, independence margin and stalled/singular counts) from a run directory.",
    )
    plot.add_argument("dir", metavar="DIR", help="a run directory (with trajectory.npz)")
    plot.add_argument("--out", metavar="OUT", help="where the PNGs go (default: DIR/plots)")
    plot.set_defaults(func=run_plot)

    animate = subparsers.add_parser(
        "animate",
        help="animate a run directory as a GIF",
        description="Write an animated GIF of a run: robots and their trails, obstacles with their safety "
        "circles, the goal and the time. Without --every, ticks are subsampled to at most "
        "200 frames.",
    )
    animate.add_argument("dir", metavar="DIR", help="a run directory (with trajectory.npz)")
    animate.add_argument("--out", required=True, metavar="GIF", help="the GIF file to write")
    # No defaults here: save_animation's own apply, and importing them would import matplotlib.
    animate.add_argument(
        "--fps", type=_at_least(0.1, float), metavar="F", help="frames per second (default 20)"
    )
    animate.add_argument(
        "--every",
        type=_at_least(1, int),
        metavar="K",
        help="one frame every K ticks (default: fit 200 frames)",
    )
    animate.add_argument(
        "--trail",
        type=_at_least(0.0, float),
        metavar="T",
        help="trail length behind each robot, simulated seconds (default 10; 0: none)",
    )
    animate.set_defaults(func=run_animate)

    replay = subparsers.add_parser(
        "replay",
        help="rebuild a run directory from its MCAP recording",
        description="Read RUN.mcap and write metrics.json, scenario.json, trajectory.npz, trajectories.png "
        "and timelines.png from it alone, then print the summary. A recording whose writer was killed is "
        "replayed up to its last whole tick.",
    )
    replay.add_argument("recording", metavar="RUN.mcap", help="a recording (run.mcap of a run directory)")
    replay.add_argument(
        "--out", metavar="DIR", help="the run directory to write (default: replay/ next to the recording)"
    )
    replay.set_defaults(func=run_replay)


def _read_run_dir(command: str, directory: str) -> Run | None:
    """The Run of a run directory, or None after printing why there is none."""
    from nsb_swarm.world.rundir import read_run

    try:
        return read_run(directory)
    except FileNotFoundError:
        print(f"nsb-swarm {command}: {directory}: no trajectory.npz (not a run directory)", file=sys.stderr)
        return None


def run_plot(args: argparse.Namespace) -> int:
    """The ``plot`` command; returns the exit code (2 when DIR is not a run directory)."""
    from nsb_swarm.world.figures import save_figures
    from nsb_swarm.world.rundir import file_in_the_way

    run = _read_run_dir("plot", args.dir)
    if run is None:
        return 2
    out = Path(args.out) if args.out else Path(args.dir) / "plots"
    if problem := file_in_the_way(out):
        print(f"nsb-swarm plot: {problem}", file=sys.stderr)
        return 2
    for path in save_figures(run, out):
        print(f"wrote {path}")
    return 0


def run_animate(args: argparse.Namespace) -> int:
    """The ``animate`` command; returns the exit code (2 when DIR is not a run directory)."""
    from nsb_swarm.world.figures import save_animation

    if Path(args.out).suffix.lower() != ".gif":
        print(
            f"nsb-swarm animate: --out {args.out}: the animation is written as a GIF (.gif)", file=sys.stderr
        )
        return 2
    run = _read_run_dir("animate", args.dir)
    if run is None:
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    given = {"fps": args.fps, "every": args.every, "trail_s": args.trail}
    frames = save_animation(
        run, args.out, **{name: value for name, value in given.items() if value is not None}
    )
    print(f"wrote {args.out}: {frames} frames")
    return 0


def run_replay(args: argparse.Namespace) -> int:
    """The ``replay`` command; returns the exit code (2 for a file that holds no readable recording)."""
    from nsb_swarm.deploy.cmd_simulate import simulate_summary
    from nsb_swarm.world.figures import save_figures
    from nsb_swarm.world.recording import read_recording
    from nsb_swarm.world.replay import run_from_recording
    from nsb_swarm.world.rundir import write_run

    try:
        recording = read_recording(args.recording)
        run = run_from_recording(recording)
    except (OSError, ValueError) as error:
        print(f"nsb-swarm replay: {error}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.recording).parent / "replay"
    print(_recording_status(args.recording, recording.complete, run.steps, run.scenario.steps))
    metrics = write_run(run, out, plot=False)
    save_figures(run, out)
    print(simulate_summary(metrics, str(out)))
    return 0


def _recording_status(path: str, complete: bool, recorded: int, planned: int) -> str:
    if complete:
        return f"{path}: complete recording, {recorded} of {planned} ticks"
    return (
        f"{path}: incomplete recording (its writer stopped without closing it): {recorded} of {planned} "
        "ticks recovered; replaying those"
    )
