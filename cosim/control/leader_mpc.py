"""The leader's MPC: track the reference speed over the horizon (design decision 5, last paragraph).

One QP per tick over the inputs u(0..N-1) of the forward-Euler model (states condensed out):

    min  sum_{k=1..N} speed_weight (v(k) - v*(t + k t_s))^2 + accel_weight a(k)^2
         + slack_weight sum_k s(k)^2
    s.t. u_min <= u(k) <= u_max,  a_min <= a(k) <= a_max,
         t_s u_min <= u(k) - u(k-1) <= t_s u_max  (u(-1) = the input applied last),
         -s(k) <= v(k) <= v_max + s(k),  s(k) >= 0.

The speed bounds are soft (a heavily penalised slack) so that the QP is feasible whatever the
state (the comfort bound can make a hard v >= 0 infeasible near standstill). Only the linear
cost and the rows' bounds change from tick to tick; the Hessian and the rows are set up once.

Solved with DAQP (dual active set, cold-started at every tick: its solution is the exact
optimum of an active set, about 3 iterations a tick on the paper's profile), one persistent
model (:class:`_DAQPLeaderQP`). The reference is PIQP (interior point, the dense solve this
MPC used before, :class:`_PIQPLeaderQP`): ``qp_solver="piqp"`` solves every tick with it, a
tick that DAQP does not solve is solved again with it, and the tests compare DAQP's solutions
with PIQP's polished to the certified optimum on its active set.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import piqp

from ..vehicle import euler_condensed, euler_rollout
from .base import Command, Observation

__all__ = ["LeaderMPCParams", "LeaderMPC", "make_leader", "leader_input_min_mps2", "QP_SOLVERS"]

_DAQP_INF = 1e30
"""DAQP's infinite bound."""


@dataclass(frozen=True, kw_only=True, slots=True)
class LeaderMPCParams:
    """The leader MPC's parameters (SI units; :func:`make_leader` maps a scenario onto them).

    Parameters
    ----------
    horizon_steps : int
        Horizon N (steps).
    step_s : float
        Control period t_s (s).
    driveline_bandwidth_per_s : float
        Driveline bandwidth f (1/s).
    speed_weight, accel_weight : float
        Weights of (v(k) - v*)^2 and a(k)^2.
    slack_weight : float
        Weight of the speed bounds' slacks squared.
    accel_min_mps2, accel_max_mps2, input_min_mps2, input_max_mps2 : float
        Bounds on a and u (m/s^2).
    speed_max_mps : float
        Speed limit (m/s; soft).
    """

    horizon_steps: int = 7
    step_s: float = 0.1
    driveline_bandwidth_per_s: float = 10.0
    speed_weight: float = 5.0
    accel_weight: float = 1.0
    slack_weight: float = 1e4
    accel_min_mps2: float = -4.0
    accel_max_mps2: float = 3.0
    input_min_mps2: float = -4.0
    input_max_mps2: float = 3.0
    speed_max_mps: float = 35.0


class _DAQPLeaderQP:
    """The leader's QP in one persistent DAQP model: set up on the first solve, then updated
    with the tick's ``c`` and bounds; cold-started at every tick (the constraint types are given
    again: without them DAQP starts from the previous tick's active set).

    DAQP's constraints are the variables' bounds ``lb, ub`` followed by the rows ``G``; its
    infinite bound is 1e30. Primal tolerance 1e-9, no proximal term (``P`` is positive
    definite: the iterates are the exact equality-constrained optima of their active sets).
    """

    def __init__(self, P: np.ndarray, G: np.ndarray, lb: np.ndarray, ub: np.ndarray):
        import daqp

        nv = P.shape[0]
        self._model = daqp.Model()
        self._P = np.ascontiguousarray(P)
        self._G = np.ascontiguousarray(G)
        m = nv + G.shape[0]
        self._bu, self._bl = np.empty(m), np.empty(m)
        np.minimum(ub, _DAQP_INF, out=self._bu[:nv])
        np.maximum(lb, -_DAQP_INF, out=self._bl[:nv])
        self._bu_g, self._bl_g = self._bu[nv:], self._bl[nv:]
        self._c = np.empty(nv)  # the arrays the model is given live as long as it does
        self._sense = np.zeros(m, dtype=np.int32)
        self._ready = False
        self.iterations = 0
        """DAQP's iterations at the last solve."""

    def solve(self, c: np.ndarray, h_l: np.ndarray, h_u: np.ndarray) -> np.ndarray | None:
        """The optimum ``x`` of the QP with cost ``c`` and rows' bounds ``h_l, h_u``, or None
        when DAQP does not report an optimum."""
        self._c[:] = c
        np.minimum(h_u, _DAQP_INF, out=self._bu_g)
        np.maximum(h_l, -_DAQP_INF, out=self._bl_g)
        if not self._ready:
            self._model.setup(self._P, self._c, self._G, self._bu, self._bl, self._sense)
            self._model.settings = {"primal_tol": 1e-9, "eps_prox": 0.0}
            self._ready = True
        else:
            self._model.update(f=self._c, bupper=self._bu, blower=self._bl, sense=self._sense)
        x, _, flag, info = self._model.solve()
        self.iterations = int(info["iterations"])
        return np.asarray(x) if flag >= 1 else None


