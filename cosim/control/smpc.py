"""The paper's follower controller: the hybrid stochastic MPC solved by our branch-and-bound.

:class:`SMPCController` builds the follower's MIQP once (:class:`cosim.control.mld.FollowerMLD`)
and a persistent :class:`cosim.solvers.BranchAndBound` on it; every tick writes the tick's
data into the preallocated problem and solves it exactly. A tick that cannot be solved (solver
failure, infeasible despite the slacks, node limit without an incumbent) applies ``u_min``,
returns ``solved=False`` and is counted; a tick never raises. A node solver that is not
installed is a :class:`cosim.config.ConfigError` when the controller is built.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..schema import ConfigError
from ..solvers import BranchAndBound
from ..solvers.nodes import node_solver_class
from ..vehicle import euler_positions, euler_rollout
from .base import Command, Observation
from .leader_mpc import leader_input_min_mps2
from .mld import FollowerMLD, MLDParams

__all__ = ["SMPCController", "make_smpc", "mld_params", "STATUS_CODES", "NODE_GAP_REL"]

STATUS_CODES: dict[str, float] = {"optimal": 0.0, "node_limit": 1.0, "inexact": 2.0,
                                  "infeasible": 3.0, "error": 4.0}
"""``Command.info["status"]`` codes (info values are floats)."""

_USABLE = ("optimal", "node_limit", "inexact")

_LEGACY_SLACK_WEIGHT = 1e3
"""The slacks' linear weight the node solver's strict acceptance was tuned for."""

NODE_GAP_REL = 1e-12
"""With a slack weight above :data:`_LEGACY_SLACK_WEIGHT` (e.g. the derived one, ~1e4-1e5 per
metre) a tick with a large violation has an objective of ~1e6, on which PIQP's absolute
duality gap 1e-9 cannot be met in double precision: its node QPs then also count as solved
when PIQP stops at its iteration limit with the residuals met and a duality gap of at most
this times the objective (:class:`cosim.solvers.nodes.PIQPNodes`, ``gap_rel``)."""


class SMPCController:
    """One follower's hybrid stochastic MPC (paper eqs. MPC_prob, multi_cost).

    Parameters
    ----------
    vehicle : int
        The ego's id (>= 1).
    in_neighbors : tuple of int
        Sorted ids of the vehicles it hears.
    params : MLDParams, optional
        The MIQP's parameters (default: the paper's).
    node_limit : int
        Branch-and-bound node limit per tick (the best incumbent is applied and flagged).
    node_solver : str
        QP solver at the nodes, a key of :data:`cosim.solvers.NODE_SOLVERS`: ``daqp``
        (default; PIQP re-solves what its checks do not confirm) or ``piqp``. With a
        slack weight above 1e3 PIQP's solves are also accepted at a relative duality gap
        (:data:`NODE_GAP_REL`).

    Raises
    ------
    ConfigError
        ``node_solver`` is unknown or not installed (the message names
        ``controller.smpc.node_solver`` and the extra to install).

    Attributes
    ----------
    failures : int
        Ticks that could not be solved (``u_min`` applied).
    node_limit_hits : int
        Ticks that hit the node limit.
    ticks : int
        Ticks so far.
    """

    belief_mode = "predict"

    def __init__(self, vehicle: int, in_neighbors: tuple[int, ...],
                 params: MLDParams | None = None, *, node_limit: int = 5000,
                 node_solver: str = "daqp"):
        params = params if params is not None else MLDParams()
        _check_node_solver(node_solver)
        self.vehicle = int(vehicle)
        self.params = params
        self.mld = FollowerMLD(vehicle, tuple(in_neighbors), params)
        gap_rel = NODE_GAP_REL if self.mld.slack_linear_weight > _LEGACY_SLACK_WEIGHT else 0.0
        self.bnb = BranchAndBound(self.mld.qp, node_solver=node_solver, node_limit=node_limit,
                                  gap_rel=gap_rel)
        self.node_solver = node_solver
        self.failures = 0
        self.node_limit_hits = 0
        self.ticks = 0
        self.last_result: Any = None

    def tick(self, obs: Observation) -> Command:
        """Solve this tick's MIQP and return u(0), the plan and diagnostics."""
        prm = self.params
        ts = prm.step_s
        self.ticks += 1
        t0 = time.perf_counter()
        v0 = max(float(obs.v_mps), 0.0)
        a0 = float(obs.a_mps2)
        # a stopped (or stopping) vehicle does not keep decelerating: the plant holds v >= 0
        if v0 + ts * a0 < 0.0:
            a0 = -v0 / ts
        td = None
        res = None
        try:
            td = self.mld.update(v0, a0, float(obs.u_prev_mps2), float(obs.x_m), obs.beliefs)
            res = self.bnb.solve()
        except Exception as exc:  # a tick must never raise in a run
            res = None
            err = repr(exc)
        else:
            err = ""
        self.last_result = res
        status = res.status if res is not None else "error"
        events = float(td.events_active) if td is not None else 0.0
        eb = bool(td is not None and td.delta_e0 == 1 and td.delta_v0 == 1)
        info: dict[str, float] = {
            "nodes": float(res.nodes if res is not None else 0),
            "qp_solves": float(res.qp_solves if res is not None else 0),
            "solve_time_s": float(time.perf_counter() - t0),
            "status": STATUS_CODES.get(status, 4.0),
            "node_limit": 1.0 if status == "node_limit" else 0.0,
            "events_active": events,
            "eb_safe_stop": float(eb and td.eb_safe_stop),
        }
        if status == "node_limit":
            self.node_limit_hits += 1
        if res is None or res.x is None or status not in _USABLE:
            self.failures += 1
            info["failures"] = float(self.failures)
            u = np.full(prm.horizon_steps, prm.input_min_mps2)
            xs, vs, as_ = euler_rollout(float(obs.x_m), v0, a0, u, ts,
                                        prm.driveline_bandwidth_per_s)
            vs = np.maximum(vs, 0.0)
            xs = euler_positions(float(obs.x_m), v0, vs, ts)
            if err:
                info["exception"] = 1.0
            return Command(u_mps2=float(prm.input_min_mps2), plan_v_mps=vs, plan_a_mps2=as_,
                           plan_x_m=xs, eb=eb, solved=False, info=info)
        x = res.x
        u0 = min(max(float(x[self.mld.iu[0]]), prm.input_min_mps2), prm.input_max_mps2)
        _, vs, as_ = self.mld.rollout(x)
        vs = np.maximum(vs, 0.0)
        xs = euler_positions(float(obs.x_m), v0, vs, ts)
        info["slack_gap_m"] = float(x[self.mld.i_s])
        info["slack_speed_mps"] = float(x[self.mld.i_sv])
        return Command(u_mps2=u0, plan_v_mps=vs, plan_a_mps2=as_, plan_x_m=xs, eb=eb,
                       solved=True, info=info)


