"""Figures of runs: paths, obstacles with their safety circles, the goal and its radius, start points.

Figures are drawn on matplotlib's object API (no pyplot state), so they render headless (Agg).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from nsb_swarm.world.scenario import Scenario


def draw_scene(ax: Axes, scenario: Scenario, positions: np.ndarray, title: str | None = None) -> None:
    """Draw one run's paths over its arena.

    Args:
        ax: the axes to draw on.
        scenario: arena, obstacles and goal.
        positions: (S+1, N, 2) trajectory, m.
        title: axes title (default: the scenario's name).
    """
    ax.add_patch(Rectangle((0, 0), *scenario.arena, fill=False, edgecolor="0.6", linewidth=0.8))
    for centre, radius, d_o in zip(
        scenario.obstacle_centres, scenario.obstacle_radii, scenario.d_o, strict=True
    ):
        ax.add_patch(Circle(centre, radius, facecolor="0.45", edgecolor="0.2", zorder=2))
        ax.add_patch(
            Circle(centre, d_o, fill=False, edgecolor="tab:red", linestyle="--", linewidth=0.8, zorder=2)
        )
    ax.add_patch(Circle(scenario.goal, scenario.goal_radius, fill=False, edgecolor="tab:green", zorder=3))
    colours = [f"C{i % 10}" for i in range(positions.shape[1])]
    for i, colour in enumerate(colours):
        ax.plot(positions[:, i, 0], positions[:, i, 1], color=colour, linewidth=0.7, zorder=2.5)
    ax.scatter(*positions[0].T, s=12, c=colours, edgecolors="k", linewidths=0.4, zorder=4, label="start")
    ax.scatter(*positions[-1].T, s=6, c="k", marker="x", linewidths=0.6, zorder=4, label="end")
    ax.plot(*scenario.goal, marker="*", markersize=12, color="tab:green", zorder=5, label="goal")
    ax.set_title(title if title is not None else scenario.name, fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.tick_params(labelsize=7)


def gains_title(label: str, scenario: Scenario) -> str:
    """A panel title in the paper's style, e.g. ``(a) N = 21, λo = -1.5, λg = 0.05``."""
    p = scenario.params
    return f"({label}) N = {scenario.n_robots}, λo = {p.lambda_o:g}, λg = {p.lambda_g:g}"


def save_trajectories(scenario: Scenario, positions: np.ndarray, path: str | Path) -> None:
    """Write one run's paths as a PNG image."""
    fig = Figure(figsize=(6, 6), layout="constrained")
    ax = fig.add_subplot()
    draw_scene(ax, scenario, positions)
    ax.legend(loc="upper left", fontsize=7)
    fig.savefig(path, dpi=130)


def save_panels(panels: Sequence[tuple[str, Scenario, np.ndarray]], path: str | Path) -> None:
    """Write a 2 x 2 figure like the paper's Fig. 2.

    Args:
        panels: up to four (title, scenario, positions (S+1, N, 2)).
        path: the PNG file.
    """
    fig = Figure(figsize=(10, 10), layout="constrained")
    for ax, (title, scenario, positions) in zip(fig.subplots(2, 2).flat, panels, strict=False):
        draw_scene(ax, scenario, positions, title)
    fig.savefig(path, dpi=130)
