"""Benchmark of the follower MIQP solvers: our branch-and-bound vs what a user would pick.

Workload: one set of follower MIQPs (a directory of ``.npz`` exports, or, by default, a
realistic set generated here: a predecessor braking at -4 m/s^2 from 27 m/s, GP-like forecast
std growing over the horizon 0.1..1.5 m/s, gaps near and below the emergency-braking
threshold, standstill, fresh plans vs GP beliefs, r = 1 and r = 9; events active in most).
Every solver runs in this one process, each the way it is best used:

* ``ours-piqp`` / ``ours-daqp``: the controller's path, one persistent
  :class:`~cosim.solvers.BranchAndBound` per follower (vehicle, in-neighbours), the tick's
  data written into its preallocated problem (``FollowerMLD.update``, timed with the solve);
* ``ours-generic``: :func:`cosim.solvers.solve` on the exported matrices (setup and
  reformulation per instance);
* ``gurobipy``: one persistent model per export shape, built once, then per instance its
  bounds, right-hand sides, changed coefficients and objective updated;
* ``cvxpy``: one CVXPY problem with Parameters, compiled once, solved with the fastest MIQP
  solver CVXPY has (GUROBI if licensed, else SCIP);
* ``scip``: pyscipopt, a model built per instance from the matrices (SCIP has no cheap
  in-place update of a quadratic objective);
* ``enumerate``: brute force over every integer assignment, where there are few enough.

``scip`` and ``enumerate`` are the oracles of :mod:`cosim.solvers.reference` (the ones the tests
use); the gurobipy and CVXPY comparators live here.

Run ``python -m cosim.bench.mpc`` (``--help`` for options). ``cosim bench mpc -o replay=...``
runs the tick replay of closed-loop runs instead (:mod:`cosim.bench.replay`).
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cosim.control.base import Belief
from cosim.control.mld import FollowerMLD, MLDParams
from cosim.solvers import MIQP, NODE_SOLVERS, BranchAndBound, solve
from cosim.solvers.reference import enumerate_miqp, scip_available, scip_solve

__all__ = ["Case", "random_case", "build_mld", "apply_case", "case_to_arrays",
           "case_from_arrays", "generate_instances", "GurobiPersistent", "CvxpyParametric",
           "run_benchmark", "report_markdown", "main"]

_COMMAND = "python -m cosim.bench.mpc"


# ----------------------------------------------------------------------------------------------
# realistic instances
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """One tick of one follower: its id, in-neighbours, own state and beliefs."""

    vehicle: int
    in_neighbors: tuple[int, ...]
    x_m: float
    v_mps: float
    a_mps2: float
    u_prev_mps2: float
    beliefs: dict[int, Belief]


def _belief(sender: int, source: str, x0: float, v: np.ndarray, std: np.ndarray,
            ts: float) -> Belief:
    x = x0 + ts * np.r_[0.0, np.cumsum(v[:-1])]
    a = np.r_[np.diff(v) / ts, 0.0]
    return Belief.create(sender, source, 0.1 if source == "plan" else 0.3, x, v, std, a)


def random_case(rng: np.random.Generator, params: MLDParams | None = None, *,
                events: bool | None = None, r: int | None = None,
                vehicle: int | None = None, close: bool = False) -> Case:
    """Draw one realistic tick of a follower.

    Parameters
    ----------
    rng : numpy.random.Generator
        The only source of randomness.
    params : MLDParams, optional
        Horizon, step and spacing policy (default: the paper's).
    events : bool or None
        Force the reference predecessor's belief to be a GP forecast (True) or a fresh plan
        (False); None: a GP forecast with probability 0.7.
    r : int or None
        Look-ahead depth (1 or 9, equally likely, when None).
    vehicle : int or None
        The ego's id (1..9 when None).
    close : bool
        The immediate predecessor close ahead (gap 0.02..1.2 m plus up to 0.1 s of the ego's
        speed), up to 4 m/s slower or 2 m/s faster: the gap rows, the terminal row and the EB
        mode below the guard are live within a short horizon. Off: the default set (the
        random stream is the same as without the option).
    """
    params = params if params is not None else MLDParams()
    N, ts = params.horizon_steps, params.step_s
    tau, ds, lv = params.headway_s, params.standstill_m, params.length_m
    n = int(vehicle if vehicle is not None else rng.integers(1, 10))
    r = int(r if r is not None else rng.choice([1, 9]))
    kind = rng.choice(["cruise", "braking", "slow", "standstill", "eb"],
                      p=[0.2, 0.35, 0.15, 0.1, 0.2])
    if kind == "cruise":
        v0, a0 = 27.0 + rng.normal(0.0, 0.5), rng.normal(0.0, 0.3)
        decel = float(rng.choice([0.0, -4.0], p=[0.6, 0.4]))
    elif kind == "braking":
        v0, a0, decel = rng.uniform(2.0, 27.0), rng.uniform(-4.0, -1.0), -4.0
    elif kind == "slow":
        v0, a0 = rng.uniform(0.0, 3.0), rng.uniform(-2.0, 0.5)
        decel = float(rng.choice([0.0, -4.0]))
    elif kind == "standstill":
        v0, a0, decel = 0.0, 0.0, -4.0
    else:
        v0, a0, decel = rng.uniform(5.0, 27.0), rng.uniform(-4.0, 0.0), -4.0
    v0 = float(min(max(v0, 0.0), params.speed_max_mps))
    a0 = float(max(a0, -v0 / ts))
    u_prev = float(np.clip(a0 + rng.normal(0.0, 0.3), params.input_min_mps2,
                           params.input_max_mps2))
    if kind == "eb":
        gap_err = rng.uniform(-3.0, 0.0)
    elif kind == "standstill":
        gap_err = rng.uniform(-1.0, 0.5)
    else:
        gap_err = rng.choice([rng.uniform(-1.0, 0.0), rng.uniform(-0.5, 2.0)])
    if events is None:
        events = bool(rng.random() < 0.7)
    x_ego = float(rng.uniform(0.0, 1000.0))
    beliefs: dict[int, Belief] = {}
    k = np.arange(N + 1)
    x_ahead, v_ahead = x_ego, v0
    for j in range(n - 1, max(-1, n - r - 1), -1):
        vj0 = max(0.0, v_ahead + rng.normal(0.0, 0.7) + (0.5 if kind == "eb" else 0.0))
        if kind == "standstill":
            vj0 = 0.0
        gap = tau * v_ahead + ds + (gap_err if j == n - 1 else rng.normal(0.0, 0.5))
        if close and j == n - 1:  # extra draws only in this mode
            gap = float(rng.uniform(0.02, 1.2) + rng.uniform(0.0, 0.1) * v_ahead)
            vj0 = max(0.0, v_ahead + float(rng.uniform(-4.0, 2.0)))
        x_ahead = x_ahead + lv + max(gap, 0.3)
        v = np.maximum(vj0 + decel * ts * k, 0.0)
        if j == n - 1 and events:
            std = np.linspace(0.1, 1.5, N + 1) * rng.uniform(0.5, 1.0)
            src = "gp"
        else:
            std, src = np.zeros(N + 1), "plan"
        beliefs[j] = _belief(j, src, x_ahead, v, std, ts)
        v_ahead = vj0
    return Case(vehicle=n, in_neighbors=tuple(range(max(0, n - r), n)), x_m=x_ego, v_mps=v0,
                a_mps2=a0, u_prev_mps2=u_prev, beliefs=beliefs)


def build_mld(case: Case, params: MLDParams, cache: dict | None = None) -> FollowerMLD:
    """The (cached) :class:`FollowerMLD` of a case's vehicle and in-neighbours."""
    key = (case.vehicle, case.in_neighbors, params)
    if cache is not None and key in cache:
        return cache[key]
    mld = FollowerMLD(case.vehicle, case.in_neighbors, params)
    if cache is not None:
        cache[key] = mld
    return mld


def apply_case(mld: FollowerMLD, case: Case, presolve: bool = True) -> Any:
    """Write a case into its MLD; returns the :class:`~cosim.control.mld.TickData`."""
    return mld.update(case.v_mps, case.a_mps2, case.u_prev_mps2, case.x_m, case.beliefs,
                      presolve=presolve)


def case_to_arrays(case: Case) -> dict[str, np.ndarray]:
    """The case as ``case_*`` arrays (stored in an export's extras)."""
    ids = sorted(case.beliefs)
    src = {"plan": 0, "gp": 1, "hold": 2, "none": 3}
    return {
        "case_ego": np.array([case.vehicle, case.x_m, case.v_mps, case.a_mps2,
                              case.u_prev_mps2]),
        "case_in_neighbors": np.array(case.in_neighbors, dtype=np.int64),
        "case_belief_ids": np.array(ids, dtype=np.int64),
        "case_belief_meta": np.array([[src[case.beliefs[i].source], case.beliefs[i].age_s]
                                      for i in ids]).reshape(len(ids), 2),
        "case_belief_x": np.array([case.beliefs[i].x_m for i in ids]),
        "case_belief_v": np.array([case.beliefs[i].v_mps for i in ids]),
        "case_belief_std": np.array([case.beliefs[i].v_std_mps for i in ids]),
        "case_belief_a": np.array([case.beliefs[i].a_mps2 for i in ids]),
    }


def case_from_arrays(ex: dict[str, np.ndarray]) -> Case | None:
    """Inverse of :func:`case_to_arrays` (None when the arrays are absent)."""
    if "case_ego" not in ex:
        return None
    names = ("plan", "gp", "hold", "none")
    ego = ex["case_ego"]
    beliefs = {}
    for row, i in enumerate(ex["case_belief_ids"]):
        meta = ex["case_belief_meta"][row]
        beliefs[int(i)] = Belief.create(int(i), names[int(meta[0])], float(meta[1]),
                                        ex["case_belief_x"][row], ex["case_belief_v"][row],
                                        ex["case_belief_std"][row], ex["case_belief_a"][row])
    return Case(vehicle=int(ego[0]), in_neighbors=tuple(int(i) for i in
                                                      ex["case_in_neighbors"]),
                x_m=float(ego[1]), v_mps=float(ego[2]), a_mps2=float(ego[3]),
                u_prev_mps2=float(ego[4]), beliefs=beliefs)


def generate_instances(count: int, seed: int = 0, params: MLDParams | None = None,
                       events_share: float = 0.7,
                       close_share: float = 0.0) -> list[tuple[Case, MIQP]]:
    """A realistic set of (case, export) pairs (see :func:`random_case`; a share
    ``close_share`` of them with ``close=True``, drawn only when it is positive)."""
    params = params if params is not None else MLDParams()
    rng = np.random.default_rng(seed)
    cache: dict = {}
    out = []
    for _ in range(count):
        events = bool(rng.random() < events_share)
        close = bool(close_share > 0.0 and rng.random() < close_share)
        case = random_case(rng, params, events=events, close=close)
        mld = build_mld(case, params, cache)
        apply_case(mld, case)
        miqp = mld.export()
        miqp.extras.update(case_to_arrays(case))
        out.append((case, miqp))
    return out


# ----------------------------------------------------------------------------------------------
# comparators (the reference solvers, enumeration and SCIP, live in cosim.solvers.reference)
# ----------------------------------------------------------------------------------------------


class GurobiPersistent:
    """A gurobipy model built once for an export shape, updated in place per instance.

    Per instance: variable bounds, right-hand sides, the changed constraint coefficients
    (``chgCoeff``) and the objective (``setMObjective``). With ``tight`` the tolerances are
    tightened (MIPGap 1e-9, feasibility and integrality 1e-9), otherwise Gurobi's defaults
    (MIPGap 1e-4); one thread.
    """

    def __init__(self, miqp: MIQP, tight: bool = True):
        import gurobipy as gp

        self._gp = gp
        self.env = gp.Env(params={"OutputFlag": 0})
        m = gp.Model(env=self.env)
        if tight:
            m.Params.MIPGap = 1e-9
            m.Params.MIPGapAbs = 1e-9
            m.Params.FeasibilityTol = 1e-9
            m.Params.IntFeasTol = 1e-9
            m.Params.OptimalityTol = 1e-9
        m.Params.Threads = 1
        n = miqp.n
        vtype = np.array([gp.GRB.CONTINUOUS] * n)
        vtype[np.asarray(miqp.integer, dtype=np.int64)] = gp.GRB.BINARY
        self.x = m.addMVar(n, lb=-gp.GRB.INFINITY, ub=gp.GRB.INFINITY, vtype=vtype)
        self.G = np.array(miqp.G, copy=True)
        self.A = np.array(miqp.A_eq, copy=True)
        self.cg = m.addMConstr(self.G, self.x, "<", self._rhs(miqp.h))
        self.ce = m.addMConstr(self.A, self.x, "=", miqp.b_eq)
        self.model = m
        self.shape = (n, miqp.G.shape[0], miqp.A_eq.shape[0])
        self._vars = self.x.tolist()
        self._cons_g = self.cg.tolist()
        self._cons_e = self.ce.tolist()
        m.update()

    def _rhs(self, h: np.ndarray) -> np.ndarray:
        return np.where(np.isfinite(h), h, self._gp.GRB.INFINITY)

    def solve(self, miqp: MIQP) -> dict[str, Any]:
        """Update the model to ``miqp`` and optimise it."""
        gp = self._gp
        t0 = time.perf_counter()
        m = self.model
        inf = gp.GRB.INFINITY
        self.x.setAttr("LB", np.where(np.isfinite(miqp.lb), miqp.lb, -inf))
        self.x.setAttr("UB", np.where(np.isfinite(miqp.ub), miqp.ub, inf))
        self.cg.setAttr("RHS", self._rhs(miqp.h))
        self.ce.setAttr("RHS", miqp.b_eq)
        for M, old, cons in ((miqp.G, self.G, self._cons_g), (miqp.A_eq, self.A, self._cons_e)):
            rr, cc = np.nonzero(M != old)
            for r, j in zip(rr.tolist(), cc.tolist(), strict=True):
                m.chgCoeff(cons[r], self._vars[j], float(M[r, j]))
            old[rr, cc] = M[rr, cc]
        m.setMObjective(0.5 * miqp.P, miqp.c, 0.0, sense=gp.GRB.MINIMIZE)
        m.optimize()
        st = m.Status
        out: dict[str, Any] = {"status": {2: "optimal", 3: "infeasible"}.get(st, str(st)),
                               "x": None, "objective": math.inf,
                               "nodes": int(m.NodeCount) if st == 2 else 0}
        if st == 2:
            x = np.array(self.x.X)
            out["x"] = x
            out["objective"] = miqp.objective(x)
        out["time_s"] = time.perf_counter() - t0
        return out


class CvxpyParametric:
    """One CVXPY problem with Parameters for an export shape, compiled once (DPP).

    ``0.5 x'Px`` is written ``0.5 ||L x||^2`` with the parameter ``L`` a square root of ``P``
    (the product of a parameter and a variable keeps the problem DPP).
    """

    def __init__(self, miqp: MIQP, solver: str | None = None):
        import cvxpy as cp

        self._cp = cp
        n = miqp.n
        ints = np.asarray(miqp.integer, dtype=np.int64)
        cont = np.setdiff1d(np.arange(n), ints)
        self.xc = cp.Variable(cont.size)
        self.xi = cp.Variable(ints.size, boolean=True)
        Sc = np.zeros((n, cont.size))
        Sc[cont, np.arange(cont.size)] = 1.0
        Si = np.zeros((n, ints.size))
        Si[ints, np.arange(ints.size)] = 1.0
        x = Sc @ self.xc + Si @ self.xi
        # the quadratic part lives on the variables outside the event groups (the one-hot
        # events have no quadratic cost): a smaller square root keeps the model small enough
        # for a size-limited solver licence
        if "event_groups" in miqp.extras:
            quad = np.setdiff1d(np.arange(n), np.asarray(miqp.extras["event_groups"]).ravel())
        else:
            quad = np.flatnonzero(np.any(miqp.P != 0.0, axis=0))
        self._quad = quad
        Sq = np.zeros((quad.size, n))
        Sq[np.arange(quad.size), quad] = 1.0
        self.L = cp.Parameter((quad.size, quad.size))
        self.c = cp.Parameter(n)
        self.G = cp.Parameter(miqp.G.shape)
        self.h = cp.Parameter(miqp.G.shape[0])
        self.A = cp.Parameter(miqp.A_eq.shape)
        self.b = cp.Parameter(miqp.A_eq.shape[0])
        self.lb = cp.Parameter(n)
        self.ub = cp.Parameter(n)
        cons = [self.G @ x <= self.h, self.A @ x == self.b, x >= self.lb, x <= self.ub]
        self.problem = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(self.L @ (Sq @ x))
                                              + self.c @ x), cons)
        self._x = x
        self._Sc, self._Si, self._cont, self._ints = Sc, Si, cont, ints
        installed = cp.installed_solvers()
        self.solver = solver or next((s for s in ("GUROBI", "SCIP") if s in installed), None)
        self.shape = (n, miqp.G.shape[0], miqp.A_eq.shape[0])
        self.opts: dict[str, Any] = {}
        if self.solver == "GUROBI":
            self.opts = {"MIPGap": 1e-9, "MIPGapAbs": 1e-9, "FeasibilityTol": 1e-9,
                         "IntFeasTol": 1e-9, "OptimalityTol": 1e-9, "Threads": 1}
        elif self.solver == "SCIP":
            self.opts = {"scip_params": {"limits/gap": 1e-10, "numerics/feastol": 1e-9}}

    def solve(self, miqp: MIQP) -> dict[str, Any]:
        """Set the parameters to ``miqp`` and solve."""
        t0 = time.perf_counter()
        q = self._quad
        Pq = miqp.P[np.ix_(q, q)]
        outside = np.ones(miqp.n, dtype=bool)
        outside[q] = False
        if np.any(miqp.P[outside] != 0.0):
            raise ValueError("quadratic cost outside the variables this problem was built for")
        w, V = np.linalg.eigh(Pq)
        self.L.value = (V * np.sqrt(np.maximum(w, 0.0))).T
        self.c.value = miqp.c
        big = 1e20
        self.G.value = miqp.G
        self.h.value = np.minimum(miqp.h, big)
        self.A.value = miqp.A_eq
        self.b.value = miqp.b_eq
        self.lb.value = np.maximum(miqp.lb, -big)
        self.ub.value = np.minimum(miqp.ub, big)
        self.problem.solve(solver=self.solver, warm_start=False, **self.opts)
        st = self.problem.status
        out: dict[str, Any] = {"status": st, "x": None, "objective": math.inf}
        if st in ("optimal", "optimal_inaccurate"):
            x = np.zeros(miqp.n)
            x[self._cont] = self.xc.value
            x[self._ints] = self.xi.value
            out["x"] = x
            out["objective"] = miqp.objective(x)
            out["status"] = "optimal"
        out["time_s"] = time.perf_counter() - t0
        return out


