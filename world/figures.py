"""Figures of a run over time: metric timelines (PNG) and an animation of the swarm (GIF).

The timelines are built as data first (``timeline_panels``), then drawn, so what a figure shows can be
tested without looking at pixels. Figures use matplotlib's object API (Agg, no pyplot state); the GIF is
written by matplotlib's PillowWriter, so no external encoder is needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PathCollection
from matplotlib.figure import Figure
from matplotlib.text import Text

from nsb_swarm.world.metrics import step_series
from nsb_swarm.world.plots import draw_scene, save_trajectories
from nsb_swarm.world.run import Run

DEFAULT_FPS = 20
DEFAULT_MAX_FRAMES = 200
"""Without ``every``, ticks are subsampled so that an animation has at most this many frames."""
DEFAULT_TRAIL_S = 10.0
"""Length of the trail behind each robot, simulated seconds."""

_ANIMATION_SIZE_IN = 5.0
_ANIMATION_DPI = 80
_DEAD_COLOUR = (0.6, 0.6, 0.6, 1.0)


@dataclass(frozen=True)
class Curve:
    """One line of a timeline: ``values`` at ``times`` (s)."""

    label: str
    times: np.ndarray
    values: np.ndarray


@dataclass(frozen=True)
class Panel:
    """One timeline: its curves, horizontal reference levels (label, value) and the y axis.

    Attributes:
        title: what the panel shows.
        unit: the y axis label (a unit, or what is counted).
        curves: the lines.
        levels: reference lines, e.g. the goal radius, in the panel's unit.
        log: a logarithmic y axis.
    """

    title: str
    unit: str
    curves: tuple[Curve, ...]
    levels: tuple[tuple[str, float], ...] = ()
    log: bool = False


def timeline_panels(run: Run) -> list[Panel]:
    """The panels of the timelines figure, in order.

    Always: distance to the goal (mean, max), swarm radius, the monitor's V (mean, max), its independence
    margin J_g N_o J_g^T (min) and the stalled and singular counts. With obstacles: the smallest
    clearance to an obstacle's surface. With two robots or more: the smallest inter-robot distance. With
    the extras of a distributed run: live robots (``live``) and the oldest neighbour data a command used
    (``data_age``, ticks).
    """
    series = step_series(run)
    return [*_position_panels(run, series), *_distributed_panels(run), *_monitor_panels(run, series)]


def _curves(times: np.ndarray, **named: np.ndarray) -> tuple[Curve, ...]:
    return tuple(Curve(label, times, values) for label, values in named.items())


def _position_panels(run: Run, series: dict[str, np.ndarray]) -> list[Panel]:
    """Panels of the position samples (S+1 of them): goal distance, clearances, cohesion."""
    s, at = run.scenario, run.times
    goal = _curves(at, mean=series["goal_distance_mean"], max=series["goal_distance_max"])
    panels = [Panel("distance to goal", "m", goal, (("goal radius", s.goal_radius),))]
    if len(s.obstacle_radii):
        levels = (("surface", 0.0), ("safety margin", s.safety_margin))
        panels.append(Panel("min obstacle clearance", "m", _curves(at, min=series["min_clearance"]), levels))
    if s.n_robots > 1:
        levels = (("contact", s.contact_distance),)
        panels.append(
            Panel("min inter-robot distance", "m", _curves(at, min=series["min_inter_robot"]), levels)
        )
    panels.append(Panel("swarm radius (around the centroid)", "m", _curves(at, max=series["swarm_radius"])))
    return panels


def _monitor_panels(run: Run, series: dict[str, np.ndarray]) -> list[Panel]:
    """Panels of the controller's monitor, per step (S of them)."""
    at = run.times[:-1]
    counts = _curves(at, stalled=series["stalled_count"], singular=series["singular_count"])
    return [
        Panel("Lyapunov V", "m²", _curves(at, mean=series["V_mean"], max=series["V_max"]), log=True),
        Panel("independence margin J_g N_o J_g^T", "", _curves(at, min=series["independence_min"])),
        Panel("stalled and singular robots", "robots", counts),
    ]


def _distributed_panels(run: Run) -> list[Panel]:
    """Panels of a distributed run's extras, per step, when they were recorded."""
    at, panels = run.times[:-1], []
    if "live" in run.extras:
        panels.append(Panel("live robots", "robots", _curves(at, live=run.extras["live"].sum(axis=1))))
    if "data_age" in run.extras:
        # fmax ignores the nan of robots that sent no command, and gives nan when none did.
        oldest = np.fmax.reduce(run.extras["data_age"].astype(float), axis=1)
        panels.append(Panel("neighbour-data age", "ticks", _curves(at, max=oldest)))
    return panels


