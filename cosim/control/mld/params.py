"""The follower MIQP's parameters, its event grid, and what one tick was built from."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MLDParams", "event_grid", "TickData"]


@dataclass(frozen=True, slots=True, kw_only=True)
class MLDParams:
    """Parameters of one follower's MIQP (SI units; defaults: the paper's Table I).

    Parameters
    ----------
    horizon_steps : int
        Horizon N (steps).
    step_s : float
        Control period t_s (s).
    length_m, standstill_m, headway_s, eb_threshold_m : float
        Vehicle length l_v (m), standstill distance d_s (m), time headway tau (s) and the
        emergency-braking threshold d_under on the gap error (m).
    driveline_bandwidth_per_s : float
        Driveline bandwidth f (1/s): a+ = a + t_s f (u - a).
    accel_min_mps2, accel_max_mps2, input_min_mps2, input_max_mps2 : float
        Bounds on a and u (m/s^2); u_min is also the emergency-braking input.
    speed_max_mps : float
        Speed limit v_max (m/s).
    prob_weight : float
        q of the probability cost -q ln pi(w).
    chance_level_per_step : float
        ln pi(w) >= N ln(this) (p_tilde = this^N).
    q_gap_error, q_speed_diff, q_accel : float
        Q = diag of the weights of Delta d (1/m^2), Delta v (s^2/m^2) and a (s^4/m^2).
    c_gap, c_speed : float
        c_d, c_v: weights of every in-neighbour's spacing error and speed difference.
    slack_weight : float
        Quadratic penalty of the soft gap constraint's slack (1/m^2).
    slack_linear_weight : float
        Linear penalty of that slack (1/m; also of the speed slack, m/s): the penalty is exact
        (no violation while the hard constraint is satisfiable) when this exceeds the sum of
        the gap rows' multipliers. ``-1``: derived per vehicle
        (:func:`cosim.control.mld.safety.derived_slack_linear_weight`, docs/smpc.md).
    input_rate_weight : float
        Small penalty on (u(k) - u(k-1))^2 for conditioning.
    event_grid_points : int
        Points of the event grid (odd, >= 5).
    event_grid_span_sigma : float
        The grid spans +- this many standard deviations.
    gap_constraint : {"nominal", "chance"}
        ``nominal``: the gap rows use the optimiser's events; ``chance``: they hold for the
        worst event sequence of the chance set (the reference predecessor's position replaced
        by its per-step lower bound; no events in the gap rows).
    terminal_safety : bool
        Add the terminal safe-stopping row (soft, through the gap slack).
    terminal_margin_m : float
        Gap the terminal row leaves after both vehicles stop (m).
    hop_decay : float
        In-neighbour i's c_gap and c_speed are scaled by ``hop_decay^(|n - i| - 1)``.
    eb_hold_below_guard : bool
        In EB mode the input may not accelerate (u(k) <= 0), also below the moving guard.
    leader_input_min_mps2 : float
        The leader's braking limit (m/s^2): the predecessor's limit in vehicle 1's terminal
        row and safe-stopping check (the other followers' predecessors brake at
        ``input_min_mps2``).
    safe_stop : bool
        The safe-stopping check at k = 0 (:func:`cosim.control.mld.safety.safe_stop_cap`):
        u(0) is capped so that, holding it for one period and braking at the limit after,
        the ego keeps ``safe_stop_margin_m`` at every instant behind its immediate
        predecessor braking at its limit from its state now; when no input inside the comfort
        band meets the cap, the ego enters EB mode at k = 0 (a departure from the paper's
        DHSA, docs/smpc.md).
    safe_stop_margin_m : float
        Gap the safe-stopping check keeps at every instant (m).
    eb_predict_margin_m : float
        The predicted EB mode (k >= 1) starts this much before the threshold: delta_e(k) = 1
        iff the predicted gap error <= -(eb_threshold_m - this); delta_e(0) keeps the
        threshold (m, in [0, eb_threshold_m)).
    """

    horizon_steps: int = 7
    step_s: float = 0.1
    length_m: float = 5.0
    standstill_m: float = 2.0
    headway_s: float = 0.6
    eb_threshold_m: float = 0.5
    driveline_bandwidth_per_s: float = 10.0
    accel_min_mps2: float = -4.0
    accel_max_mps2: float = 3.0
    input_min_mps2: float = -4.0
    input_max_mps2: float = 3.0
    speed_max_mps: float = 35.0
    prob_weight: float = 10.0
    chance_level_per_step: float = 0.01
    q_gap_error: float = 2.0
    q_speed_diff: float = 1.0
    q_accel: float = 1.0
    c_gap: float = 1.0
    c_speed: float = 1.0
    slack_weight: float = 1e4
    slack_linear_weight: float = 1e3
    input_rate_weight: float = 0.01
    event_grid_points: int = 11
    event_grid_span_sigma: float = 3.0
    gap_constraint: str = "nominal"
    terminal_safety: bool = False
    terminal_margin_m: float = 0.5
    hop_decay: float = 1.0
    eb_hold_below_guard: bool = False
    leader_input_min_mps2: float = -4.0
    safe_stop: bool = False
    safe_stop_margin_m: float = 0.5
    eb_predict_margin_m: float = 0.0

    def __post_init__(self) -> None:
        if self.horizon_steps < 1:
            raise ValueError("horizon_steps must be >= 1")
        if self.event_grid_points < 3 or self.event_grid_points % 2 == 0:
            raise ValueError("event_grid_points must be odd and >= 3")
        if not 0.0 < self.chance_level_per_step < 1.0:
            raise ValueError("chance_level_per_step must be in (0, 1)")
        if self.input_min_mps2 >= self.input_max_mps2 or self.accel_min_mps2 >= 0.0:
            raise ValueError("inconsistent input/acceleration bounds")
        if self.slack_linear_weight < 0.0 and self.slack_linear_weight != -1.0:
            raise ValueError("slack_linear_weight must be >= 0 or -1 (derived)")
        if self.gap_constraint not in ("nominal", "chance"):
            raise ValueError('gap_constraint must be "nominal" or "chance"')
        if not self.hop_decay > 0.0:
            raise ValueError("hop_decay must be > 0")
        if self.terminal_margin_m < 0.0 or self.leader_input_min_mps2 >= 0.0:
            raise ValueError("terminal_margin_m must be >= 0 and leader_input_min_mps2 < 0")
        if self.safe_stop_margin_m < 0.0:
            raise ValueError("safe_stop_margin_m must be >= 0")
        if not 0.0 <= self.eb_predict_margin_m < self.eb_threshold_m:
            raise ValueError("eb_predict_margin_m must be in [0, eb_threshold_m)")

    @property
    def moving_speed_mps(self) -> float:
        """Threshold of the moving guard, 2 |a_min| t_s (m/s)."""
        return 2.0 * abs(self.accel_min_mps2) * self.step_s


def event_grid(points: int, span_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The event grid and the cost ``-ln p`` of each cell.

    Parameters
    ----------
    points : int
        Number of grid points (odd).
    span_sigma : float
        The grid spans +- this many standard deviations.

    Returns
    -------
    grid : ndarray, shape (points,)
        Grid values c_m (standard deviations).
    neg_log_p : ndarray, shape (points,)
        -ln p_m, p_m the standard-normal mass of the cell of width = grid spacing centred on
        c_m, renormalised over the cells. Convex in c (the normal density is log-concave).
    """
    grid = np.linspace(-span_sigma, span_sigma, points)
    half = 0.5 * (grid[1] - grid[0])
    cdf = np.array([0.5 * math.erfc(-z / math.sqrt(2.0)) for z in np.r_[grid - half,
                                                                          grid[-1] + half]])
    p = np.diff(cdf)
    p = p / p.sum()
    return grid, -np.log(p)


@dataclass(frozen=True, slots=True)
class TickData:
    """What one tick's MIQP was built from (for diagnostics and plans).

    Parameters
    ----------
    v0_mps, a0_mps2, u_prev_mps2 : float
        The ego's speed, acceleration (as used by the model) and last input.
    ref_active : bool
        The reference predecessor's terms are in the problem.
    events_active : bool
        The uncontrollable events are active (reference belief uncertain).
    delta_e0, delta_v0 : int
        Presolved modes at k = 0.
    eb_safe_stop : bool
        EB mode at k = 0 was entered by the safe-stopping check (not the gap threshold).
    u_cap_mps2 : float
        The safe-stopping check's cap on u(0) (``inf``: no check this tick).
    """

    v0_mps: float
    a0_mps2: float
    u_prev_mps2: float
    ref_active: bool
    events_active: bool
    delta_e0: int
    delta_v0: int
    eb_safe_stop: bool = False
    u_cap_mps2: float = float("inf")
