"""Our branch-and-bound for the follower MIQP, with PIQP (or DAQP) at the nodes.

Two entry points:

* :func:`solve` takes any :class:`cosim.control.mld.MIQP` (e.g. loaded from ``.npz``), turns
  it into a :class:`NodeProblem` (reformulating one-hot event groups exactly when the export
  carries their structure, see below) and solves it; the result's ``x`` is in the export's
  variable order and ``objective`` is the export's objective of ``x``;
* :class:`BranchAndBound` is the persistent path used by the controller: built once on a
  :class:`NodeProblem` whose arrays the caller rewrites in place every tick, then
  :meth:`BranchAndBound.solve` per tick (the node solvers get only new vectors/matrices per
  tick and new variable bounds per node).

The algorithm: best-first search with best-bound pruning; branching by variable bounds
(``x <= floor`` / ``x >= ceil`` for integers, ``e <= c_j`` / ``e >= c_{j+1}`` for an event
deviation between two grid points); at every node the relaxation's solution is rounded
(integers rounded, event deviations snapped to the grid, their epigraph variables set to the
exact cell cost) and, if that point satisfies every constraint, it is an incumbent (no extra
QP). A node whose rounded point is feasible and costs no more than the node's bound is closed.

Event groups (FORMULATION 6(a)): a one-hot group ``w_k`` over the grid ``c`` that enters the
problem only through ``e_k = c'w_k`` and a cost sequence ``phi`` (the objective
``lambda phi'w_k`` and one chance row ``sum_k phi'w_k <= b``) is replaced by the continuous
``e_k`` in ``[c_0, c_{M-1}]`` and ``t_k >= `` the piecewise-linear interpolation of ``phi`` (its
epigraph, ``M - 1`` rows). This is exact when ``phi`` is convex in ``c`` (true for normal cell
probabilities): on the grid ``t_k = phi``, and between grid points the interpolation is the
convex envelope, a valid relaxation. Only the ``e_k`` are branched (while off-grid).
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import piqp

__all__ = ["EventBlock", "NodeProblem", "BnBResult", "BranchAndBound", "solve",
           "from_miqp", "daqp_available"]

_INF = math.inf


def daqp_available() -> bool:
    """True when the optional DAQP node solver can be imported."""
    try:
        import daqp  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the environment
        return False
    return True


@dataclass(slots=True)
class EventBlock:
    """Reformulated event groups of a :class:`NodeProblem`.

    Parameters
    ----------
    e_index : ndarray of int, shape (G,)
        Variable index of each group's deviation e_k.
    t_index : ndarray of int, shape (G,)
        Variable index of each group's epigraph variable t_k.
    grid : ndarray, shape (M,)
        The grid values the e_k must take.
    neg_log_p : ndarray, shape (M,) or (G, M)
        The cost sequence phi at the grid points (the exact value of t_k on the grid).
    """

    e_index: np.ndarray
    t_index: np.ndarray
    grid: np.ndarray
    neg_log_p: np.ndarray

    def phi(self) -> np.ndarray:
        """The cost sequence per group, shape (G, M)."""
        p = np.asarray(self.neg_log_p, dtype=float)
        if p.ndim == 1:
            p = np.broadcast_to(p, (self.e_index.size, p.size))
        return p


@dataclass(slots=True)
class NodeProblem:
    """A convex QP with integrality marks: the form the branch-and-bound works on.

    minimise ``0.5 z'Pz + c'z`` s.t. ``A z = b``, ``hl <= G z <= hu``, ``lb <= z <= ub``,
    ``z[integer]`` integral, ``z[events.e_index]`` on ``events.grid``. ``P`` and ``G`` are
    Fortran-ordered (PIQP's dense interface); the controller rewrites the arrays in place.
    """

    P: np.ndarray
    c: np.ndarray
    G: np.ndarray
    hl: np.ndarray
    hu: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    integer: np.ndarray
    events: EventBlock | None = None
    A: np.ndarray | None = None
    b: np.ndarray | None = None
    clean_bounds: bool = False
    """True when integer bounds are integral, event bounds on the grid and the epigraph
    variables of fixed events fixed (the MLD writes them so): skips their normalisation."""

    @property
    def n(self) -> int:
        """Number of variables."""
        return int(self.c.shape[0])

    def objective(self, z: np.ndarray) -> float:
        """``0.5 z'Pz + c'z``."""
        return float(0.5 * z @ (self.P @ z) + self.c @ z)


@dataclass(slots=True)
class BnBResult:
    """Outcome of one branch-and-bound solve.

    Parameters
    ----------
    status : str
        ``optimal``; ``node_limit`` (the node limit was hit: ``x`` is the best incumbent, or
        None); ``infeasible``; ``error`` (a node QP failed and no incumbent was found);
        ``inexact`` (some node QP failed but an incumbent exists: it may not be optimal).
    x : ndarray or None
        The solution (export variable order for :func:`solve`, problem order otherwise).
    objective : float
        Objective of ``x`` (``inf`` without one).
    nodes : int
        Nodes whose relaxation was solved.
    qp_solves : int
        QP solves, PIQP confirmations of DAQP verdicts included.
    time_s : float
        Wall time of the solve (s).
    bound : float
        Lower bound on the optimum proven at the end.
    """

    status: str
    x: np.ndarray | None
    objective: float
    nodes: int
    qp_solves: int
    time_s: float
    bound: float = -_INF
    info: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# node solvers
# ----------------------------------------------------------------------------------------------

_OK, _INFEASIBLE, _FAILED = 0, 1, 2


class _PIQPNodes:
    """PIQP set up once on a problem; per tick new data, per node only the bounds change.

    ``sparse``: PIQP's sparse solver on a fixed sparsity pattern (the union of the nonzeros
    seen so far; a new nonzero triggers a new setup). The scipy matrices are built at setup
    only; per tick their ``data`` arrays are overwritten in place.
    """

    def __init__(self, prob: NodeProblem, eps: float, primal_inf: float = 1e-9,
                 max_iter: int = 200, sparse: bool = False):
        self.prob = prob
        self.sparse = sparse
        s = piqp.SparseSolver() if sparse else piqp.DenseSolver()
        st = s.settings
        st.eps_abs = eps
        st.eps_rel = eps * 1e-1
        # PIQP's relative duality gap is scaled by large terms (|x'Px|, |h'z|, ...): with
        # 1e-9 it declared solved a QP whose gap was 5e-5 absolute; keep the relative test
        # out of the way and rely on the absolute one
        st.eps_duality_gap_abs = eps
        st.eps_duality_gap_rel = 1e-14
        # PIQP's default (1e-4) declared feasible nodes infeasible; much tighter (1e-12) let
        # infeasible nodes run into the iteration limit
        st.eps_primal_inf = primal_inf
        st.eps_dual_inf = 1e-9
        st.max_iter = max_iter
        self.solver = s
        self._setup = False
        self.stale = True
        self._pmask = self._gmask = self._amask = None
        self.dual_obj = -_INF

    @staticmethod
    def _csc(mask: np.ndarray) -> tuple[Any, np.ndarray]:
        import scipy.sparse as sps

        cols, rows = np.nonzero(mask.T)
        nr, nc = mask.shape
        flat = cols * nr + rows  # Fortran-order flat index, column-major order
        indptr = np.r_[0, np.cumsum(np.bincount(cols, minlength=nc))]
        mat = sps.csc_matrix((np.zeros(flat.size), rows.astype(np.int32),
                              indptr.astype(np.int32)), shape=mask.shape)
        return mat, flat

    @staticmethod
    def _outside(mask: np.ndarray, upper: bool = False) -> np.ndarray:
        """Fortran-order flat indices of the entries outside ``mask`` (upper triangle only)."""
        out = ~mask
        if upper:
            out &= np.triu(np.ones(mask.shape, dtype=bool))
        return np.flatnonzero(out.ravel(order="F"))

    def _sparse_refresh(self) -> None:
        p = self.prob
        Pf = p.P.ravel(order="F")
        Gf = p.G.ravel(order="F")
        Af = np.asfortranarray(p.A).ravel(order="F") if p.A is not None else None
        # a new setup only when a nonzero appears outside the pattern set up so far
        grow = (not self._setup or Pf[self._p_out].any() or Gf[self._g_out].any()
                or (Af is not None and Af[self._a_out].any()))
        if grow:
            pm = np.triu(p.P) != 0.0
            np.fill_diagonal(pm, True)
            gm = p.G != 0.0
            am = (p.A != 0.0) if p.A is not None else None
            self._pmask = pm if self._pmask is None else (pm | self._pmask)
            self._gmask = gm if self._gmask is None else (gm | self._gmask)
            self._p_out = self._outside(self._pmask, upper=True)
            self._g_out = self._outside(self._gmask)
            if am is not None:
                self._amask = am if self._amask is None else (am | self._amask)
                self._a_out = self._outside(self._amask)
            self._Pm, self._pf = self._csc(self._pmask)
            self._Gm, self._gf = self._csc(self._gmask)
            if am is not None:
                self._Am, self._af = self._csc(self._amask)
        Pf.take(self._pf, out=self._Pm.data)
        Gf.take(self._gf, out=self._Gm.data)
        A = None
        if Af is not None:
            Af.take(self._af, out=self._Am.data)
            A = self._Am
        if grow:
            lbf = np.where(np.isfinite(p.lb), p.lb, -1e30)
            ubf = np.where(np.isfinite(p.ub), p.ub, 1e30)
            self.solver.setup(self._Pm, p.c, A, p.b, self._Gm, p.hl, p.hu, lbf, ubf)
            self._setup = True
        else:
            self.solver.update(P=self._Pm, c=p.c, A=A, b=p.b, G=self._Gm, h_l=p.hl, h_u=p.hu)

    def refresh(self) -> None:
        p = self.prob
        if self.sparse:
            self._sparse_refresh()
        elif not self._setup:
            lbf = np.where(np.isfinite(p.lb), p.lb, -1e30)
            ubf = np.where(np.isfinite(p.ub), p.ub, 1e30)
            self.solver.setup(p.P, p.c, p.A, p.b, p.G, p.hl, p.hu, lbf, ubf)
            self._setup = True
        else:
            self.solver.update(P=p.P, c=p.c, A=p.A, b=p.b, G=p.G, h_l=p.hl, h_u=p.hu)
        self.stale = False

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> tuple[int, np.ndarray | None]:
        if self.stale:
            self.refresh()
        s = self.solver
        s.update(x_l=lb, x_u=ub)
        status = s.solve()
        if status == piqp.PIQP_SOLVED:
            self.dual_obj = float(s.result.info.dual_obj)
            return _OK, np.array(s.result.x, copy=True)
        if status == piqp.PIQP_PRIMAL_INFEASIBLE:
            return _INFEASIBLE, None
        return _FAILED, None


class _DAQPNodes:
    """DAQP (dual active set, warm-started across nodes); infeasibility confirmed by PIQP."""

    def __init__(self, prob: NodeProblem, eps: float):
        import daqp

        self.prob = prob
        self.model = daqp.Model()
        self._setup = False
        self.stale = True
        n = prob.n
        m = prob.G.shape[0]
        p = prob.A.shape[0] if prob.A is not None else 0
        self._bu = np.empty(n + m + p)
        self._bl = np.empty(n + m + p)
        self._sense = np.zeros(n + m + p, dtype=np.int32)
        self._sense[n + m:] = 5
        self._n = n
        self._m = m
        self._Acat = np.empty((m + p, n))
        self._eps = eps

    def refresh(self) -> None:
        p = self.prob
        n, m = self._n, self._m
        self._Acat[:m] = p.G
        if p.A is not None:
            self._Acat[m:] = p.A
            self._bu[n + m:] = p.b
            self._bl[n + m:] = p.b
        self._bu[n:n + m] = np.minimum(p.hu, 1e30)
        self._bl[n:n + m] = np.maximum(p.hl, -1e30)
        H = p.P.T if np.isfortran(p.P) else p.P  # symmetric: the transpose is C-ordered
        f = p.c
        self._bu[:n] = np.minimum(p.ub, 1e30)
        self._bl[:n] = np.maximum(p.lb, -1e30)
        if not self._setup:
            self.model.setup(H, f, self._Acat, self._bu, self._bl, self._sense)
            self.model.settings = {"primal_tol": 1e-9, "eps_prox": 1e-6, "iter_limit": 2000}
            self._setup = True
        else:
            self.model.update(H=H, f=f, A=self._Acat, bupper=self._bu, blower=self._bl)
        self.stale = False

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> tuple[int, np.ndarray | None]:
        if self.stale:
            self.refresh()
        n = self._n
        np.minimum(ub, 1e30, out=self._bu[:n])
        np.maximum(lb, -1e30, out=self._bl[:n])
        self.model.update(bupper=self._bu, blower=self._bl)
        x, _, flag, _ = self.model.solve()
        if flag >= 1:
            return _OK, np.array(x, copy=True)
        if flag == -1:
            return _INFEASIBLE, None
        return _FAILED, None


# ----------------------------------------------------------------------------------------------
# branch and bound
# ----------------------------------------------------------------------------------------------


class _Search:
    """Best-first branch-and-bound on one (reduced) NodeProblem with persistent node solvers."""

    def __init__(self, prob: NodeProblem, node_solver: str, eps: float, feas_tol: float,
                 rel_gap: float, abs_gap: float, branching: str = "first",
                 propagate: bool | str = True, piqp_backend: str = "dense"):
        self.problem = prob
        self.feas_tol = feas_tol
        self.int_tol = 1e-6
        self.branching = branching
        self.propagate = propagate
        self.rel_gap = rel_gap
        self.abs_gap = abs_gap
        self._eps = eps
        self._sparse = piqp_backend == "sparse"
        self._piqp = _PIQPNodes(prob, eps, sparse=self._sparse)
        # second opinion when a node runs into PIQP's iteration limit (in practice: infeasible
        # nodes whose certificate the strict tolerance does not accept): looser infeasibility
        # tolerance, more iterations; set up only when first needed
        self._piqp2: _PIQPNodes | None = None
        self._daqp = _DAQPNodes(prob, eps) if node_solver == "daqp" else None
        self._int = np.asarray(prob.integer, dtype=np.int64)
        ev = prob.events
        self._ev = ev
        self._grid = None
        if ev is not None:
            self._grid = np.asarray(ev.grid, dtype=float)
            self._phi = ev.phi()
            self._spacing = float(np.min(np.diff(self._grid)))
            self._gi = np.arange(ev.e_index.size)
            self._mid = 0.5 * (self._grid[1:] + self._grid[:-1])
        self._free_bin = np.empty(0, dtype=np.int64)
        self._tick_ready = False
        self._viol_rows: np.ndarray | None = None
        self._int_nz: np.ndarray | None = None  # G[:, integer] != 0, built on first use
        # columns whose bounds propagation may tighten: integers and event deviations
        self._J = np.r_[self._int, ev.e_index if ev is not None else np.empty(0, np.int64)]
        self._nJi = self._int.size
        self.propagated = 0

    def refresh(self) -> None:
        """Per-tick preparation (the problem's arrays changed)."""
        self._tick_ready = False  # see _prepare_search, done when the search needs it
        self._prop_ready = False
        self._piqp.stale = True
        if self._piqp2 is not None:
            self._piqp2.stale = True
        if self._daqp is not None:
            self._daqp.stale = True

    def _prepare_search(self) -> None:
        """What rounding and branching need of this tick's data (cost-free binaries, the row
        tolerances); not needed by a problem with nothing to branch on."""
        p = self.problem
        ints = self._int
        if ints.size:
            binary = (p.lb[ints] >= 0.0) & (p.ub[ints] <= 1.0)
            nocost = (p.c[ints] == 0.0) & ~(p.P[:, ints] != 0.0).any(axis=0)
            self._free_bin = ints[binary & nocost]
        self._int_nz = None
        tol = self.feas_tol
        with np.errstate(invalid="ignore"):
            self._hu_tol = p.hu + tol * (1.0 + np.abs(p.hu))
            self._hl_tol = p.hl - tol * (1.0 + np.abs(p.hl))
        self._tick_ready = True

    def _prepare_propagation(self) -> None:
        """The per-tick matrices of the bound propagation (built on first use)."""
        p = self.problem
        G = p.G
        self._Gp = np.maximum(G, 0.0)
        self._Gn = np.minimum(G, 0.0)
        lo_inf = ~np.isfinite(p.lb)
        hi_inf = ~np.isfinite(p.ub)
        # rows whose activity bound involves an infinite variable bound: no propagation
        self._min_inf = ((G > 0) & lo_inf[None, :]).any(axis=1) | \
            ((G < 0) & hi_inf[None, :]).any(axis=1)
        self._max_inf = ((G > 0) & hi_inf[None, :]).any(axis=1) | \
            ((G < 0) & lo_inf[None, :]).any(axis=1)
        self._lo_inf, self._hi_inf = lo_inf, hi_inf
        J = self._J
        GJ = G[:, J]
        AJ = np.abs(GJ)
        inv = 1.0 / np.where(AJ > 0.0, AJ, 1.0)
        pos, neg = GJ > 0.0, GJ < 0.0
        self._IP = np.where(pos, inv, 0.0)
        self._IN = np.where(neg, inv, 0.0)
        self._MP = np.where(pos, 0.0, _INF)
        self._MN = np.where(neg, 0.0, _INF)
        ptol = 1e-7
        with np.errstate(invalid="ignore"):
            self._hu_prop = self._hu_tol + ptol
            self._hl_prop = self._hl_tol - ptol
        self._prop_ready = True

    # -- helpers -------------------------------------------------------------------------------

    def _piqp_solve(self, lb: np.ndarray,
                    ub: np.ndarray) -> tuple[int, np.ndarray | None, int, float]:
        st, z = self._piqp.solve(lb, ub)
        if st != _FAILED:
            return st, z, 1, self._piqp.dual_obj
        if self._piqp2 is None:
            self._piqp2 = _PIQPNodes(self.problem, self._eps, primal_inf=1e-7, max_iter=500,
                                     sparse=self._sparse)
        st, z = self._piqp2.solve(lb, ub)
        return st, z, 2, self._piqp2.dual_obj

    def _node(self, lb: np.ndarray,
              ub: np.ndarray) -> tuple[int, np.ndarray | None, int, float]:
        """Solve one node relaxation; returns (status, z, qp solves, dual bound).

        The node's lower bound is the smaller of the primal objective and PIQP's dual
        objective (an interior-point solution may stop slightly above the optimum); an
        active-set solution (DAQP) is exact."""
        if self._daqp is None:
            return self._piqp_solve(lb, ub)
        st, z = self._daqp.solve(lb, ub)
        if st == _OK:
            return st, z, 1, _INF
        st2, z2, n2, dual = self._piqp_solve(lb, ub)
        return st2, z2, 1 + n2, dual

    def _propagate(self, lb: np.ndarray, ub: np.ndarray) -> bool:
        """Bound propagation on the rows; tightens integer and event bounds in place (repeated
        while it changes something, at most three rounds). Returns False when the node is
        proven infeasible."""
        p = self.problem
        J = self._J
        if J.size == 0 or p.G.shape[0] == 0:
            return True
        if not self._prop_ready:
            self._prepare_propagation()
        lo_inf, hi_inf = self._lo_inf, self._hi_inf
        ni = self._nJi
        for _ in range(3):
            L = np.where(lo_inf, 0.0, lb)
            U = np.where(hi_inf, 0.0, ub)
            amin = self._Gp @ L + self._Gn @ U
            amax = self._Gp @ U + self._Gn @ L
            amin[self._min_inf] = -_INF
            amax[self._max_inf] = _INF
            with np.errstate(invalid="ignore"):
                if (amin > self._hu_prop).any() or (amax < self._hl_prop).any():
                    return False
                s_hu = np.minimum(np.maximum(p.hu - amin, 0.0), 1e300)
                s_hl = np.minimum(np.maximum(amax - p.hl, 0.0), 1e300)
            s_hu[np.isnan(s_hu)] = 1e300
            s_hl[np.isnan(s_hl)] = 1e300
            sh = s_hu[:, None]
            sl = s_hl[:, None]
            with np.errstate(over="ignore", invalid="ignore"):
                up = np.minimum((sh * self._IP + self._MP).min(axis=0),
                                (sl * self._IN + self._MN).min(axis=0))
                dn = np.minimum((sl * self._IP + self._MP).min(axis=0),
                                (sh * self._IN + self._MN).min(axis=0))
            # x_j <= L_j + min(min_{G_rj > 0} s_hu_r / |G_rj|, min_{G_rj < 0} s_hl_r / |G_rj|)
            # x_j >= U_j - min(min_{G_rj > 0} s_hl_r / |G_rj|, min_{G_rj < 0} s_hu_r / |G_rj|)
            LJ, UJ = lb[J], ub[J]
            ub_new = LJ + up
            lb_new = UJ - dn
            changed = False
            if ni:
                ji = J[:ni]
                nu = np.minimum(UJ[:ni], np.floor(ub_new[:ni] + 1e-6))
                nl = np.maximum(LJ[:ni], np.ceil(lb_new[:ni] - 1e-6))
                if (nl > nu).any():
                    return False
                if (nu < UJ[:ni]).any() or (nl > LJ[:ni]).any():
                    changed = True
                    ub[ji], lb[ji] = nu, nl
            if J.size > ni:
                g = self._grid
                je = J[ni:]
                k_hi = np.searchsorted(g, ub_new[ni:] + 1e-6 * self._spacing, side="right") - 1
                k_lo = np.searchsorted(g, lb_new[ni:] - 1e-6 * self._spacing, side="left")
                if (k_hi < 0).any() or (k_lo >= g.size).any():
                    return False
                nu = np.minimum(UJ[ni:], g[np.minimum(k_hi, g.size - 1)])
                nl = np.maximum(LJ[ni:], g[np.maximum(k_lo, 0)])
                if (nl > nu).any():
                    return False
                if (nu < UJ[ni:]).any() or (nl > LJ[ni:]).any():
                    changed = True
                    ub[je], lb[je] = nu, nl
            if not changed:
                break
        return True

    def _candidate(self, z: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                   snap_events: bool = True) -> np.ndarray | None:
        """The rounded (and repaired) relaxation solution if it satisfies every constraint
        (``snap_events=False``: integers only, the event deviations as they are)."""
        p = self.problem
        self._viol_rows = None
        zr = z.copy()
        if self._int.size:
            zr[self._int] = z[self._int].round()
        ev = self._ev
        if ev is not None and snap_events:
            j = self._mid.searchsorted(z[ev.e_index])  # the nearest grid point
            zr[ev.e_index] = self._grid[j]
            zr[ev.t_index] = self._phi[self._gi, j]
        tol = self.feas_tol
        # integers and events are rounded onto bounds that are integral / on the grid; the QP's
        # continuous values are within their bounds up to its tolerance: project them
        np.minimum(np.maximum(zr, lb, out=zr), ub, out=zr)
        gz = p.G @ zr
        viol = np.maximum(gz - self._hu_tol, self._hl_tol - gz)
        if viol.max(initial=0.0) > 0.0:
            total = float(np.maximum(viol, 0.0).sum())
            # greedy repair by flipping cost-free binaries (their value is free for a given
            # rest of the point: the modes are read off the trajectory)
            cand = self._free_bin
            cand = cand[lb[cand] < ub[cand]] if cand.size else cand
            if cand.size == 0:
                self._viol_rows = viol > 0.0
                return None
            Gc = p.G[:, cand]
            hu_t, hl_t = self._hu_tol[:, None], self._hl_tol[:, None]
            with np.errstate(invalid="ignore"):
                for _ in range(2 * cand.size):
                    d = 1.0 - 2.0 * zr[cand]
                    gn = gz[:, None] + Gc * d[None, :]
                    vn = (np.maximum(gn - hu_t, 0.0) + np.maximum(hl_t - gn, 0.0)).sum(axis=0)
                    k = int(vn.argmin())
                    if vn[k] >= total:
                        self._viol_rows = (gz > self._hu_tol) | (gz < self._hl_tol)
                        return None
                    zr[cand[k]] += d[k]
                    gz = gn[:, k].copy()
                    total = float(vn[k])
                    if total == 0.0:
                        break
            if total > 0.0:
                self._viol_rows = (gz > self._hu_tol) | (gz < self._hl_tol)
                return None
        if p.A is not None and p.A.shape[0]:
            if np.any(np.abs(p.A @ zr - p.b) > tol * (1.0 + np.abs(p.b))):
                return None
        return zr

    def _select_event(self, z: np.ndarray, lb: np.ndarray,
                      ub: np.ndarray) -> tuple[int, float, float]:
        """The event deviation farthest from the grid (index -1 if all are on it)."""
        ev = self._ev
        e = z[ev.e_index]
        g = self._grid
        d = np.abs(e[:, None] - g[None, :]).min(axis=1) / self._spacing
        d = np.where(lb[ev.e_index] < ub[ev.e_index], d, 0.0)
        j = int(np.argmax(d))
        if d[j] <= 1e-9:
            return -1, 0.0, 0.0
        k = int(np.searchsorted(g, e[j]))  # g[k-1] < e <= g[k]
        k = min(max(k, 1), g.size - 1)
        return int(ev.e_index[j]), float(g[k - 1]), float(g[k])

    def _select(self, z: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[int, float, float]:
        """Branching variable (index, left upper bound, right lower bound); index -1: none.

        Integers first, the first fractional one in index order (for the follower MIQP: the
        earliest mode in the horizon, whose choice constrains the rest most); then the event
        deviation farthest from the grid.
        """
        frac = None
        if self._int.size:
            zi = z[self._int]
            free = lb[self._int] < ub[self._int]
            frac = np.abs(zi - zi.round())
            frac[~free] = 0.0
            idx = (frac > self.int_tol).nonzero()[0]
            vr = self._viol_rows
            if idx.size > 1 and vr is not None and vr.any():
                # prefer the fractional integers that enter a row the rounded (repaired)
                # relaxation violates: the others can be read off the rest of the point
                if self._int_nz is None:
                    self._int_nz = self.problem.G[:, self._int] != 0.0
                inv = self._int_nz[vr][:, idx].any(axis=0)
                if inv.any():
                    idx = idx[inv]
            if idx.size:
                j = int(idx[0]) if self.branching == "first" else int(idx[np.argmax(frac[idx])])
                return int(self._int[j]), math.floor(zi[j]), math.floor(zi[j]) + 1.0
        ev = self._ev
        if ev is not None:
            e = z[ev.e_index]
            g = self._grid
            d = np.abs(e[:, None] - g[None, :]).min(axis=1) / self._spacing
            d = np.where(lb[ev.e_index] < ub[ev.e_index], d, 0.0)
            j = int(np.argmax(d))
            if d[j] > 1e-9:
                ei = int(ev.e_index[j])
                k = int(np.searchsorted(g, e[j]))  # g[k-1] < e <= g[k]
                k = min(max(k, 1), g.size - 1)
                return ei, float(g[k - 1]), float(g[k])
        if frac is not None:
            j = int(np.argmax(frac))
            if frac[j] > 1e-9:
                zi = z[self._int]
                return int(self._int[j]), math.floor(zi[j]), math.floor(zi[j]) + 1.0
        return -1, 0.0, 0.0

    # -- the search ----------------------------------------------------------------------------

    def run(self, lb0: np.ndarray, ub0: np.ndarray, node_limit: int) -> BnBResult:
        p = self.problem
        ints, ev = self._int, self._ev
        if not (ints.size and (lb0[ints] < ub0[ints]).any()) and not (
                ev is not None and (lb0[ev.e_index] < ub0[ev.e_index]).any()):
            # nothing to branch on: one QP (events fixed: their epigraph fixed by the bounds)
            st, z, n_qp, _ = self._node(lb0, ub0)
            if st == _OK:
                if ev is not None:
                    j = np.searchsorted(self._mid, z[ev.e_index])
                    z[ev.t_index] = self._phi[self._gi, j]
                obj = p.objective(z)
                return BnBResult("optimal", z, obj, 1, n_qp, 0.0, bound=obj,
                                 info={"failures": 0, "propagated": 0})
            status = "infeasible" if st == _INFEASIBLE else "error"
            return BnBResult(status, None, _INF, 1, n_qp, 0.0,
                             info={"failures": int(st == _FAILED), "propagated": 0})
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
        while heap:
            nb, depth_neg, _, lb, ub = heapq.heappop(heap)
            if nb >= inc - (abs_gap + rel_gap * abs(inc)):
                bound = min(bound, nb)
                heap.clear()
                break
            if (prop and depth_neg == 0 or prop == "all") and not self._propagate(lb, ub):
                propagated += 1
                continue
            if nodes >= node_limit:
                status = "node_limit"
                heapq.heappush(heap, (nb, depth_neg, 0, lb, ub))
                break
            nodes += 1
            st, z, n_qp, dual = self._node(lb, ub)
            qps += n_qp
            if st == _INFEASIBLE:
                continue
            if st == _FAILED:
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
            if self._ev is not None and self._free_bin.size and (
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


class _Reduced:
    """A reduced structure: which variables are free, which rows are kept or become bounds,
    with the flat indices that copy the full problem's data into it."""

    __slots__ = ("free", "fix", "rows", "brows", "bvar", "erows", "search", "prob",
                 "p_idx", "pf_idx", "g_idx", "bcoef_idx", "rint", "rev_e", "border", "buniq",
                 "bstart", "p_out", "g_out", "bint_tol", "bint_any")

    def __init__(self, full: NodeProblem, free: np.ndarray, fix: np.ndarray, rows: np.ndarray,
                 brows: np.ndarray, bvar: np.ndarray, erows: np.ndarray, opts: dict):
        n, m = full.n, full.G.shape[0]
        self.free, self.fix = free, fix
        self.rows, self.brows, self.bvar, self.erows = rows, brows, bvar, erows
        nf = free.size
        # flat (Fortran-order) indices into the full P and G
        self.p_idx = (free[None, :] * n + free[:, None]).ravel(order="F")
        self.pf_idx = (fix[None, :] * n + free[:, None]).ravel(order="F")
        self.g_idx = (free[None, :] * m + rows[:, None]).ravel(order="F")
        self.bcoef_idx = free[bvar] * m + brows
        # integer bound rows keep their row-space feasibility tolerance when they become bounds:
        # a tiny coefficient (a tight big-M near a mode threshold) would otherwise turn rounding
        # noise of the row bound into an empty integer range
        is_int = np.zeros(n, dtype=bool)
        is_int[np.asarray(full.integer, dtype=np.int64)] = True
        self.bint_tol = np.where(is_int[free[bvar]], opts["feas_tol"], 0.0)
        self.bint_any = bool(self.bint_tol.any())
        # bound rows grouped by their variable (for a grouped max / min per tick)
        self.border = np.argsort(bvar, kind="stable")
        sb = bvar[self.border]
        self.buniq, self.bstart = np.unique(sb, return_index=True)
        pos = -np.ones(n, dtype=np.int64)
        pos[free] = np.arange(nf)
        integer = pos[np.asarray(full.integer, dtype=np.int64)]
        integer = integer[integer >= 0]
        self.rint = integer
        events = None
        ev = full.events
        if ev is not None:
            e_red = pos[ev.e_index]
            t_red = pos[ev.t_index]
            keep = (e_red >= 0) & (t_red >= 0)
            if keep.any():
                phi = ev.phi()[keep]
                events = EventBlock(e_index=e_red[keep], t_index=t_red[keep],
                                    grid=np.asarray(ev.grid, dtype=float), neg_log_p=phi)
        self.rev_e = events.e_index if events is not None else None
        A = b = None
        if erows.size:
            A = np.zeros((erows.size, nf), order="F")
            b = np.zeros(erows.size)
        self.prob = NodeProblem(P=np.zeros((nf, nf), order="F"), c=np.zeros(nf),
                                G=np.zeros((rows.size, nf), order="F"),
                                hl=np.zeros(rows.size), hu=np.zeros(rows.size),
                                lb=np.zeros(nf), ub=np.zeros(nf), integer=integer,
                                events=events, A=A, b=b)
        # flat views of the reduced P and G (Fortran order) that the per-tick copies fill
        self.p_out = self.prob.P.ravel(order="F")
        self.g_out = self.prob.G.ravel(order="F")
        assert np.shares_memory(self.p_out, self.prob.P) or self.p_out.size == 0
        self.search = _Search(self.prob, **opts)


class BranchAndBound:
    """A persistent branch-and-bound on one :class:`NodeProblem`.

    Before every solve, fixed variables (``lb == ub``) are substituted out, rows without a
    finite bound or without a free variable are dropped (after checking them) and rows with a
    single free variable become bounds. Every such reduced structure gets its own node solvers,
    set up once and cached: per tick they receive new vectors and matrices, per node new
    variable bounds only.

    Parameters
    ----------
    problem : NodeProblem
        The problem; its arrays may be rewritten in place between solves (same shapes).
    node_solver : {"piqp", "daqp"}
        QP solver at the nodes. With ``daqp``, every infeasibility verdict and every failure is
        re-checked with PIQP.
    node_limit : int
        Largest number of nodes per solve.
    eps : float
        PIQP's absolute tolerance (relative one a tenth of it).
    feas_tol : float
        Largest constraint violation of a rounded point accepted as an incumbent (scaled by
        ``1 + |row bound|``).
    rel_gap, abs_gap : float
        A node is pruned when its bound >= incumbent - (abs_gap + rel_gap |incumbent|).
    max_structures : int
        Size of the cache of reduced structures.
    branching : {"first", "most"}
        Which fractional integer to branch on: the first in index order (default) or the most
        fractional; event deviations are branched once the integers are integral.
    propagate : bool or "all", optional
        Bound propagation on the rows before the root QP (tightens integer and event bounds,
        may prove infeasibility); ``"all"``: before every node's QP. Default: off (with the
        MLD's presolve it cost more time than it saved, measured with both node solvers).
    piqp_backend : {"dense", "sparse"}
        PIQP's dense solver or its sparse one (on a fixed sparsity pattern).
    """

    def __init__(self, problem: NodeProblem, *, node_solver: str = "piqp",
                 node_limit: int = 5000, eps: float = 1e-9, feas_tol: float = 1e-8,
                 rel_gap: float = 1e-9, abs_gap: float = 1e-9, max_structures: int = 256,
                 branching: str = "first", propagate: bool | str | None = None,
                 piqp_backend: str = "sparse"):
        if piqp_backend not in ("dense", "sparse"):
            raise ValueError(f"piqp_backend must be 'dense' or 'sparse', got {piqp_backend!r}")
        if node_solver not in ("piqp", "daqp"):
            raise ValueError(f"node_solver must be 'piqp' or 'daqp', got {node_solver!r}")
        if node_solver == "daqp" and not daqp_available():
            raise ValueError("node_solver 'daqp' needs the daqp package")
        self.problem = problem
        self.node_solver = node_solver
        self.node_limit = int(node_limit)
        if propagate is None:  # measured: with the tight presolve it costs more than it saves
            propagate = False
        self._opts = {"node_solver": node_solver, "eps": eps, "feas_tol": feas_tol,
                      "rel_gap": rel_gap, "abs_gap": abs_gap, "branching": branching,
                      "propagate": propagate, "piqp_backend": piqp_backend}
        self.feas_tol = feas_tol
        self.max_structures = int(max_structures)
        self._cache: dict[bytes, _Reduced] = {}
        self._int = np.asarray(problem.integer, dtype=np.int64)
        ev = problem.events
        self._ev = ev
        self._grid = np.asarray(ev.grid, dtype=float) if ev is not None else None
        self._phi = ev.phi() if ev is not None else None

    @property
    def structures(self) -> int:
        """Number of reduced structures set up so far."""
        return len(self._cache)

    def refresh(self) -> None:
        """Kept for symmetry: every :meth:`solve` reads the problem's arrays afresh."""

    def _initial_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        p = self.problem
        lb = p.lb.astype(float, copy=True)
        ub = p.ub.astype(float, copy=True)
        if p.clean_bounds:
            return lb, ub
        if self._int.size:
            lb[self._int] = np.ceil(lb[self._int] - 1e-9)
            ub[self._int] = np.floor(ub[self._int] + 1e-9)
        if self._ev is not None and not self._snap(lb, ub, self._ev.e_index):
            return None
        if np.any(lb > ub + 1e-12):
            return None
        return lb, ub

    def _fixed_t(self, lb: np.ndarray, ub: np.ndarray) -> None:
        """An event whose e is fixed on the grid fixes its epigraph variable to phi(e)."""
        ev = self._ev
        if ev is None:
            return
        ei, ti = ev.e_index, ev.t_index
        e_fixed = lb[ei] == ub[ei]
        if not e_fixed.any():
            return
        j = np.abs(lb[ei][:, None] - self._grid[None, :]).argmin(axis=1)
        val = self._phi[np.arange(ei.size), j]
        ok = e_fixed & (lb[ti] <= val) & (val <= ub[ti])
        lb[ti[ok]] = val[ok]
        ub[ti[ok]] = val[ok]

    def solve(self) -> BnBResult:
        """Solve the problem as it currently is."""
        t0 = time.perf_counter()
        p = self.problem
        init = self._initial_bounds()
        if init is None:
            return BnBResult("infeasible", None, _INF, 0, 0, time.perf_counter() - t0)
        lb, ub = init
        if not p.clean_bounds:
            self._fixed_t(lb, ub)
        fixed = lb == ub
        notfixed = ~fixed
        free = notfixed.nonzero()[0]
        fix = fixed.nonzero()[0]
        xf = lb[fix]
        tol = self.feas_tol
        # rows: constant (checked, dropped), single-variable (bounds) or kept
        G = p.G
        Gfix = G[:, fix]
        off = Gfix @ xf
        nnz = (G != 0.0)[:, free].sum(axis=1)
        active = np.isfinite(p.hl) | np.isfinite(p.hu)
        nnz[~active] = 0
        const_rows = active & (nnz == 0)
        if const_rows.any():
            o = off[const_rows]
            hu_c, hl_c = p.hu[const_rows], p.hl[const_rows]
            with np.errstate(invalid="ignore"):
                bad = (o > hu_c + tol * (1 + np.abs(hu_c))) | (o < hl_c - tol * (1 + np.abs(hl_c)))
            if bad.any():
                return BnBResult("infeasible", None, _INF, 0, 0, time.perf_counter() - t0)
        np.minimum(nnz, 2, out=nnz)
        ecls = b""
        eoff = None
        if p.A is not None and p.A.shape[0]:
            eoff = p.A[:, fix] @ xf
            ennz = np.count_nonzero(p.A[:, free], axis=1)
            ec = ennz == 0
            if np.any(np.abs(eoff[ec] - p.b[ec]) > tol * (1 + np.abs(p.b[ec]))):
                return BnBResult("infeasible", None, _INF, 0, 0, time.perf_counter() - t0)
            ecls = ec.tobytes()
        key = fixed.tobytes() + nnz.astype(np.int8).tobytes() + ecls
        red = self._cache.get(key)
        if red is None:
            brows = np.flatnonzero(nnz == 1)
            rows = np.flatnonzero(nnz == 2)
            Gb = G[np.ix_(brows, free)]
            bvar = np.argmax(Gb != 0.0, axis=1) if brows.size else np.empty(0, dtype=np.int64)
            erows = (np.flatnonzero(~np.frombuffer(ecls, dtype=bool)) if ecls
                     else np.empty(0, dtype=np.int64))
            red = _Reduced(p, free, fix, rows, brows, bvar, erows, self._opts)
            if len(self._cache) >= self.max_structures:
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = red
        rp = red.prob
        rows, brows = red.rows, red.brows
        # fill the reduced problem (flat Fortran-order copies)
        Pf = p.P.ravel(order="F")
        Pf.take(red.p_idx, out=red.p_out)
        p.c.take(free, out=rp.c)
        if fix.size:
            rp.c += Pf.take(red.pf_idx).reshape(free.size, fix.size, order="F") @ xf
        Gf = G.ravel(order="F")
        Gf.take(red.g_idx, out=red.g_out)
        offr = off[rows]
        np.subtract(p.hl[rows], offr, out=rp.hl)
        np.subtract(p.hu[rows], offr, out=rp.hu)
        if red.erows.size:
            rp.A[:, :] = p.A[np.ix_(red.erows, free)]
            rp.b[:] = p.b[red.erows] - eoff[red.erows]
        rlb = lb[free]
        rub = ub[free]
        if brows.size:
            coef = Gf.take(red.bcoef_idx)
            offb = off[brows]
            hl_b, hu_b = p.hl[brows], p.hu[brows]
            with np.errstate(invalid="ignore"):
                if red.bint_any:
                    hl_b = hl_b - red.bint_tol * (1.0 + np.abs(hl_b))
                    hu_b = hu_b + red.bint_tol * (1.0 + np.abs(hu_b))
                lo = (hl_b - offb) / coef
                hi = (hu_b - offb) / coef
            neg = coef < 0.0
            lo2 = np.where(neg, hi, lo)
            hi2 = np.where(neg, lo, hi)
            lo2[np.isnan(lo2)] = -_INF
            hi2[np.isnan(hi2)] = _INF
            u = red.buniq
            rlb[u] = np.maximum(rlb[u], np.maximum.reduceat(lo2[red.border], red.bstart))
            rub[u] = np.minimum(rub[u], np.minimum.reduceat(hi2[red.border], red.bstart))
            rint = red.rint
            if rint.size:
                rlb[rint] = np.ceil(rlb[rint] - 1e-9)
                rub[rint] = np.floor(rub[rint] + 1e-9)
            if red.rev_e is not None:
                if not self._snap(rlb, rub, red.rev_e):
                    return BnBResult("infeasible", None, _INF, 0, 0, time.perf_counter() - t0)
            if (rlb > rub + tol * (1 + np.abs(rub))).any():
                return BnBResult("infeasible", None, _INF, 0, 0, time.perf_counter() - t0)
            np.minimum(rlb, rub, out=rlb)
        rp.lb[:] = rlb
        rp.ub[:] = rub
        red.search.refresh()
        res = red.search.run(rlb, rub.copy(), self.node_limit)
        if res.x is not None:
            z = np.empty(p.n)
            z[free] = res.x
            z[fix] = xf
            res.x = z
            res.objective = p.objective(z)
        res.time_s = time.perf_counter() - t0
        return res

    def _snap(self, lb: np.ndarray, ub: np.ndarray, idx: np.ndarray) -> bool:
        """Snap the bounds of event deviations inward onto the grid; False if empty."""
        if idx.size == 0:
            return True
        g = self._grid
        k_lo = g.searchsorted(lb[idx] - 1e-9, side="left")
        k_hi = g.searchsorted(ub[idx] + 1e-9, side="right") - 1
        if k_lo.max() >= g.size or k_hi.min() < 0 or (k_lo > k_hi).any():
            return False
        lb[idx] = g[k_lo]
        ub[idx] = g[k_hi]
        return True


# ----------------------------------------------------------------------------------------------
# generic entry point on exported MIQPs
# ----------------------------------------------------------------------------------------------


@dataclass(slots=True)
class _Mapping:
    """How a NodeProblem's variables map back onto an export's."""

    n_export: int
    keep: np.ndarray  # export indices of the node problem's first len(keep) variables
    groups: np.ndarray | None  # (G, M) export indices of w, when reformulated
    e_index: np.ndarray | None  # node-problem indices of e_k
    grid: np.ndarray | None


def _convex(grid: np.ndarray, phi: np.ndarray) -> bool:
    slopes = np.diff(phi) / np.diff(grid)
    return bool(np.all(np.diff(slopes) >= -1e-9 * (1.0 + np.abs(slopes[1:]))))


def _try_reformulate(miqp: Any) -> tuple[NodeProblem, _Mapping] | None:
    """Exact epigraph reformulation of the export's event groups, or None if not applicable."""
    ex = getattr(miqp, "extras", {}) or {}
    if not all(k in ex for k in ("event_groups", "event_grid", "event_link")):
        return None
    groups = np.asarray(ex["event_groups"], dtype=np.int64)
    grid = np.asarray(ex["event_grid"], dtype=float).ravel()
    link = np.asarray(ex["event_link"], dtype=np.int64).ravel()
    if groups.ndim != 2 or groups.shape[1] != grid.size or groups.shape[0] != link.size:
        return None
    if groups.shape[0] == 0 or np.any(np.diff(grid) <= 0):
        return None
    n = miqp.n
    wmask = np.zeros(n, dtype=bool)
    wmask[groups.ravel()] = True
    if np.any(wmask[link]):
        return None
    P, c = miqp.P, miqp.c
    if np.any(P[wmask] != 0.0) or np.any(P[:, wmask] != 0.0):
        return None
    ints = set(int(i) for i in miqp.integer)
    if not all(int(i) in ints for i in groups.ravel()) or any(int(i) in ints for i in link):
        return None
    Gn, M = groups.shape
    # equalities: for every group exactly a one-hot row and a link row; no other row uses w
    A, b = miqp.A_eq, miqp.b_eq
    used_rows = set()
    for k in range(Gn):
        gk = groups[k]
        rows = np.flatnonzero(np.any(A[:, gk] != 0.0, axis=1))
        onehot = link_row = None
        for r in rows:
            a = A[r]
            others = np.flatnonzero(a != 0.0)
            if set(others) <= set(gk) and np.allclose(a[gk], a[gk][0]) and a[gk][0] != 0.0 \
                    and abs(b[r] / a[gk][0] - 1.0) < 1e-12:
                onehot = r
            elif set(others) <= set(gk) | {int(link[k])} and a[link[k]] != 0.0 \
                    and np.allclose(-a[gk] / a[link[k]], grid) and b[r] == 0.0:
                link_row = r
        if onehot is None or link_row is None or len(rows) != 2:
            return None
        used_rows.update((onehot, link_row))
    # inequalities: at most one row uses w (the chance row), its per-group sequence convex
    G, h = miqp.G, miqp.h
    wrows = np.flatnonzero(np.any(G[:, wmask] != 0.0, axis=1))
    if wrows.size > 1:
        return None
    phis = np.zeros((Gn, M))
    lam = np.zeros(Gn)
    alpha = np.zeros(Gn)
    beta = np.zeros(Gn)
    for k in range(Gn):
        cw = c[groups[k]]
        if wrows.size:
            phi = G[wrows[0], groups[k]].astype(float)
        else:
            phi = cw.astype(float)
        if not _convex(grid, phi):
            return None
        # objective sequence = lam phi + alpha + beta grid, lam >= 0
        X = np.column_stack([phi, np.ones(M), grid])
        coef, *_ = np.linalg.lstsq(X, cw, rcond=None)
        if np.max(np.abs(X @ coef - cw)) > 1e-9 * (1.0 + np.max(np.abs(cw))) or coef[0] < -1e-12:
            return None
        phis[k] = phi
        lam[k], alpha[k], beta[k] = max(coef[0], 0.0), coef[1], coef[2]
    # allowed grid values from the w bounds (must be a contiguous range)
    lbx, ubx = miqp.lb, miqp.ub
    e_lo = np.empty(Gn)
    e_hi = np.empty(Gn)
    for k in range(Gn):
        allowed = ubx[groups[k]] >= 0.5
        fixed = lbx[groups[k]] >= 0.5
        if fixed.sum() > 1:
            return None
        if fixed.any():
            allowed = fixed
        idx = np.flatnonzero(allowed)
        if idx.size == 0 or idx[-1] - idx[0] + 1 != idx.size:
            return None
        e_lo[k], e_hi[k] = grid[idx[0]], grid[idx[-1]]
    keep = np.flatnonzero(~wmask)
    nk = keep.size
    nn = nk + Gn
    pos = -np.ones(n, dtype=np.int64)
    pos[keep] = np.arange(nk)
    Pn = np.zeros((nn, nn), order="F")
    Pn[:nk, :nk] = P[np.ix_(keep, keep)]
    cn = np.zeros(nn)
    cn[:nk] = c[keep]
    e_idx = pos[link]
    t_idx = nk + np.arange(Gn)
    cn[e_idx] += beta
    cn[t_idx] = lam
    # rows: the G rows without w, then the chance row, then the epigraphs
    plain = np.setdiff1d(np.arange(G.shape[0]), wrows)
    m = plain.size + wrows.size + Gn * (M - 1)
    Gm = np.zeros((m, nn), order="F")
    hl = np.full(m, -_INF)
    hu = np.full(m, _INF)
    Gm[: plain.size, :nk] = G[np.ix_(plain, keep)]
    hu[: plain.size] = h[plain]
    r = plain.size
    if wrows.size:
        Gm[r, :nk] = G[wrows[0], keep]
        Gm[r, t_idx] = 1.0
        hu[r] = h[wrows[0]]
        r += 1
    for k in range(Gn):
        slopes = np.diff(phis[k]) / np.diff(grid)
        for s in range(M - 1):
            Gm[r, t_idx[k]] = 1.0
            Gm[r, e_idx[k]] = -slopes[s]
            hl[r] = phis[k][s] - slopes[s] * grid[s]
            r += 1
    lb = np.empty(nn)
    ub = np.empty(nn)
    lb[:nk], ub[:nk] = lbx[keep], ubx[keep]
    lb[e_idx] = np.maximum(lb[e_idx], e_lo)
    ub[e_idx] = np.minimum(ub[e_idx], e_hi)
    lb[t_idx] = phis.min(axis=1)
    ub[t_idx] = phis.max(axis=1)
    other_rows = np.setdiff1d(np.arange(A.shape[0]), sorted(used_rows))
    An = bn = None
    if other_rows.size:
        An = np.zeros((other_rows.size, nn), order="F")
        An[:, :nk] = A[np.ix_(other_rows, keep)]
        bn = b[other_rows].astype(float)
    integer = pos[np.array(sorted(i for i in ints if not wmask[i]), dtype=np.int64)]
    events = EventBlock(e_index=e_idx, t_index=t_idx, grid=grid, neg_log_p=phis)
    prob = NodeProblem(P=Pn, c=cn, G=Gm, hl=hl, hu=hu, lb=lb, ub=ub, integer=integer,
                       events=events, A=An, b=bn)
    return prob, _Mapping(n, keep, groups, e_idx, grid)


def from_miqp(miqp: Any, reformulate: bool = True) -> tuple[NodeProblem, _Mapping]:
    """Turn an export into a :class:`NodeProblem` (with the event reformulation if possible).

    Parameters
    ----------
    miqp : MIQP
        The plain MIQP.
    reformulate : bool
        Try the exact epigraph reformulation of the event groups (needs the extras
        ``event_groups``, ``event_grid``, ``event_link`` and the structure described in the
        module docstring); otherwise, or when it does not apply, every integer is branched.
    """
    if reformulate:
        out = _try_reformulate(miqp)
        if out is not None:
            return out
    n = miqp.n
    m = miqp.G.shape[0]
    prob = NodeProblem(P=np.asfortranarray(miqp.P, dtype=float), c=miqp.c.astype(float),
                       G=np.asfortranarray(miqp.G.reshape(m, n), dtype=float),
                       hl=np.full(m, -_INF), hu=miqp.h.astype(float),
                       lb=miqp.lb.astype(float), ub=miqp.ub.astype(float),
                       integer=np.asarray(miqp.integer, dtype=np.int64),
                       A=(np.asfortranarray(miqp.A_eq, dtype=float) if miqp.A_eq.shape[0]
                          else None),
                       b=(miqp.b_eq.astype(float) if miqp.A_eq.shape[0] else None))
    return prob, _Mapping(n, np.arange(n), None, None, None)


def _to_export(z: np.ndarray, mp: _Mapping) -> np.ndarray:
    x = np.zeros(mp.n_export)
    x[mp.keep] = z[: mp.keep.size]
    if mp.groups is not None:
        e = z[mp.e_index]
        j = np.abs(e[:, None] - mp.grid[None, :]).argmin(axis=1)
        x[mp.groups[np.arange(mp.groups.shape[0]), j]] = 1.0
        x[mp.keep[mp.e_index]] = mp.grid[j]
    return x


def solve(miqp: Any, *, node_solver: str = "piqp", node_limit: int = 100_000,
          reformulate: bool = True, **options: Any) -> BnBResult:
    """Solve an MIQP in the export form exactly by our branch-and-bound.

    Parameters
    ----------
    miqp : MIQP
        minimise ``0.5 x'Px + c'x`` s.t. ``A_eq x = b_eq``, ``G x <= h``, ``lb <= x <= ub``,
        ``x[integer]`` integral (integers should be bounded).
    node_solver : {"piqp", "daqp"}
        QP solver at the nodes.
    node_limit : int
        Node limit (status ``node_limit`` with the best incumbent when hit).
    reformulate : bool
        Use the exact epigraph reformulation of one-hot event groups when the export describes
        them (extras ``event_groups``, ``event_grid``, ``event_link``).
    **options
        Passed to :class:`BranchAndBound` (``eps``, ``feas_tol``, ``rel_gap``, ``abs_gap``).

    Returns
    -------
    BnBResult
        ``x`` in the export's variable order, ``objective`` = ``miqp.objective(x)``.
    """
    t0 = time.perf_counter()
    try:
        prob, mp = from_miqp(miqp, reformulate=reformulate)
        bb = BranchAndBound(prob, node_solver=node_solver, node_limit=node_limit, **options)
        res = bb.solve()
    except (ValueError, np.linalg.LinAlgError) as exc:
        return BnBResult("error", None, _INF, 0, 0, time.perf_counter() - t0,
                         info={"error": str(exc)})
    if res.x is not None:
        x = _to_export(res.x, mp)
        res.x = x
        res.objective = float(miqp.objective(x))
    res.info["reformulated"] = mp.groups is not None
    res.time_s = time.perf_counter() - t0
    return res
