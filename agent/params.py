"""Controller parameters: the contract between scenarios (world/) and the NSB controller (agent/).

Every field is plain data (floats, strings, tuples) so a parameter set can be written to TOML, sent on
the wire with msgpack and compared for equality. Units: metres, seconds, metres per second.
"""

from __future__ import annotations

from dataclasses import dataclass, field

TASK_NAMES = ("obstacle", "goal", "swarm", "collision", "barycentre")
"""Tasks the stack may hold, in any order (the paper's supervisor), each at most once."""

PRESETS: dict[str, tuple[str, ...]] = {
    "paper": ("obstacle", "goal", "swarm"),
    "safe": ("obstacle", "collision", "goal", "swarm"),
}
"""Named task stacks, highest priority first. ``paper`` is eq. 18 exactly; ``safe`` adds inter-robot
collision avoidance above the goal, which cures the collapse of the swarm onto the goal point."""


@dataclass(frozen=True)
class FuzzyMu:
    """The fuzzy attraction/repulsion function mu (eq. 13; Nga and Lan 2017).

    A single-input single-output fuzzy system over the distance error e = sigma - sigma_star with
    ``len(centres)`` = 2 Nf + 1 triangular, complementary membership functions (each peaks at its centre
    and reaches zero at the neighbouring centres), one rule per set with a singleton output, and
    centre-of-area defuzzification. This reduces exactly to piecewise-linear interpolation of
    ``outputs`` over ``centres``, held constant outside the outermost centres.

    Attributes:
        sigma_star: desired inter-robot distance sigma* in metres (mu(sigma*) = 0).
        centres: rule centres on the distance error e = sigma - sigma*, metres, strictly increasing;
            one centre is 0.
        outputs: the rules' singleton outputs in metres per second; negative (repulsion) for negative
            centres, 0 at e = 0, positive (attraction) between 0 and the last centre, and 0 at the last
            centre so attraction decays to zero (mu has compact support sigma* + centres[-1]).
    """

    sigma_star: float = 20.0
    centres: tuple[float, ...] = (-20.0, -10.0, -5.0, 0.0, 40.0, 200.0, 1000.0)
    outputs: tuple[float, ...] = (-4.0, -1.5, -0.5, 0.0, 0.4, 1.0, 0.0)
    kind: str = field(default="fuzzy", init=False)


@dataclass(frozen=True)
class GaziPassinoMu:
    """Gazi and Passino's attraction/repulsion mu(sigma) = sigma (a - b exp(-sigma^2 / c)), b > a > 0.

    Its zero is sigma* = sqrt(c ln(b / a)). Attraction grows linearly with distance (it does not decay),
    which is the classic baseline with known analytic results.

    Attributes:
        a: attraction gain, 1/s.
        b: repulsion gain, 1/s (b > a).
        c: repulsion range, m^2.
    """

    a: float = 0.002
    b: float = 0.2
    c: float = 86.858896
    kind: str = field(default="gazi-passino", init=False)


Mu = FuzzyMu | GaziPassinoMu


@dataclass(frozen=True)
class ControllerParams:
    """Every parameter of one robot's NSB controller.

    Attributes:
        stack: task names, highest priority first (see ``TASK_NAMES`` and ``PRESETS``).
        lambda_o: obstacle-avoidance gain lambda_o (eq. 8), 1/s; stable when negative.
        lambda_g: move-to-goal gain lambda_g (eq. 11), 1/s; stable when positive.
        lambda_c: inter-robot collision-avoidance gain, 1/s; same sign convention as lambda_o.
        lambda_b: barycentre-to-goal gain, 1/s; same sign convention as lambda_g.
        d_c: inter-robot safety distance of the collision task, metres (the task is active below it).
        goal_epsilon: below this distance to the goal (metres) J_g is undefined and the goal task is off.
        obstacle_mode: ``"nearest"`` (the paper: only the nearest obstacle inside its safety distance)
            or ``"all"`` (every obstacle inside its safety distance, stacked).
        mu: the interaction function of the swarm task (eq. 12-13).
        pinv: ``"svd"`` (rank-revealing cut-off) or ``"dls"`` (damped least squares).
        pinv_tolerance: singular values below this fraction of the largest are treated as zero (svd).
        dls_damping: damping factor k of damped least squares, J^T (J J^T + k^2 I)^-1.
        v_max: speed limit in m/s applied with the hierarchy preserved, or None for none (the paper).
        singular_tolerance: independence margin J_g N_o J_g^T below which a robot is reported singular.
        stall_speed: speed in m/s below which a robot counts as stalled while its goal task asks for more
            (|lambda_g| sigma_g >= stall_speed: not at the goal).
    """

    stack: tuple[str, ...] = PRESETS["paper"]
    lambda_o: float = -1.5
    lambda_g: float = 0.05
    lambda_c: float = -1.5
    lambda_b: float = 0.05
    d_c: float = 5.0
    goal_epsilon: float = 1e-6
    obstacle_mode: str = "nearest"
    mu: Mu = field(default_factory=FuzzyMu)
    pinv: str = "svd"
    pinv_tolerance: float = 1e-6
    dls_damping: float = 1e-3
    v_max: float | None = None
    singular_tolerance: float = 1e-6
    stall_speed: float = 1e-3
