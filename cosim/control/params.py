"""The follower controllers' parameter sections (``controller.linear``, ``controller.smpc``).

A light module (the schema only): :mod:`cosim.config` builds the ``[controller]`` section from
the follower-controller registry (:data:`cosim.control.FOLLOWER_CONTROLLERS`), whose entries
name these classes, without importing the controllers themselves; ``node_solver``'s choices
are the names of the node-solver registry (:data:`cosim.solvers.NODE_SOLVERS`).
``cosim.config.LinearConfig`` and ``cosim.config.SMPCConfig`` are these classes.
"""

from __future__ import annotations

from ..schema import ConfigError, KeyNames, Section, param, schema_section
from ..solvers.nodes import NODE_SOLVERS

__all__ = ["LinearConfig", "SMPCConfig"]


@schema_section("controller.linear.")
class LinearConfig(Section):
    """The linear CACC baseline (Ploeg et al. 2011, Plexe's PLOEG).

    u' = (-u + kp e + kd e' + u_pred) / h with e = d - (d_s + h v), e' = dv - h a.
    """

    kp: float = param(0.2, "proportional gain on the gap error", unit="1/s^2", ge=0.0,
                      le=100.0)
    kd: float = param(0.7, "derivative gain on the gap-error rate", unit="1/s", ge=0.0,
                      le=100.0)
    headway_s: float = param(-1.0, "controller time headway h; -1 = platoon.headway_s",
                             unit="s", ge=-1.0, le=5.0)
    use_beliefs: bool = param(False, "use the predicted belief (GP on loss) instead of "
                              "holding the last packet, for the feed-forward input too")

    def _check(self, names: KeyNames) -> None:
        if self.headway_s != -1.0 and self.headway_s <= 0.0:
            raise ConfigError(f"{names.label('headway_s')} must be > 0 (or -1 for the "
                              "platoon headway)", names.key("headway_s"))


@schema_section("controller.smpc.")
class SMPCConfig(Section):
    """The followers' hybrid stochastic MPC (paper eqs. MPC_prob, multi_cost)."""

    prob_weight: float = param(10.0, "weight q of the probability cost -q ln pi(w)", ge=0.0,
                               le=1e6)
    chance_level_per_step: float = param(0.01, "chance constraint ln pi(w) >= N ln(this), "
                                         "i.e. p_tilde = this^N", gt=0.0, lt=1.0)
    q_gap_error: float = param(2.0, "Q weight of the gap error Delta d", ge=0.0, le=1e6)
    q_speed_diff: float = param(1.0, "Q weight of the speed difference Delta v", ge=0.0,
                                le=1e6)
    q_accel: float = param(1.0, "Q weight of the acceleration a", ge=0.0, le=1e6)
    c_gap: float = param(1.0, "c_d: weight of each in-neighbor's spacing error", ge=0.0,
                         le=1e6)
    c_speed: float = param(1.0, "c_v: weight of each in-neighbor's speed difference",
                           ge=0.0, le=1e6)
    slack_weight: float = param(1e4, "quadratic penalty of the soft constraints' slacks "
                                "(gap >= 0, speed >= 0)", ge=0.0, le=1e12)
    slack_linear_weight: float = param(-1.0, "linear penalty of the soft constraints' slacks "
                                       "(gap >= 0, speed >= 0); -1 = derived per vehicle, the "
                                       "smallest weight that makes the penalty exact "
                                       "(docs/smpc.md)", ge=-1.0, le=1e12)
    input_rate_weight: float = param(0.01, "small penalty on (u(k) - u(k-1))^2 for "
                                     "conditioning", ge=0.0, le=1e6)
    event_grid_points: int = param(11, "points of the uncontrollable-event grid (odd)",
                                   ge=5, le=41)
    event_grid_span_sigma: float = param(3.0, "grid spans +-this many standard deviations",
                                         gt=0.0, le=10.0)
    gap_constraint: str = param("nominal", "gap rows d(k) >= 0: nominal (the optimiser's "
                                "events) or chance (for the worst event sequence of the chance "
                                "set: a deterministic tightening)",
                                choices=("nominal", "chance"))
    terminal_safety: bool = param(True, "terminal safe-stopping row: at k = N the ego can stop "
                                  "behind its predecessor braking at its limit (soft, same "
                                  "slack as the gap)")
    terminal_margin_m: float = param(0.5, "gap left after both stop (terminal_safety only)",
                                     unit="m", ge=0.0, le=50.0)
    hop_decay: float = param(0.5, "in-neighbour i's c_d, c_v scaled by this^(|n - i| - 1) "
                             "(1 = equal weights)", gt=0.0, le=1.0)
    safe_stop: bool = param(True, "safe-stopping check at k = 0: u(0) capped so that the ego, "
                            "braking at its limit from the next tick, keeps the margin at "
                            "every instant behind its immediate predecessor braking at its "
                            "limit from now; EB mode when no input in the comfort band meets "
                            "the cap (docs/smpc.md)")
    safe_stop_margin_m: float = param(0.5, "gap the check keeps at every instant (safe_stop)",
                                      unit="m", ge=0.0, le=50.0)
    eb_predict_margin_m: float = param(0.1, "the predicted EB mode (k >= 1) starts this "
                                       "much before the threshold, so that the plan does not "
                                       "ride the threshold (0 = the paper's DHSA)", unit="m",
                                       ge=0.0, le=10.0)
    eb_hold_below_guard: bool = param(True, "EB mode below the moving guard (v <= 2 |a_min| "
                                      "t_s) forbids accelerating: u(k) <= 0")
    node_limit: int = param(5000, "branch-and-bound node limit per tick (best incumbent "
                            "returned and flagged)", ge=1, le=10_000_000)
    node_solver: str = param("daqp", "QP solver at the nodes: DAQP (dual active set; its "
                             "answers checked, the unconfirmed ones re-solved by PIQP) or "
                             "PIQP alone (the default until 2026-12-23)",
                             choices=tuple(NODE_SOLVERS))

    def _check(self, names: KeyNames) -> None:
        if self.slack_linear_weight < 0.0 and self.slack_linear_weight != -1.0:
            raise ConfigError(f"{names.label('slack_linear_weight')} must be >= 0 (an explicit "
                              f"weight) or -1 (derived), not {self.slack_linear_weight}",
                              names.key("slack_linear_weight"))
        if self.event_grid_points % 2 == 0:
            raise ConfigError(f"{names.label('event_grid_points')} must be odd (a centre "
                              "point)", names.key("event_grid_points"))
