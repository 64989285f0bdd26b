"""The best-first branch-and-bound search on one (reduced) node problem.

Best-first on the parent's bound (ties: deeper first), pruning at ``bound >= incumbent -
(abs_gap + rel_gap |incumbent|)``, a node limit. Branching by variable bounds: ``x <= floor`` /
``x >= ceil`` for integers, ``e <= c_j`` / ``e >= c_{j+1}`` for an event deviation between two
grid points. At every node the relaxation's solution is rounded (integers rounded, event
deviations snapped to the grid, their epigraph variables set to the exact cell cost) and
cost-free binaries are greedily flipped to repair violated rows; if that point satisfies every
constraint it is an incumbent (no extra QP), and it closes the node when it costs no more than
the node's bound.
"""

from __future__ import annotations

import contextlib
import heapq
import math

import numpy as np

from .nodes import FAILED, INFEASIBLE, OK, RefereedNodes
from .problem import BnBResult, NodeProblem
from .propagate import BoundPropagation

__all__ = ["Search"]

_INF = math.inf
_NO_ERRSTATE = contextlib.nullcontext()
# constants of the per-node ufunc calls as 0-d float64 arrays: the same operands as the Python
# floats, without their conversion in every call
_ZERO = np.array(0.0)
_ONE = np.array(1.0)
_TWO = np.array(2.0)
for _c in (_ZERO, _ONE, _TWO):
    _c.setflags(write=False)
