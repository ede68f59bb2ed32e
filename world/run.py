"""A recorded run: the trajectory, the commands and the controller's monitor, step by step."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from nsb_swarm.world.scenario import Scenario

MONITOR_FIELDS = ("V", "independence", "singular", "stalled", "saturated", "sigma_o")
"""Per-robot monitor values the controller reports each step (see agent.controller.ControlOutput)."""

_FLAGS = ("singular", "stalled", "saturated")


def euler_step(positions: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """One explicit Euler step of the single integrators dp/dt = u (eq. 1).

    Args:
        positions: (N, 2) positions p_k, m.
        u: (N, 2) commanded velocities u_k, m/s.
        dt: step, s.

    Returns:
        (N, 2) positions p_{k+1} = p_k + dt u_k, m.
    """
    return positions + dt * u


@dataclass(frozen=True)
class Run:
    """One run of a scenario over S steps.

    Attributes:
        scenario: what was run.
        positions: (S+1, N, 2) positions at t = 0, dt, ..., S dt, m.
        velocities: (S, N, 2) the command applied during step k, m/s.
        active: (S, N, T) bool, task t of the stack active for robot n at step k.
        V, independence, singular, stalled, saturated, sigma_o: (S, N) the monitor per step (see
            MONITOR_FIELDS): Lyapunov value, independence margin J_g N_o J_g^T, singular and stalled
            flags, speed-limit flag, obstacle error sigma_o - d_o (m, nan when no obstacle is sensed).
        extras: further (S, ...) arrays, e.g. deadline misses or data ages of a distributed run.
    """

    scenario: Scenario
    positions: np.ndarray
    velocities: np.ndarray
    active: np.ndarray
    V: np.ndarray
    independence: np.ndarray
    singular: np.ndarray
    stalled: np.ndarray
    saturated: np.ndarray
    sigma_o: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        """Number of steps S recorded."""
        return len(self.velocities)

    @property
    def times(self) -> np.ndarray:
        """(S+1,) the time of every position sample, s."""
        return np.arange(self.steps + 1) * self.scenario.dt

    def monitor(self) -> dict[str, np.ndarray]:
        """The monitor arrays by name (MONITOR_FIELDS)."""
        return {name: getattr(self, name) for name in MONITOR_FIELDS}


class RunBuilder:
    """Collects a run step by step; the same code serves the reference simulator and the world node."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._positions = [np.array(scenario.initial_positions)]
        self._velocities: list[np.ndarray] = []
        self._active: list[np.ndarray] = []
        self._monitor: dict[str, list[np.ndarray]] = {name: [] for name in MONITOR_FIELDS}
        self._extras: dict[str, list[np.ndarray]] = {}

    @property
    def positions(self) -> np.ndarray:
        """(N, 2) the latest positions, m."""
        return self._positions[-1]

    def add_step(
        self,
        u: np.ndarray,
        active: np.ndarray,
        monitor: Mapping[str, np.ndarray],
        extras: Mapping[str, np.ndarray] | None = None,
    ) -> np.ndarray:
        """Apply one step's commands and record them.

        Args:
            u: (N, 2) commands, m/s.
            active: (N, T) bool active-task flags.
            monitor: (N,) arrays for every name in MONITOR_FIELDS (further keys are ignored).
            extras: (N, ...) arrays to record under their names; give the same names every step.

        Returns:
            (N, 2) the new positions, m.
        """
        self._positions.append(euler_step(self.positions, u, self.scenario.dt))
        self._velocities.append(np.array(u))
        self._active.append(np.array(active, dtype=bool))
        for name in MONITOR_FIELDS:
            self._monitor[name].append(np.array(monitor[name], dtype=bool if name in _FLAGS else float))
        for name, value in (extras or {}).items():
            self._extras.setdefault(name, []).append(np.array(value))
        return self.positions

    def build(self) -> Run:
        """The run recorded so far."""
        n, t = self.scenario.n_robots, len(self.scenario.params.stack)
        empty = {"velocities": (0, n, 2), "active": (0, n, t)}
        return Run(
            scenario=self.scenario,
            positions=np.stack(self._positions),
            velocities=_stack(self._velocities, empty["velocities"], float),
            active=_stack(self._active, empty["active"], bool),
            **{
                name: _stack(values, (0, n), bool if name in _FLAGS else float)
                for name, values in self._monitor.items()
            },
            extras={name: np.stack(values) for name, values in self._extras.items()},
        )


def _stack(values: list[np.ndarray], empty_shape: tuple[int, ...], dtype: type) -> np.ndarray:
    """np.stack, with the right shape for a run of zero steps."""
    return np.stack(values) if values else np.zeros(empty_shape, dtype=dtype)