def save_timelines(run: Run, path: str | Path) -> None:
    """Draw ``timeline_panels(run)`` as a grid of panels over time into a PNG file."""
    panels = timeline_panels(run)
    rows = math.ceil(len(panels) / 2)
    fig = Figure(figsize=(11, 2.2 * rows), layout="constrained")
    axes = list(fig.subplots(rows, 2, sharex=True, squeeze=False).flat)
    for i, (ax, panel) in enumerate(zip(axes, panels, strict=False)):
        _draw_panel(ax, panel)
        if i + 2 >= len(panels):  # the lowest panel of its column
            ax.set_xlabel("t (s)", fontsize=8)
            ax.xaxis.set_tick_params(labelbottom=True)
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    fig.suptitle(f"{run.scenario.name}, seed {run.scenario.seed}", fontsize=10)
    fig.savefig(path, dpi=110)


def _draw_panel(ax: Axes, panel: Panel) -> None:
    for curve in panel.curves:
        ax.plot(curve.times, curve.values, linewidth=1.0, label=curve.label)
    for i, (label, value) in enumerate(panel.levels):
        ax.axhline(value, color=f"0.{3 + 2 * i}", linestyle="--", linewidth=0.8, label=label)
    if panel.log:
        ax.set_yscale("log", nonpositive="mask")
    ax.set_title(panel.title, fontsize=9)
    ax.set_ylabel(panel.unit, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="best")


def frame_samples(steps: int, every: int | None = None, max_frames: int = DEFAULT_MAX_FRAMES) -> np.ndarray:
    """The position samples an animation shows: every ``every``-th one from 0, and always the last.

    Args:
        steps: the run's steps S (samples 0 .. S).
        every: the stride in ticks; None picks the smallest stride giving at most ``max_frames`` frames.
        max_frames: the bound used when ``every`` is None (at least 2).

    Returns:
        Increasing sample indices; there are ceil(S / every) + 1 of them (1 when S = 0).

    Raises:
        ValueError: ``every`` below 1 or ``max_frames`` below 2.
    """
    if every is None:
        if max_frames < 2:
            raise ValueError(f"max_frames must be at least 2, got {max_frames}")
        every = max(1, math.ceil(steps / (max_frames - 1)))
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    return np.unique(np.append(np.arange(0, steps + 1, every), steps))


def save_animation(
    run: Run,
    path: str | Path,
    fps: float = DEFAULT_FPS,
    every: int | None = None,
    trail_s: float = DEFAULT_TRAIL_S,
) -> int:
    """Write the run as an animated GIF: robots with their trails, obstacles with their safety circles, the
    goal and its radius, and the simulated time.

    Robots keep the colours of trajectories.png; a robot that is not live (distributed runs) is grey.

    Args:
        run: the run.
        path: the GIF file.
        fps: frames per second of the GIF.
        every: show every ``every``-th tick (see ``frame_samples``).
        trail_s: length of the trails, simulated seconds (0: none).

    Returns:
        The number of frames written.
    """
    samples = frame_samples(run.steps, every)
    fig, robots, trails, clock = _animation_figure(run)
    trail_steps = max(0, round(trail_s / run.scenario.dt))
    colours = robots.get_facecolors().copy()
    live = run.extras.get("live")
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi=_ANIMATION_DPI):
        for k in samples:
            trails.set_segments(list(run.positions[max(0, k - trail_steps) : k + 1].swapaxes(0, 1)))
            robots.set_offsets(run.positions[k])
            if live is not None and run.steps:
                robots.set_facecolors(np.where(live[min(k, run.steps - 1), :, None], colours, _DEAD_COLOUR))
            clock.set_text(f"t = {k * run.scenario.dt:.2f} s (tick {k})")
            writer.grab_frame()
    return len(samples)


def _animation_figure(run: Run) -> tuple[Figure, PathCollection, LineCollection, Text]:
    """The figure with everything that does not move drawn, and the artists that do: robots, trails, clock."""
    s = run.scenario
    # No layout engine, and the dpi the frames are grabbed at: either would redo the layout every frame.
    fig = Figure(figsize=(_ANIMATION_SIZE_IN, _ANIMATION_SIZE_IN), dpi=_ANIMATION_DPI)
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.1, top=0.94)
    ax = fig.add_subplot()
    # The scene with no robot in it: arena, obstacles with their safety circles, the goal.
    draw_scene(ax, s, run.positions[:, :0], title=f"{s.name}, seed {s.seed}")
    margin = 0.04 * max(s.arena)
    ax.set_xlim(-margin, s.arena[0] + margin)
    ax.set_ylim(-margin, s.arena[1] + margin)
    colours = [f"C{i % 10}" for i in range(s.n_robots)]
    trails = LineCollection([], colors=colours, linewidths=0.8, alpha=0.6, zorder=3)
    ax.add_collection(trails)
    robots = ax.scatter(*run.positions[0].T, s=16, c=colours, edgecolors="k", linewidths=0.4, zorder=6)
    clock = ax.text(0.02, 0.98, "", transform=ax.transAxes, va="top", fontsize=8, zorder=7)
    return fig, robots, trails, clock


def save_figures(run: Run, out_dir: str | Path) -> list[Path]:
    """Write trajectories.png and timelines.png into ``out_dir`` (created if needed).

    Returns:
        The files written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "trajectories.png", out / "timelines.png"]
    save_trajectories(run.scenario, run.positions, paths[0])
    save_timelines(run, paths[1])
    return paths