class _PIQPLeaderQP:
    """The reference: the leader's QP with PIQP's dense interior-point solver (set up on the
    first solve, then updated with the tick's ``c`` and bounds), residual tolerances 1e-9
    absolute and 1e-10 relative, PIQP's default duality gap (1e-8 absolute): its solutions
    are up to ~1e-5 off the exact optimum on the ticks of a closed-loop run (the slacks stay
    ~1e-6 above their bound: at standstill the leader's inputs ~2e-6 off), ~1e-2 well over the
    speed limit (costs of ~1e6). Tighter gaps make it fail to converge on some ticks."""

    def __init__(self, P: np.ndarray, G: np.ndarray, lb: np.ndarray, ub: np.ndarray):
        self._P, self._G = np.asfortranarray(P), np.asfortranarray(G)
        self._lb, self._ub = lb, ub
        self._solver = piqp.DenseSolver()
        st = self._solver.settings
        st.verbose = False
        st.eps_abs = 1e-9
        st.eps_rel = 1e-10
        self._ready = False

    def solve(self, c: np.ndarray, h_l: np.ndarray, h_u: np.ndarray) -> np.ndarray | None:
        """As :meth:`_DAQPLeaderQP.solve`."""
        if not self._ready:
            self._solver.setup(self._P, c, None, None, self._G, h_l, h_u, self._lb, self._ub)
            self._ready = True
        else:
            self._solver.update(c=c, h_l=h_l, h_u=h_u)
        if self._solver.solve() != piqp.PIQP_SOLVED:
            return None
        return self._solver.result.x


QP_SOLVERS = {"daqp": _DAQPLeaderQP, "piqp": _PIQPLeaderQP}
"""The leader QP's solvers by name (``daqp`` the default, ``piqp`` the reference)."""