del _c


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
    """

    def __init__(self, prob: NodeProblem, node_solver: str, eps: float, feas_tol: float,
                 rel_gap: float, abs_gap: float, branching: str = "first",
                 propagate: bool | str = True, piqp_backend: str = "dense",
                 gap_rel: float = 0.0):
        self.problem = prob
        self.feas_tol = feas_tol
        self._feas_tol0 = np.array(float(feas_tol))  # 0-d: the same operand, no conversion
        self.int_tol = 1e-6
        self.branching = branching
        self.propagate = propagate
        self.rel_gap = rel_gap
        self.abs_gap = abs_gap
        self._nodes = RefereedNodes(prob, node_solver, eps=eps,
                                    sparse=piqp_backend == "sparse", gap_rel=gap_rel)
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
            # phi[gi, j] as one flat gather: phi_flat[gi_off + j]
            self._phi_flat = np.ascontiguousarray(self._phi).ravel()
            self._gi_off = self._gi * self._grid.size
        self._no_bin = np.empty(0, dtype=np.int64)
        self._free_bin: np.ndarray | None = self._no_bin  # None: not yet found this tick
        self._tick_ready = False
        # what the last rounded point violates, kept unevaluated (see _violated_rows)
        self._viol_src: tuple[np.ndarray, bool] | None = None
        # the last rounded relaxation's integers: (z, z[integer], z[integer].round())
        self._zround: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        # G[:, candidates] per candidate set, per tick, and whether it is finite
        self._gc: dict[bytes, tuple[np.ndarray, bool]] = {}
        self._int_nz: np.ndarray | None = None  # G[:, integer] != 0 (0/1 floats), on first use
        # columns whose bounds propagation may tighten: integers and event deviations
        J = np.r_[self._int, ev.e_index if ev is not None else np.empty(0, np.int64)]
        self._propagation = BoundPropagation(prob, J, self._int.size, self._grid, spacing)

    def refresh(self) -> None:
        """Per-tick preparation (the problem's arrays changed)."""
        self._tick_ready = False  # see _prepare_search, done when the search needs it
        self._propagation.invalidate()
        self._nodes.mark_stale()

    def _prepare_search(self) -> None:
        """What rounding and branching need of this tick's data (the row tolerances; the
        cost-free binaries on first use, :meth:`_free_binaries`); not needed by a problem with
        nothing to branch on."""
        p = self.problem
        self._free_bin = None if self._int.size else self._no_bin
        self._int_nz = None
        self._gc = {}
        tol = self._feas_tol0
        with np.errstate(invalid="ignore"):
            self._hu_tol = p.hu + tol * (_ONE + np.abs(p.hu))
            self._hl_tol = p.hl - tol * (_ONE + np.abs(p.hl))
        self._hu_col, self._hl_col = self._hu_tol[:, None], self._hl_tol[:, None]
        self._tick_ready = True

    def _free_binaries(self) -> np.ndarray:
        """This tick's cost-free binaries (found on first use: only a rounded point that
        violates a row, or an event branching, asks for them)."""
        fb = self._free_bin
        if fb is None:
            p = self.problem
            ints = self._int
            binary = (p.lb[ints] >= 0.0) & (p.ub[ints] <= 1.0)
            nocost = (p.c[ints] == 0.0) & ~np.logical_or.reduce(p.P[:, ints] != 0.0, axis=0)
            fb = self._free_bin = ints[binary & nocost]
        return fb

    # -- rounding and branching ------------------------------------------------------------

    def _candidate(self, z: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                   snap_events: bool = True) -> np.ndarray | None:
        """The rounded (and repaired) relaxation solution if it satisfies every constraint
        (``snap_events=False``: integers only, the event deviations as they are)."""
        p = self.problem
        self._viol_src = None
        zr = z.copy()
        ints = self._int
        if ints.size:
            zi = z[ints]
            zir = zi.round()
            zr[ints] = zir
            self._zround = (z, zi, zir)  # for _select on the same z
        ev = self._ev
        if ev is not None and snap_events:
            j = self._mid.searchsorted(z[ev.e_index])  # the nearest grid point
            zr[ev.e_index] = self._grid[j]
            zr[ev.t_index] = self._phi_flat.take(self._gi_off + j)
        tol = self.feas_tol
        # integers and events are rounded onto bounds that are integral / on the grid; the QP's
        # continuous values are within their bounds up to its tolerance: project them
        np.minimum(np.maximum(zr, lb, out=zr), ub, out=zr)
        gz = p.G.dot(zr)  # the gemv of ``G @ zr``
        viol = np.maximum(gz - self._hu_tol, self._hl_tol - gz)
        # the total violation is positive exactly when some row is violated (and NaN, as the
        # largest violation is, when a violation is NaN)
        total = float(np.add.reduce(np.maximum(viol, _ZERO)))
        if total > 0.0:
            # greedy repair by flipping cost-free binaries (their value is free for a given
            # rest of the point: the modes are read off the trajectory)
            cand = self._free_binaries()
            cand = cand[lb[cand] < ub[cand]] if cand.size else cand
            if cand.size == 0:
                self._viol_src = (viol, False)
                return None
            ckey = cand.tobytes()
            gce = self._gc.get(ckey)
            if gce is None:
                Gc = p.G[:, cand]
                gce = self._gc[ckey] = (Gc, bool(np.isfinite(Gc).all()))
            Gc, gc_finite = gce
            hu_t, hl_t = self._hu_col, self._hl_col
            # a finite total means a finite G zr (an inf or NaN in G or zr makes the gemv's
            # rows inf or NaN), row bounds without NaN, hu_tol > -inf and hl_tol < inf, and
            # 0/1 candidates: with a finite Gc no operation below can be invalid (inf - inf,
            # 0 inf), and the errstate context (~2 us) is only entered otherwise
            with (_NO_ERRSTATE if gc_finite and math.isfinite(total)
                  else np.errstate(invalid="ignore")):
                for _ in range(2 * cand.size):
                    d = _ONE - _TWO * zr[cand]
                    gn = gz[:, None] + Gc * d  # d broadcast along the rows
                    # (max(gn - hu, 0) + max(hl - gn, 0)).sum(axis=0), in place
                    va = gn - hu_t
                    np.maximum(va, _ZERO, out=va)
                    vb = hl_t - gn
                    np.maximum(vb, _ZERO, out=vb)
                    va += vb
                    vn = np.add.reduce(va, axis=0)
                    k = int(vn.argmin())
                    if vn[k] >= total:
                        self._viol_src = (gz, True)
                        return None
                    zr[cand[k]] += d[k]
                    gz = gn[:, k].copy()
                    total = float(vn[k])
                    if total == 0.0:
                        break
            if total > 0.0:
                self._viol_src = (gz, True)
                return None
        if p.A is not None and p.A.shape[0]:
            if np.count_nonzero(np.abs(p.A @ zr - p.b) > tol * (1.0 + np.abs(p.b))):
                return None
        return zr

    def _violated_rows(self) -> np.ndarray | None:
        """The rows the last rounded (repaired) point violates, or None (it satisfied them, or
        had nothing to repair with)."""
        src = self._viol_src
        if src is None:
            return None
        a, activity = src
        if activity:
            return (a > self._hu_tol) | (a < self._hl_tol)
        return a > 0.0

    def _select_event(self, z: np.ndarray, lb: np.ndarray,
                      ub: np.ndarray) -> tuple[int, float, float]:
        """The event deviation farthest from the grid: (index, left upper bound, right lower
        bound); index -1 if every free one is on it."""
        ev = self._ev
        e = z[ev.e_index]
        g = self._grid
        d = np.minimum.reduce(np.abs(e[:, None] - g[None, :]), axis=1) / self._spacing
        d = np.where(lb[ev.e_index] < ub[ev.e_index], d, 0.0)
        j = int(d.argmax())
        if d[j] <= 1e-9:
            return -1, 0.0, 0.0
        k = int(g.searchsorted(e[j]))  # g[k-1] < e <= g[k]
        k = min(max(k, 1), g.size - 1)
        return int(ev.e_index[j]), float(g[k - 1]), float(g[k])

    def _select(self, z: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[int, float, float]:
        """Branching variable (index, left upper bound, right lower bound); index -1: none.

        Integers first, the first fractional one in index order (for the follower MIQP: the
        earliest mode in the horizon, whose choice constrains the rest most); then the event
        deviation farthest from the grid.
        """
        frac = None
        ints = self._int
        if ints.size:
            zround = self._zround
            if zround is not None and zround[0] is z:  # rounded by _candidate
                zi, zir = zround[1], zround[2]
            else:
                zi = z[ints]
                zir = zi.round()
            free = lb[ints] < ub[ints]
            frac = np.abs(zi - zir)
            frac[~free] = 0.0
            idx = (frac > self.int_tol).nonzero()[0]
            vr = self._violated_rows() if idx.size > 1 else None
            if vr is not None and np.count_nonzero(vr):
                # prefer the fractional integers that enter a row the rounded (repaired)
                # relaxation violates: the others can be read off the rest of the point
                if self._int_nz is None:
                    self._int_nz = (self.problem.G[:, ints] != 0.0).astype(float)
                # how many violated rows each enters (exact 0/1 counts)
                inv = vr.astype(float).dot(self._int_nz)[idx] > 0.0
                if np.count_nonzero(inv):
                    idx = idx[inv]
            if idx.size:
                j = int(idx[0]) if self.branching == "first" else int(idx[np.argmax(frac[idx])])
                fl = math.floor(zi[j])
                return int(ints[j]), fl, fl + 1.0
        if self._ev is not None:
            branch = self._select_event(z, lb, ub)
            if branch[0] >= 0:
                return branch
        if frac is not None:
            j = int(frac.argmax())
            if frac[j] > 1e-9:  # (zi: z[ints], from above)
                fl = math.floor(zi[j])
                return int(ints[j]), fl, fl + 1.0
        return -1, 0.0, 0.0

    # -- the search ------------------------------------------------------------------------

    def _single_qp(self, lb: np.ndarray, ub: np.ndarray) -> BnBResult:
        """Nothing to branch on: one QP (events fixed: their epigraph fixed by the bounds)."""
        ev = self._ev
        st, z, n_qp, _ = self._nodes.solve(lb, ub)
        if st == OK:
            if ev is not None:
                j = self._mid.searchsorted(z[ev.e_index])
                z[ev.t_index] = self._phi_flat.take(self._gi_off + j)
            obj = self.problem.objective(z)
            return BnBResult("optimal", z, obj, 1, n_qp, 0.0, bound=obj,
                             info={"failures": 0, "propagated": 0})
        status = "infeasible" if st == INFEASIBLE else "error"
        return BnBResult(status, None, _INF, 1, n_qp, 0.0,
                         info={"failures": int(st == FAILED), "propagated": 0})

    def run(self, lb0: np.ndarray, ub0: np.ndarray, node_limit: int) -> BnBResult:
        """Search from the root box ``[lb0, ub0]`` (changed in place) with at most
        ``node_limit`` nodes; ``time_s`` of the result is left at 0."""
        p = self.problem
        ints, ev = self._int, self._ev
        if not (ints.size and np.count_nonzero(lb0[ints] < ub0[ints])) and not (
                ev is not None and np.count_nonzero(lb0[ev.e_index] < ub0[ev.e_index])):
            return self._single_qp(lb0, ub0)
        node = self._nodes.solve
        if not self._tick_ready:
            self._prepare_search()
        inc_z: np.ndarray | None = None
        inc = _INF
        nodes = qps = failures = propagated = 0
        counter = 0
        heap: list[tuple[float, int, int, np.ndarray, np.ndarray]] = [(-_INF, 0, 0, lb0, ub0)]
        status = "optimal"
        bound = _INF
        abs_gap, rel_gap = self.abs_gap, self.rel_gap
        prop = self.propagate
        tighten = self._propagation.tighten
        while heap:
            nb, depth_neg, _, lb, ub = heapq.heappop(heap)
            if nb >= inc - (abs_gap + rel_gap * abs(inc)):
                bound = min(bound, nb)
                heap.clear()
                break
            if (prop and depth_neg == 0 or prop == "all") and not tighten(
                    lb, ub, self._hu_tol, self._hl_tol):
                propagated += 1
                continue
            if nodes >= node_limit:
                status = "node_limit"
                heapq.heappush(heap, (nb, depth_neg, 0, lb, ub))
                break
            nodes += 1
            st, z, n_qp, dual = node(lb, ub)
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
            zr = self._candidate(z, lb, ub)
            if zr is not None:
                objr = p.objective(zr)
                if objr < inc:
                    inc, inc_z = objr, zr
                if objr <= obj_p + abs_gap + rel_gap * abs(objr):
                    continue  # the node is solved (its relaxation's solution is integral)
            j = -1
            if self._ev is not None and self._free_binaries().size and (
                    zr is not None or self._candidate(z, lb, ub, snap_events=False) is not None):
                # the relaxation's optimum is attained (or nearly, with the events snapped)
                # with integral (repaired, cost-free) binaries: branch on the events
                j, left, right = self._select_event(z, lb, ub)
            if j < 0:
                j, left, right = self._select(z, lb, ub)
            if j < 0:
                # nothing fractional, yet the rounded point is not feasible: numerical trouble
                failures += 1
                continue
            ub_l = ub.copy()
            ub_l[j] = left
            lb_r = lb.copy()
            lb_r[j] = right
            counter += 1
            heapq.heappush(heap, (obj, depth_neg - 1, counter, lb, ub_l))
            counter += 1
            heapq.heappush(heap, (obj, depth_neg - 1, counter, lb_r, ub))
        if heap:
            bound = min(bound, min(h[0] for h in heap))
        if status == "optimal":
            if inc_z is None:
                status = "error" if failures else "infeasible"
            elif failures:
                status = "inexact"
        bound = min(bound, inc)
        return BnBResult(status, inc_z, inc, nodes, qps, 0.0, bound=bound,
                         info={"failures": failures, "propagated": propagated})
