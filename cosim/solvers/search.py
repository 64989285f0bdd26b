"""The best-first branch-and-bound search on one (reduced) node problem.

Best-first on the parent's bound (ties: deeper first), pruning at ``bound >= incumbent -
(abs_gap + rel_gap |incumbent|)``, a node limit. Branching by variable bounds: ``x <= floor`` /
``x >= ceil`` for integers, ``e <= c_j`` / ``e >= c_{j+1}`` for an event deviation between two
grid points. At every node the relaxation's solution is rounded (integers rounded, event
deviations snapped to the grid, their epigraph variables set to the exact cell cost) and
cost-free binaries are greedily flipped to repair violated rows; if that point satisfies every
constraint it is an incumbent (no extra QP), and it closes the node when it costs no more than
the node's bound. A child carries its parent's warm start for the node solver (DAQP: the
parent's final active set).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from .nodes import FAILED, INFEASIBLE, OK, NodeAudit, RefereedNodes
from .problem import BnBResult, NodeProblem
from .propagate import BoundPropagation

__all__ = ["Search"]

_INF = math.inf


@dataclass(frozen=True, slots=True)
class _Rounding:
    """A node's relaxation solution rounded (and repaired) by :meth:`Search._candidate`.

    Parameters
    ----------
    point : ndarray or None
        The rounded point, if it satisfies every constraint.
    violated : ndarray of bool or None
        The inequality rows the rounded (repaired) point violates; None when it satisfies them.
    """

    point: np.ndarray | None
    violated: np.ndarray | None


class _TickData:
    """What rounding and branching need of one tick's data, prepared when the search first
    branches (a tick with nothing to branch on solves one QP and needs none of it).

    Parameters
    ----------
    problem : NodeProblem
        The problem, with this tick's data.
    integer : ndarray of int
        Its integer columns.
    feas_tol : float
        The feasibility tolerance of a row.

    Attributes
    ----------
    hu_tol, hl_tol : ndarray
        The row bounds widened by the feasibility tolerance (scaled by ``1 + |bound|``).
    """

    __slots__ = ("problem", "integer", "hu_tol", "hl_tol", "_free_bin", "_columns")

    def __init__(self, problem: NodeProblem, integer: np.ndarray, feas_tol: float):
        self.problem = problem
        self.integer = integer
        with np.errstate(invalid="ignore"):
            self.hu_tol = problem.hu + feas_tol * (1.0 + np.abs(problem.hu))
            self.hl_tol = problem.hl - feas_tol * (1.0 + np.abs(problem.hl))
        self._free_bin: np.ndarray | None = None
        self._columns: dict[bytes, np.ndarray] = {}

    def free_binaries(self) -> np.ndarray:
        """The cost-free binaries: integers in [0, 1] without cost (their value is free for a
        given rest of the point). Found on first use: only a rounded point that violates a
        row, or an event node that rounding did not close, asks for them."""
        if self._free_bin is None:
            p, ints = self.problem, self.integer
            binary = (p.lb[ints] >= 0.0) & (p.ub[ints] <= 1.0)
            nocost = (p.c[ints] == 0.0) & ~(p.P[:, ints] != 0.0).any(axis=0)
            self._free_bin = ints[binary & nocost]
        return self._free_bin

    def columns(self, cand: np.ndarray) -> np.ndarray:
        """``G[:, cand]``, gathered once per candidate set."""
        key = cand.tobytes()
        Gc = self._columns.get(key)
        if Gc is None:
            Gc = self._columns[key] = self.problem.G[:, cand]
        return Gc


class Search:
    """Best-first branch-and-bound on one node problem with persistent node solvers.

    Parameters
    ----------
    prob : NodeProblem
        The problem; its arrays may change between solves (call :meth:`refresh`).
    node_solver : str
        A key of :data:`cosim.solvers.nodes.NODE_SOLVERS`.
    eps : float
        PIQP's absolute tolerance.
    feas_tol : float
        Largest row violation of an incumbent (scaled by ``1 + |row bound|``).
    rel_gap, abs_gap : float
        The pruning gaps.
    branching : {"first", "most"}
        Which fractional integer to branch on.
    propagate : bool or "all"
        Bound propagation at the root (True) or at every node ("all").
    piqp_backend : {"dense", "sparse"}
        PIQP's backend.
    gap_rel : float
        Relative duality gap of PIQP solves that hit the iteration limit (0: not accepted;
        see :class:`cosim.solvers.nodes.PIQPNodes`).
    audit : NodeAudit, optional
        Audit the node answers taken without PIQP (see
        :class:`cosim.solvers.nodes.RefereedNodes`).
    """

    def __init__(self, prob: NodeProblem, node_solver: str, eps: float, feas_tol: float,
                 rel_gap: float, abs_gap: float, branching: str = "first",
                 propagate: bool | str = True, piqp_backend: str = "dense",
                 gap_rel: float = 0.0, audit: NodeAudit | None = None):
        self.problem = prob
        self.feas_tol = feas_tol
        self.int_tol = 1e-6
        self.branching = branching
        self.propagate = propagate
        self.rel_gap = rel_gap
        self.abs_gap = abs_gap
        self._nodes = RefereedNodes(prob, node_solver, eps=eps,
                                    sparse=piqp_backend == "sparse", gap_rel=gap_rel,
                                    feas_tol=feas_tol, audit=audit)
        self._int = np.asarray(prob.integer, dtype=np.int64)
        ev = prob.events
        self._ev = ev
        self._grid = None
        spacing = 0.0
        if ev is not None:
            self._grid = np.asarray(ev.grid, dtype=float)
            self._phi = ev.phi()
            spacing = self._spacing = float(np.min(np.diff(self._grid)))
            self._gi = np.arange(ev.e_index.size)
            self._mid = 0.5 * (self._grid[1:] + self._grid[:-1])
        # the columns to branch on, whose bounds propagation may tighten: integers and event
        # deviations
        J = np.r_[self._int, ev.e_index if ev is not None else np.empty(0, np.int64)]
        self._branch_cols = J
        self._propagation = BoundPropagation(prob, J, self._int.size, self._grid, spacing)

    def refresh(self) -> None:
        """The problem's arrays changed (a new tick): the node solvers and the bound
        propagation read them again when next needed."""
        self._propagation.invalidate()
        self._nodes.mark_stale()

    def _counts(self, since: dict[str, int] | None = None) -> dict[str, int]:
        """The node solvers' counters (``rechecks``, ``proofs``, ``renewals``: see
        :class:`~cosim.solvers.nodes.RefereedNodes`), since ``since`` if given."""
        nodes = self._nodes
        now = {"rechecks": nodes.rechecks, "proofs": nodes.proofs, "renewals": nodes.renewals}
        if since is None:
            return now
        return {k: v - since[k] for k, v in now.items()}

    # -- rounding and branching ------------------------------------------------------------

    def _candidate(self, z: np.ndarray, lb: np.ndarray, ub: np.ndarray, tick: _TickData,
                   snap_events: bool = True) -> _Rounding:
        """The relaxation solution rounded and repaired (``snap_events=False``: integers only,
        the event deviations as they are); its point is None unless it satisfies every
        constraint (the rows within ``tick``'s widened bounds)."""
        p = self.problem
        zr = z.copy()
        ints = self._int
        if ints.size:
            zr[ints] = z[ints].round()
        ev = self._ev
        if ev is not None and snap_events:
            j = self._mid.searchsorted(z[ev.e_index])  # the nearest grid point
            zr[ev.e_index] = self._grid[j]
            zr[ev.t_index] = self._phi[self._gi, j]
        # integers and events are rounded onto bounds that are integral / on the grid; the QP's
        # continuous values are within their bounds up to its tolerance: project them
        np.minimum(np.maximum(zr, lb, out=zr), ub, out=zr)
        hu_tol, hl_tol = tick.hu_tol, tick.hl_tol
        gz = p.G @ zr
        viol = np.maximum(gz - hu_tol, hl_tol - gz)
        # the total violation is positive exactly when some row is violated
        total = float(np.maximum(viol, 0.0).sum())
        if total > 0.0:
            cand = tick.free_binaries()
            cand = cand[lb[cand] < ub[cand]]
            if cand.size:
                gz, total = self._repair(zr, gz, total, cand, tick)
            if total > 0.0:
                return _Rounding(None, (gz > hu_tol) | (gz < hl_tol))
        if p.A is not None and p.A.shape[0]:
            if (np.abs(p.A @ zr - p.b) > self.feas_tol * (1.0 + np.abs(p.b))).any():
                return _Rounding(None, None)
        return _Rounding(zr, None)

    def _repair(self, zr: np.ndarray, gz: np.ndarray, total: float, cand: np.ndarray,
                tick: _TickData) -> tuple[np.ndarray, float]:
        """Greedy repair of a rounded point by flipping cost-free binaries (``zr`` changed in
        place): each step flips the one that lowers the total row violation most, until it is
        0 or no flip lowers it. Returns the row activities and total violation of the result."""
        Gc = tick.columns(cand)
        hu_t, hl_t = tick.hu_tol[:, None], tick.hl_tol[:, None]
        with np.errstate(invalid="ignore"):
            for _ in range(2 * cand.size):
                d = 1.0 - 2.0 * zr[cand]  # the flip of each candidate
                gn = gz[:, None] + Gc * d
                vn = (np.maximum(gn - hu_t, 0.0) + np.maximum(hl_t - gn, 0.0)).sum(axis=0)
                k = int(vn.argmin())
                if vn[k] >= total:
                    break
                zr[cand[k]] += d[k]
                gz = gn[:, k]
                total = float(vn[k])
                if total == 0.0:
                    break
        return gz, total

    def _select_event(self, z: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                      on_grid: float = 1e-9) -> tuple[int, float, float]:
        """The event deviation farthest from the grid: (index, left upper bound, right lower
        bound); index -1 if every free one is on it (within ``on_grid`` grid spacings)."""
        ev = self._ev
        ei = ev.e_index
        # the relaxation's values within the node's box (the QP meets its bounds up to its
        # tolerance): a value just below a grid point that is its lower bound would give a
        # left child with ub < lb and a right child with the parent's box
        e = np.minimum(np.maximum(z[ei], lb[ei]), ub[ei])
        g = self._grid
        d = np.abs(e[:, None] - g[None, :]).min(axis=1) / self._spacing
        d = np.where(lb[ei] < ub[ei], d, 0.0)
        j = int(np.argmax(d))
        if d[j] <= on_grid:
            return -1, 0.0, 0.0
        k = int(np.searchsorted(g, e[j]))  # g[k-1] < e <= g[k]
        k = min(max(k, 1), g.size - 1)
        return int(ei[j]), float(g[k - 1]), float(g[k])

    def _select(self, z: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                violated: np.ndarray | None) -> tuple[int, float, float]:
        """Branching variable (index, left upper bound, right lower bound); index -1: none.

        Integers first, the first fractional one in index order (for the follower MIQP: the
        earliest mode in the horizon, whose choice constrains the rest most), preferring those
        that enter a ``violated`` row (of the rounded point, :meth:`_candidate`); then the
        event deviation farthest from the grid.
        """
        frac = None
        ints = self._int
        if ints.size:
            zi = np.minimum(np.maximum(z[ints], lb[ints]), ub[ints])  # within the box, as events
            frac = np.abs(zi - zi.round())
            frac[lb[ints] >= ub[ints]] = 0.0  # fixed
            idx = (frac > self.int_tol).nonzero()[0]
            if idx.size > 1 and violated is not None and violated.any():
                # prefer the fractional integers that enter a row the rounded (repaired)
                # relaxation violates: the others can be read off the rest of the point
                enters = (self.problem.G[violated][:, ints[idx]] != 0.0).any(axis=0)
                if enters.any():
                    idx = idx[enters]
            if idx.size:
                j = int(idx[0]) if self.branching == "first" else int(idx[np.argmax(frac[idx])])
                fl = math.floor(zi[j])
                return int(ints[j]), fl, fl + 1.0
        if self._ev is not None:
            branch = self._select_event(z, lb, ub)
            if branch[0] >= 0:
                return branch
        if frac is not None:
            j = int(np.argmax(frac))
            if frac[j] > 1e-9:
                fl = math.floor(zi[j])
                return int(ints[j]), fl, fl + 1.0
        return -1, 0.0, 0.0

    # -- the search ------------------------------------------------------------------------

    def _single_qp(self, lb: np.ndarray, ub: np.ndarray) -> BnBResult:
        """Nothing to branch on: one QP (events fixed: their epigraph fixed by the bounds)."""
        ev = self._ev
        counts = self._counts()
        st, z, n_qp, _, _ = self._nodes.solve(lb, ub)
        info = {"failures": int(st == FAILED), "propagated": 0, **self._counts(counts)}
        if st == OK:
            if ev is not None:
                j = self._mid.searchsorted(z[ev.e_index])
                z[ev.t_index] = self._phi[self._gi, j]
            obj = self.problem.objective(z)
            return BnBResult("optimal", z, obj, 1, n_qp, 0.0, bound=obj, info=info)
        status = "infeasible" if st == INFEASIBLE else "error"
        return BnBResult(status, None, _INF, 1, n_qp, 0.0, info=info)

    def run(self, lb0: np.ndarray, ub0: np.ndarray, node_limit: int) -> BnBResult:
        """Search from the root box ``[lb0, ub0]`` (changed in place) with at most
        ``node_limit`` nodes; ``time_s`` of the result is left at 0."""
        p = self.problem
        ints, ev = self._int, self._ev
        J = self._branch_cols
        if not (J.size and (lb0[J] < ub0[J]).any()):  # every integer and event fixed
            return self._single_qp(lb0, ub0)
        node = self._nodes.solve
        counts = self._counts()
        tick = _TickData(p, ints, self.feas_tol)
        inc_z: np.ndarray | None = None
        inc = _INF
        nodes = qps = failures = propagated = 0
        counter = 0
        # (parent's bound, -depth, counter, lb, ub, the parent's warm start for the node solver)
        heap: list[tuple[float, int, int, np.ndarray, np.ndarray, object]] = [
            (-_INF, 0, 0, lb0, ub0, None)]
        status = "optimal"
        bound = _INF
        abs_gap, rel_gap = self.abs_gap, self.rel_gap
        prop = self.propagate
        tighten = self._propagation.tighten
        while heap:
            nb, depth_neg, _, lb, ub, start = heapq.heappop(heap)
            if nb >= inc - (abs_gap + rel_gap * abs(inc)):
                bound = min(bound, nb)
                heap.clear()
                break
            if (prop and depth_neg == 0 or prop == "all") and not tighten(
                    lb, ub, tick.hu_tol, tick.hl_tol):
                propagated += 1
                continue
            if nodes >= node_limit:
                status = "node_limit"
                heapq.heappush(heap, (nb, depth_neg, 0, lb, ub, start))
                break
            nodes += 1
            st, z, n_qp, dual, active = node(lb, ub, start)
            qps += n_qp
            if st == INFEASIBLE:
                continue
            if st == FAILED:
                failures += 1
                continue
            obj_p = p.objective(z)
            obj = dual if dual < obj_p else obj_p  # the node's lower bound
            if obj >= inc - (abs_gap + rel_gap * abs(inc)):
                continue
            rnd = self._candidate(z, lb, ub, tick)
            if rnd.point is not None:
                objr = p.objective(rnd.point)
                if objr < inc:
                    inc, inc_z = objr, rnd.point
                if objr <= obj_p + abs_gap + rel_gap * abs(objr):
                    continue  # the node is solved (its relaxation's solution is integral)
            j = -1
            if ev is not None and tick.free_binaries().size:
                if rnd.point is None:
                    rnd = self._candidate(z, lb, ub, tick, snap_events=False)
                if rnd.point is not None:
                    # the relaxation's optimum is attained (or nearly, with the events
                    # snapped) with integral (repaired, cost-free) binaries: branch on the
                    # events
                    j, left, right = self._select_event(z, lb, ub)
            if j < 0:
                j, left, right = self._select(z, lb, ub, rnd.violated)
            if j < 0 and ev is not None and rnd.point is not None:
                # the rounded point is feasible but costs more than the relaxation: an event
                # within 1e-9 spacings of the grid point whose cost the rounding charges (a
                # QP's tolerance) is branched on too (each branch leaves it a smaller part of
                # the grid: the search still ends)
                j, left, right = self._select_event(z, lb, ub, on_grid=0.0)
            if j < 0:
                # nothing fractional, yet the rounded point is not feasible: numerical trouble
                failures += 1
                continue
            ub_l = ub.copy()
            ub_l[j] = left
            lb_r = lb.copy()
            lb_r[j] = right
            counter += 1
            heapq.heappush(heap, (obj, depth_neg - 1, counter, lb, ub_l, active))
            counter += 1
            heapq.heappush(heap, (obj, depth_neg - 1, counter, lb_r, ub, active))
        if heap:
            bound = min(bound, min(h[0] for h in heap))
        if status == "optimal":
            if inc_z is None:
                status = "error" if failures else "infeasible"
            elif failures:
                status = "inexact"
        bound = min(bound, inc)
        return BnBResult(status, inc_z, inc, nodes, qps, 0.0, bound=bound,
                         info={"failures": failures, "propagated": propagated,
                               **self._counts(counts)})