class LeaderMPC:
    """The leader's tracking MPC (see the module docstring).

    Parameters
    ----------
    params : LeaderMPCParams
        The MPC's parameters.
    reference
        The reference speed profile (``speed_mps(t_s)``).
    qp_solver : {"daqp", "piqp"}
        The QP solver (a key of :data:`QP_SOLVERS`): DAQP, with PIQP when DAQP fails; or PIQP
        alone (the reference).

    Attributes
    ----------
    failures : int
        Ticks whose QP was not solved (they brake at the input's lower bound).
    fallbacks : int
        Ticks that DAQP did not solve and PIQP solved again.
    """

    belief_mode = "predict"

    def __init__(self, params: LeaderMPCParams, reference, *, qp_solver: str = "daqp"):
        if qp_solver not in QP_SOLVERS:
            raise ValueError(f"qp_solver {qp_solver!r}: not one of {sorted(QP_SOLVERS)}")
        self.p = params
        self.reference = reference
        n, ts = params.horizon_steps, params.step_s
        # condensed forward-Euler prediction: z(k) = S[k] z0 + T[k] u, k = 1..n (z = x, v, a)
        s0, su = euler_condensed(ts, params.driveline_bandwidth_per_s, n)
        self._s, self._t = s0[1:], su[1:]
        tv, ta = self._t[:, 1, :], self._t[:, 2, :]
        nz = 2 * n
        P = np.zeros((nz, nz))
        P[:n, :n] = 2.0 * (params.speed_weight * tv.T @ tv + params.accel_weight * ta.T @ ta)
        P[n:, n:] = 2.0 * params.slack_weight * np.eye(n)
        # the tick's vectors are affine in (v(0), a(0)) (x(0) = 0: positions are not in the
        # problem) and in the reference speeds v*: c's u part = C (v, a) - C_ref v*, and the
        # rows' bounds = the static ones minus the rows' free response (u = 0) F (v, a)
        sv, sa = self._s[:, 1, 1:], self._s[:, 2, 1:]
        self._c_va = 2.0 * (params.speed_weight * tv.T @ sv + params.accel_weight * ta.T @ sa)
        self._c_ref = 2.0 * params.speed_weight * tv.T
        self._rows_free = np.vstack([sa, sv, sv, np.zeros((n, 2))])
        d = np.eye(n) - np.eye(n, k=-1)
        eye = np.eye(n)
        z = np.zeros((n, n))
        # rows: accel bounds (n), soft v >= 0 (n), soft v <= vmax (n), comfort (n)
        self._G = np.vstack([np.hstack([ta, z]), np.hstack([tv, eye]), np.hstack([tv, -eye]),
                             np.hstack([d, z])])
        self._P = P
        # the rows' bounds with z0 = 0 and u(-1) = 0
        self._h_l = np.concatenate([np.full(n, params.accel_min_mps2), np.zeros(n),
                                    np.full(n, -np.inf), np.full(n, ts * params.input_min_mps2)])
        self._h_u = np.concatenate([np.full(n, params.accel_max_mps2), np.full(n, np.inf),
                                    np.full(n, params.speed_max_mps),
                                    np.full(n, ts * params.input_max_mps2)])
        self._lb = np.concatenate([np.full(n, params.input_min_mps2), np.zeros(n)])
        self._ub = np.concatenate([np.full(n, params.input_max_mps2), np.full(n, np.inf)])
        self._times = np.arange(1, n + 1) * ts
        self._qp = QP_SOLVERS[qp_solver](P, self._G, self._lb, self._ub)
        self._fallback: _PIQPLeaderQP | None = None  # built on DAQP's first failure
        self.failures = 0
        self.fallbacks = 0

    def _vectors(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tick's linear cost ``c`` and row bounds ``h_l, h_u`` (rows as in __init__)."""
        n = self.p.horizon_steps
        va = np.array([obs.v_mps, obs.a_mps2])
        vref = self.reference.speed_mps(obs.t_s + self._times)
        c = np.zeros(2 * n)
        c[:n] = self._c_va @ va - self._c_ref @ vref
        free = self._rows_free @ va
        h_l = self._h_l - free
        h_u = self._h_u - free
        h_l[3 * n] += obs.u_prev_mps2  # u(-1) in the first comfort row
        h_u[3 * n] += obs.u_prev_mps2
        return c, h_l, h_u

    def tick(self, obs: Observation) -> Command:
        p, n = self.p, self.p.horizon_steps
        c, h_l, h_u = self._vectors(obs)
        t0 = time.perf_counter()
        x = self._qp.solve(c, h_l, h_u)
        solves = 1.0
        if x is None and not isinstance(self._qp, _PIQPLeaderQP):
            if self._fallback is None:
                self._fallback = _PIQPLeaderQP(self._P, self._G, self._lb, self._ub)
            x = self._fallback.solve(c, h_l, h_u)
            self.fallbacks += 1
            solves = 2.0
        solved = x is not None
        if solved:
            u_seq = np.clip(x[:n], p.input_min_mps2, p.input_max_mps2)
        else:
            self.failures += 1
            u_seq = np.full(n, p.input_min_mps2)
        xs, vs, as_ = euler_rollout(obs.x_m, obs.v_mps, obs.a_mps2, u_seq, p.step_s,
                                    p.driveline_bandwidth_per_s)
        info = {"solve_time_s": time.perf_counter() - t0, "qp_solves": solves, "nodes": 1.0}
        return Command(float(u_seq[0]), vs, as_, xs, eb=False, solved=solved, info=info)


def leader_input_min_mps2(scenario) -> float:
    """The leader's input lower bound (m/s^2): ``leader.input_min_mps2``, or the followers'
    ``platoon.input_min_mps2`` when that key is 0 (its default, "the same")."""
    value = float(scenario.leader.input_min_mps2)
    return value if value != 0.0 else float(scenario.platoon.input_min_mps2)


def make_leader(scenario, reference) -> LeaderMPC:
    """The leader's MPC from a :class:`~cosim.config.Scenario` and its reference profile.

    Its input bound is :func:`leader_input_min_mps2` (also its comfort bound t_s u_min and the
    input of a failed tick); its acceleration bounds stay ``platoon.accel_*_mps2``. With
    t_s f = 1 the model's a(k+1) = u(k), so a bound below ``platoon.accel_min_mps2`` brakes
    no harder than a_min.
    """
    pl, lc = scenario.platoon, scenario.leader.mpc
    params = LeaderMPCParams(horizon_steps=scenario.controller.horizon_steps,
                             step_s=scenario.timing.control_period_s,
                             driveline_bandwidth_per_s=pl.driveline_bandwidth_per_s,
                             speed_weight=lc.speed_weight, accel_weight=lc.accel_weight,
                             accel_min_mps2=pl.accel_min_mps2, accel_max_mps2=pl.accel_max_mps2,
                             input_min_mps2=leader_input_min_mps2(scenario),
                             input_max_mps2=pl.input_max_mps2, speed_max_mps=pl.speed_max_mps)
    return LeaderMPC(params, reference)