# ----------------------------------------------------------------------------------------------
# the benchmark
# ----------------------------------------------------------------------------------------------


def _load_dir(path: Path) -> list[tuple[Case | None, MIQP]]:
    files = sorted(path.glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"{path}: no .npz instances")
    out = []
    for f in files:
        miqp = MIQP.load(f)
        out.append((case_from_arrays(miqp.extras), miqp))
    return out


def _replay(text: str, shadow: str | None, quick: bool) -> dict[str, Any]:
    """The tick replay of the runs in ``text`` (see :func:`run_benchmark`)."""
    from cosim.bench.replay import replay_run
    from cosim.config import Scenario, parse_override

    runs = []
    for spec in text.split("|"):
        ov = dict(parse_override(t.strip()) for t in spec.split(";") if t.strip())
        sc = Scenario().with_overrides(ov)
        if quick and sc.duration_s > 10.0:
            sc = sc.with_overrides({"duration_s": 10.0})
        runs.append({"overrides": ov, "duration_s": sc.duration_s,
                     **replay_run(sc, shadow=shadow)})
    return {"replay": runs,
            "machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                        "processor": platform.processor() or platform.machine()}}


def _replay_markdown(result: dict[str, Any]) -> str:
    lines = ["## Tick replay: every follower tick also solved by a shadow branch-and-bound", "",
             "Each run's follower ticks solved again, right after the tick, by a twin of the "
             "controller's branch-and-bound with the other node solver, kept alive over the "
             "run on the same data (`cosim.bench.replay`). Machine: "
             f"{result['machine']['platform']}, Python {result['machine']['python']}.", "",
             "| run | node solvers (run / shadow) | ticks | both optimal | max rel. objective "
             "diff (vehicle, tick) | status disagreements | node-limit ticks (run / shadow) "
             "| wall s |", "|---|---|---|---|---|---|---|---|"]
    for r in result["replay"]:
        run = ", ".join(f"{k} = {v}" for k, v in r["overrides"].items()) or "defaults"
        ns = " / ".join(r["node_solvers"]) if r["node_solvers"] else "-"
        where = f" ({r['worst'][0]}, {r['worst'][1]})" if r["worst"] else ""
        lines.append(f"| {run} ({r['duration_s']:g} s) | {ns} | {r['ticks']} | "
                     f"{r['compared']} | {r['max_rel_diff']:.1e}{where} | "
                     f"{r['status_disagreements']} | {r['node_limit_ticks']} / "
                     f"{r['shadow_node_limit_ticks']} | {r['wall_s']:.1f} |")
    lines.append("")
    for r in result["replay"]:
        for d in r["disagreements"]:
            lines.append(f"- vehicle {d['vehicle']}, tick {d['tick']}: {d['status']} "
                         f"({d['objective']:.9g}) vs shadow {d['shadow_status']} "
                         f"({d['shadow_objective']:.9g})")
        if r["no_result"]:
            lines.append(f"- {r['no_result']} ticks whose solve raised (not compared)")
        run = ", ".join(f"{k} = {v}" for k, v in r["overrides"].items()) or "defaults"
        c = r.get("run_counts")
        if c:
            lines.append(f"- {run}: {c['nodes']} nodes, {c['qp_solves']} QP solves, "
                         f"{c['rechecks']} PIQP re-checks, {c['proofs']} infeasibility "
                         f"proofs, {c['renewals']} renewals")
        a = r.get("node_audit")
        if a:
            per_root = a["root_iterations"] / max(a["roots"], 1)
            per_child = a["child_iterations"] / max(a["children"], 1)
            lines.append(f"- {run}, node audit: {a['nodes']} node answers, max rel. "
                         f"difference {a['max_rel_diff']:.1e}, {a['disagreements']} verdict "
                         f"disagreements, {a['piqp_failed']} PIQP failures; iterations "
                         f"{per_root:.1f} per root ({a['roots']}), {per_child:.1f} per further "
                         f"node ({a['children']}); {r['twin_mismatches']} twin mismatches")
    lines += ["", "Relative differences are |f_shadow - f_run| / max(1, |f_run|) on the ticks "
              "both solved to optimality. The node audit: a twin with the run's node solver "
              "(its tick results equal the run's unless counted as twin mismatches) has every "
              "node answer it takes without PIQP solved by PIQP too.", ""]
    return "\n".join(lines)


def _stats(times_s: list[float]) -> dict[str, float]:
    t = np.array(times_s) * 1e3
    if t.size == 0:
        return {"median_ms": math.nan, "p95_ms": math.nan, "max_ms": math.nan}
    return {"median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "max_ms": float(t.max())}


def run_benchmark(instances_dir: str | Path | None = None, *, count: int | str = 300,
                  seed: int | str = 0,
                  solvers: tuple[str, ...] | str = ("ours-piqp", "ours-daqp", "ours-generic",
                                                    "gurobipy", "gurobipy-default", "cvxpy",
                                                    "scip", "enumerate"),
                  max_enumeration: int | str = 5000, save_dir: str | Path | None = None,
                  params: MLDParams | None = None, warm_passes: int | str = 1,
                  scip_time_limit_s: float | str = 20.0, quick: bool = False,
                  replay: str = "", shadow: str = "") -> dict[str, Any]:
    """Run every solver on one instance set and collect timings and disagreements (or, with
    ``replay``, the tick replay of closed-loop runs instead).

    Numbers may be given as strings (``cosim bench mpc -o count=50``), ``solvers`` as a
    comma-separated string.

    Parameters
    ----------
    instances_dir : path, optional
        Directory of ``.npz`` exports; default: generate ``count`` realistic instances.
    count, seed : int
        Size and seed of the generated set.
    solvers : tuple of str or str
        Which solvers to run (unavailable ones are skipped with a reason).
    max_enumeration : int
        Brute force only on instances with at most this many integer assignments.
    save_dir : path, optional
        Write the generated instances there as ``.npz`` (with their case data).
    params : MLDParams, optional
        Parameters of the generated instances (default: the paper's).
    warm_passes : int
        Untimed passes of our persistent solvers first (fills their structure caches, as a
        run of the simulator does after its first ticks).
    scip_time_limit_s : float
        SCIP's time limit per instance (SCIP runs with gap 1e-7 and its default feasibility
        tolerance 1e-6; tighter settings made it stall on some instances).
    quick : bool
        At most 30 generated instances and SCIP's time limit at most 5 s (``cosim bench mpc
        --quick``); with ``replay``, runs of at most 10 s.
    replay : str
        Closed-loop runs to replay instead (:mod:`cosim.bench.replay`): each a ``;``-separated
        list of scenario overrides (``channel.per=0.6;topology.r=9``), runs separated by
        ``|`` (``cosim bench mpc -o "replay=channel.per=0.6;topology.r=9|channel.per=0"``).
        Every other option is then ignored.
    shadow : str
        The replay's shadow node solver (default: the first installed one other than the
        run's).

    Returns
    -------
    dict
        ``instances`` (count, with events), per solver ``times`` statistics (all instances and
        events-only), ``nodes`` statistics, ``max_rel_diff`` vs ours-piqp, skip reasons, and
        the machine description. With ``replay``: ``replay``, one
        :func:`cosim.bench.replay.replay_run` summary per run (with its ``overrides``).
    """
    if replay:
        return _replay(replay, shadow or None, quick)
    params = params if params is not None else MLDParams()
    count, seed, max_enumeration = int(count), int(seed), int(max_enumeration)
    warm_passes, scip_time_limit_s = int(warm_passes), float(scip_time_limit_s)
    if isinstance(solvers, str):
        solvers = tuple(name for name in solvers.split(",") if name)
    if quick:
        count, scip_time_limit_s = min(count, 30), min(scip_time_limit_s, 5.0)
    if instances_dir is not None:
        inst = _load_dir(Path(instances_dir))
        source = str(instances_dir)
    else:
        inst = generate_instances(count, seed, params)
        source = f"generated: {count} instances, seed {seed}"
    if save_dir is not None:
        sd = Path(save_dir)
        sd.mkdir(parents=True, exist_ok=True)
        for i, (_, miqp) in enumerate(inst):
            miqp.save(sd / f"instance_{i:04d}.npz")
    events = np.array([bool(np.any(m.ub[np.asarray(m.extras["event_groups"]).ravel()]
                                   > m.lb[np.asarray(m.extras["event_groups"]).ravel()]))
                       if "event_groups" in m.extras else False for _, m in inst])
    results: dict[str, dict[str, Any]] = {}
    skipped: dict[str, str] = {}

    def record(name: str, outs: list[dict[str, Any] | None]) -> None:
        results[name] = {"outs": outs}

    for name in solvers:
        outs: list[dict[str, Any] | None] = [None] * len(inst)
        try:
            if name in ("ours-piqp", "ours-daqp"):
                ns = name.split("-")[1]
                if not NODE_SOLVERS[ns].available():
                    skipped[name] = f"{ns} not installed"
                    continue
                if any(c is None for c, _ in inst):
                    skipped[name] = "instances carry no case data (use ours-generic)"
                    continue
                cache: dict = {}
                solvers_bb: dict[int, BranchAndBound] = {}
                for p in range(warm_passes + 1):
                    for i, (case, _) in enumerate(inst):
                        mld = build_mld(case, params, cache)
                        bb = solvers_bb.get(id(mld))
                        if bb is None:
                            bb = solvers_bb[id(mld)] = BranchAndBound(mld.qp, node_solver=ns)
                        t0 = time.perf_counter()
                        apply_case(mld, case)
                        t1 = time.perf_counter()
                        res = bb.solve()
                        t2 = time.perf_counter()
                        if p == warm_passes:
                            x = mld.to_export(res.x) if res.x is not None else None
                            outs[i] = {"status": res.status, "time_s": t2 - t1,
                                       "update_s": t1 - t0, "nodes": res.nodes,
                                       "objective": (inst[i][1].objective(x) if x is not None
                                                     else math.inf)}
            elif name == "ours-generic":
                for i, (_, miqp) in enumerate(inst):
                    res = solve(miqp)
                    outs[i] = {"status": res.status, "time_s": res.time_s, "nodes": res.nodes,
                               "objective": res.objective}
            elif name in ("gurobipy", "gurobipy-default"):
                models: dict[tuple, GurobiPersistent] = {}
                for i, (_, miqp) in enumerate(inst):
                    key = (miqp.n, miqp.G.shape[0], miqp.A_eq.shape[0])
                    if key not in models:
                        models[key] = GurobiPersistent(miqp, tight=name == "gurobipy")
                        models[key].solve(miqp)  # first solve of a fresh model: untimed
                    outs[i] = models[key].solve(miqp)
            elif name == "cvxpy":
                probs: dict[tuple, CvxpyParametric] = {}
                for i, (_, miqp) in enumerate(inst):
                    key = (miqp.n, miqp.G.shape[0], miqp.A_eq.shape[0])
                    if key not in probs:
                        probs[key] = CvxpyParametric(miqp)
                        if probs[key].solver is None:
                            raise RuntimeError("no MIQP solver available to CVXPY")
                        probs[key].solve(miqp)  # compilation: untimed
                    outs[i] = probs[key].solve(miqp)
                results.setdefault("_meta", {})["cvxpy_solver"] = next(iter(probs.values())).solver
            elif name == "scip":
                if not scip_available():
                    skipped[name] = "pyscipopt not installed"
                    continue
                for i, (_, miqp) in enumerate(inst):
                    outs[i] = scip_solve(miqp, gap=1e-7, feastol=1e-6,
                                         time_limit_s=scip_time_limit_s)
            elif name == "enumerate":
                for i, (_, miqp) in enumerate(inst):
                    r = enumerate_miqp(miqp, max_enumeration)
                    if r["status"] != "too_large":
                        outs[i] = r
            else:
                skipped[name] = "unknown solver"
                continue
        except Exception as exc:  # a missing licence or package must not stop the benchmark
            skipped[name] = f"{type(exc).__name__}: {exc}"[:200]
            continue
        record(name, outs)

    meta = results.pop("_meta", {})
    ref = results.get("ours-piqp", results.get("ours-generic"))
    summary: dict[str, Any] = {}
    for name, r in results.items():
        outs = r["outs"]
        idx = [i for i, o in enumerate(outs) if o is not None]
        times = [outs[i]["time_s"] for i in idx]
        times_ev = [outs[i]["time_s"] for i in idx if events[i]]
        upd = [outs[i]["update_s"] for i in idx if "update_s" in outs[i]]
        both_ev = [outs[i]["time_s"] + outs[i]["update_s"] for i in idx
                   if events[i] and "update_s" in outs[i]]
        nodes = [outs[i].get("nodes", 0) for i in idx]
        diffs = []
        worst = None
        if ref is not None:
            for i in idx:
                ro = ref["outs"][i]
                if outs[i]["status"] != "optimal" or ro is None or ro["status"] != "optimal":
                    continue  # time limits etc. are counted in the statuses
                a, b = outs[i]["objective"], ro["objective"]
                d = abs(a - b) / max(1.0, abs(b)) if math.isfinite(a) and math.isfinite(b) \
                    else math.inf
                diffs.append(d)
                if worst is None or d > worst[1]:
                    worst = (i, d)
        statuses: dict[str, int] = {}
        for i in idx:
            statuses[outs[i]["status"]] = statuses.get(outs[i]["status"], 0) + 1
        summary[name] = {"solved": statuses.get("optimal", 0), "ran": len(idx),
                         "all": _stats(times), "events": _stats(times_ev),
                         "update": _stats(upd), "update_and_solve_events": _stats(both_ev),
                         "nodes_median": float(np.median(nodes)) if nodes else math.nan,
                         "nodes_p95": float(np.percentile(nodes, 95)) if nodes else math.nan,
                         "nodes_max": int(max(nodes)) if nodes else 0,
                         "max_rel_diff": max(diffs) if diffs else math.nan,
                         "worst_instance": worst[0] if worst else None, "statuses": statuses}
    return {"source": source, "instances": len(inst), "with_events": int(events.sum()),
            "summary": summary, "skipped": skipped, "meta": meta,
            "machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                        "processor": platform.processor() or platform.machine()}}


_LABELS = {
    "ours-piqp": "ours, B&B + PIQP nodes (persistent; solve only)",
    "ours-daqp": "ours, B&B + DAQP nodes, PIQP confirms infeasibility (solve only)",
    "ours-generic": "ours, `bnb.solve` on the exported matrices (setup per instance)",
    "gurobipy": "gurobipy, persistent model updated per instance (tolerances 1e-9)",
    "gurobipy-default": "gurobipy, persistent model, Gurobi's default tolerances",
    "cvxpy": "CVXPY, Parameters compiled once",
    "scip": "SCIP (pyscipopt), model built per instance (gap 1e-7)",
    "enumerate": "brute-force enumeration (PIQP per assignment), small instances only",
}


def report_markdown(result: dict[str, Any], command: str = _COMMAND) -> str:
    """The benchmark (or the tick replay) as a markdown section."""
    if "replay" in result:
        return _replay_markdown(result)
    s = result["summary"]
    lines = ["## Follower MIQP: our branch-and-bound vs the alternatives", "",
             f"Instances: {result['instances']} ({result['with_events']} with events active); "
             f"{result['source']}. Machine: {result['machine']['platform']}, Python "
             f"{result['machine']['python']}. One process, sequential.", "",
             f"Produced by `{command}`.", "",
             "| solver | optimal / run | median ms | p95 ms | max ms | median ms (events) | "
             "p95 ms (events) | nodes median / p95 / max | max rel. objective diff vs ours |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, r in s.items():
        label = _LABELS.get(name, name)
        if name == "cvxpy" and result.get("meta", {}).get("cvxpy_solver"):
            label += f" ({result['meta']['cvxpy_solver']})"
        lines.append(
            f"| {label} | {r['solved']} / {r['ran']} | {r['all']['median_ms']:.3f} | "
            f"{r['all']['p95_ms']:.3f} | {r['all']['max_ms']:.2f} | "
            f"{r['events']['median_ms']:.3f} | {r['events']['p95_ms']:.3f} | "
            f"{r['nodes_median']:.0f} / {r['nodes_p95']:.0f} / {r['nodes_max']} | "
            f"{r['max_rel_diff']:.1e} |")
    lines.append("")
    for name, r in s.items():
        other = {k: v for k, v in r["statuses"].items() if k != "optimal"}
        if other:
            lines.append(f"- {name}: not optimal: {other} (left out of the objective "
                         "comparison)")
    for ours in ("ours-piqp", "ours-daqp"):
        if ours in s and not math.isnan(s[ours]["update"]["median_ms"]):
            u, b = s[ours]["update"], s[ours]["update_and_solve_events"]
            lines.append(f"- {ours}: writing the tick's data into the MIQP (FollowerMLD.update) "
                         f"median {u['median_ms']:.3f} ms, p95 {u['p95_ms']:.3f} ms; update + "
                         f"solve on instances with events median {b['median_ms']:.3f} ms, p95 "
                         f"{b['p95_ms']:.3f} ms")
    lines.append("")
    base = s.get("ours-daqp") or s.get("ours-piqp")
    for ours in ("ours-piqp", "ours-daqp"):
        if ours not in s:
            continue
        for other in ("gurobipy", "gurobipy-default", "cvxpy", "scip"):
            if other in s:
                ratio = s[other]["all"]["median_ms"] / s[ours]["all"]["median_ms"]
                ratio_ev = s[other]["events"]["median_ms"] / s[ours]["events"]["median_ms"]
                lines.append(f"- median speed-up of {ours} over {other}: {ratio:.1f}x "
                             f"(events only: {ratio_ev:.1f}x)")
    if base is None:
        lines.append("- (our persistent solvers were not run)")
    if result["skipped"]:
        lines.append("")
        for k, v in result["skipped"].items():
            lines.append(f"- skipped {k}: {v}")
    lines += ["", "Relative objective differences are |f - f_ours| / max(1, |f_ours|) of the "
              "export's objective at each solver's point. Times are wall times per instance: "
              "for ours the branch-and-bound solve of the MIQP already written into the "
              "persistent problem (the update is listed separately above), for the others "
              "their per-instance update or build plus solve.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command line: run the benchmark, print (and optionally write) the markdown."""
    ap = argparse.ArgumentParser(prog="python -m cosim.bench.mpc", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--instances", default=None, help="directory of .npz exports")
    ap.add_argument("--count", type=int, default=300, help="generated instances")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solvers", default="ours-piqp,ours-daqp,ours-generic,gurobipy,"
                    "gurobipy-default,cvxpy,scip,enumerate", help="comma-separated list")
    ap.add_argument("--save", default=None, help="write the generated instances here")
    ap.add_argument("--out", default=None, help="write the markdown section here")
    argv = list(sys.argv[1:] if argv is None else argv)
    args = ap.parse_args(argv)
    cmd = _COMMAND + (" " + " ".join(argv) if argv else "")
    result = run_benchmark(args.instances, count=args.count, seed=args.seed,
                           solvers=tuple(s for s in args.solvers.split(",") if s),
                           save_dir=args.save)
    md = report_markdown(result, command=cmd)
    print(md)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(md)
    return result


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1:])