def _check_node_solver(name: str) -> None:
    """Raise a ConfigError naming the key when the node solver is unknown or not installed
    (the solvers' one lookup, :func:`cosim.solvers.nodes.node_solver_class`)."""
    key = "controller.smpc.node_solver"
    try:
        node_solver_class(name, key)
    except ValueError as err:
        raise ConfigError(str(err), key) from None


def mld_params(scenario: Any) -> MLDParams:
    """The follower MIQP's parameters of a :class:`cosim.config.Scenario`: its
    ``controller.smpc`` section as it is, the vehicles of its ``platoon`` section, the horizon,
    the control period and the leader's braking limit
    (:func:`~cosim.control.leader_mpc.leader_input_min_mps2`)."""
    return MLDParams.from_sections(scenario.controller.smpc, scenario.platoon,
                                   horizon_steps=int(scenario.controller.horizon_steps),
                                   step_s=float(scenario.timing.control_period_s),
                                   leader_input_min_mps2=leader_input_min_mps2(scenario))


def make_smpc(scenario: Any, vehicle: int, in_neighbors: tuple[int, ...]) -> SMPCController:
    """The follower controller of ``vehicle`` for a scenario.

    Parameters
    ----------
    scenario : cosim.config.Scenario
        Uses ``controller.smpc``, ``controller.horizon_steps``, ``platoon`` and
        ``timing.control_period_s``.
    vehicle : int
        The follower's id.
    in_neighbors : tuple of int
        The ids it hears (sorted or not).
    """
    sm = scenario.controller.smpc
    return SMPCController(int(vehicle), tuple(sorted(int(i) for i in in_neighbors)),
                          mld_params(scenario), node_limit=int(sm.node_limit),
                          node_solver=str(sm.node_solver))
