"""The per-solve reduction of a node problem: what the search sees of it.

Before every solve of a :class:`~cosim.solvers.bnb.BranchAndBound`:

1. :func:`root_box`: the variable bounds, normalised (integer bounds rounded inward, event
   bounds snapped inward onto the grid, the epigraph variable of a fixed event fixed to its
   cell cost) unless the problem says they already are (``clean_bounds``);
2. :func:`split_rows`: fixed variables (``lb == ub``) are substituted out; rows without a
   finite bound are dropped, rows without a free variable are checked and dropped, rows with a
   single free variable become bounds, the rest are kept. The pattern of that split is the key
   of a *structure*;
3. :class:`Reduction`: one structure, with the flat indices that copy the full problem's data
   into its preallocated reduced problem (:meth:`Reduction.fill`, every solve).

Every step can prove the problem infeasible (it then returns None).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .problem import EventBlock, NodeProblem

__all__ = ["root_box", "split_rows", "RowSplit", "Reduction", "snap_to_grid"]

_INF = math.inf


def snap_to_grid(grid: np.ndarray, lb: np.ndarray, ub: np.ndarray, idx: np.ndarray) -> bool:
    """Snap the bounds ``lb[idx]``, ``ub[idx]`` inward onto ``grid`` (in place); False if a
    range becomes empty."""
    if idx.size == 0:
        return True
    g = grid
    k_lo = g.searchsorted(lb[idx] - 1e-9, side="left")
    k_hi = g.searchsorted(ub[idx] + 1e-9, side="right") - 1
    # k_lo is in [0, M], k_hi in [-1, M - 1]: k_lo == M or k_hi == -1 imply k_lo > k_hi
    if (k_lo > k_hi).any():
        return False
    lb[idx] = g[k_lo]
    ub[idx] = g[k_hi]
    return True


def _fix_epigraphs(events: EventBlock, grid: np.ndarray, phi: np.ndarray, lb: np.ndarray,
                   ub: np.ndarray) -> None:
    """An event whose e is fixed on the grid fixes its epigraph variable to phi(e)."""
    ei, ti = events.e_index, events.t_index
    e_fixed = lb[ei] == ub[ei]
    if not e_fixed.any():
        return
    j = np.abs(lb[ei][:, None] - grid[None, :]).argmin(axis=1)
    val = phi[np.arange(ei.size), j]
    ok = e_fixed & (lb[ti] <= val) & (val <= ub[ti])
    lb[ti[ok]] = val[ok]
    ub[ti[ok]] = val[ok]


def root_box(p: NodeProblem, integer: np.ndarray, grid: np.ndarray | None,
             phi: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The normalised variable bounds of the problem (copies), or None if empty.

    Parameters
    ----------
    p : NodeProblem
        The problem.
    integer : ndarray of int
        Its integer columns.
    grid, phi : ndarray or None
        Its event grid and cost sequences (``EventBlock.phi()``); None without events.
    """
    lb = p.lb.astype(float, copy=True)
    ub = p.ub.astype(float, copy=True)
    if p.clean_bounds:
        return lb, ub
    if integer.size:
        lb[integer] = np.ceil(lb[integer] - 1e-9)
        ub[integer] = np.floor(ub[integer] + 1e-9)
    ev = p.events
    if ev is not None and not snap_to_grid(grid, lb, ub, ev.e_index):
        return None
    if np.any(lb > ub + 1e-12):
        return None
    if ev is not None:
        _fix_epigraphs(ev, grid, phi, lb, ub)
    return lb, ub


@dataclass(slots=True)
class RowSplit:
    """How one solve's bounds split the problem (see :func:`split_rows`).

    Parameters
    ----------
    key : bytes
        The pattern (fixed variables, row classes, constant equality rows): the structure key.
    fixed : ndarray of bool
        Variables with ``lb == ub``.
    free, fix : ndarray of int
        Indices of the free and the fixed variables.
    xf : ndarray
        Values of the fixed variables.
    x_fixed : ndarray
        The point with the fixed variables at their values and the free ones at 0.
    off : ndarray
        Every inequality row's activity of the fixed variables.
    nnz : ndarray of int8
        Row classes: 0 dropped, 1 a bound of its single free variable, 2 kept.
    eoff : ndarray or None
        Every equality row's activity of the fixed variables.
    ecls : bytes
        Which equality rows have no free variable (checked, dropped); empty without equalities.
    """

    key: bytes
    fixed: np.ndarray
    free: np.ndarray
    fix: np.ndarray
    xf: np.ndarray
    x_fixed: np.ndarray
    off: np.ndarray
    nnz: np.ndarray
    eoff: np.ndarray | None
    ecls: bytes


def split_rows(p: NodeProblem, lb: np.ndarray, ub: np.ndarray, tol: float) -> RowSplit | None:
    """Substitute the fixed variables, classify the rows, check the constant ones.

    Parameters
    ----------
    p : NodeProblem
        The problem.
    lb, ub : ndarray
        The normalised bounds (:func:`root_box`).
    tol : float
        Feasibility tolerance (>= 0) of a constant row (scaled by ``1 + |row bound|``).

    Returns
    -------
    RowSplit or None
        None when a constant row is violated (infeasible).
    """
    fixed = lb == ub
    free = (~fixed).nonzero()[0]
    fix = fixed.nonzero()[0]
    xf = lb[fix]
    x_fixed = np.where(fixed, lb, 0.0)  # the fixed variables' values, 0 at the free ones
    # rows: constant (checked, dropped), single-variable (bounds) or kept
    G = p.G
    off = G @ x_fixed
    hl, hu = p.hl, p.hu
    active = np.isfinite(hl) | np.isfinite(hu)
    # nonzeros per row among the free columns; rows without a finite bound: dropped (0)
    nnz = (G[:, free] != 0.0).sum(axis=1) * active
    const_rows = active & (nnz == 0)
    # a row within [hl, hu] is within the widened bounds: the widened test only for a constant
    # row outside its bounds
    outside = const_rows & ((off > hu) | (off < hl))
    if outside.any():
        o = off[outside]
        hu_c, hl_c = hu[outside], hl[outside]
        with np.errstate(invalid="ignore"):
            bad = ((o > hu_c + tol * (1 + np.abs(hu_c)))
                   | (o < hl_c - tol * (1 + np.abs(hl_c))))
        if bad.any():
            return None
    cls = np.minimum(nnz, 2).astype(np.int8)
    ecls = b""
    eoff = None
    if p.A is not None and p.A.shape[0]:
        eoff = p.A @ x_fixed
        ennz = (p.A[:, free] != 0.0).sum(axis=1)
        ec = ennz == 0
        if np.any(np.abs(eoff[ec] - p.b[ec]) > tol * (1 + np.abs(p.b[ec]))):
            return None
        ecls = ec.tobytes()
    key = fixed.tobytes() + cls.tobytes() + ecls
    return RowSplit(key, fixed, free, fix, xf, x_fixed, off, cls, eoff, ecls)


class Reduction:
    """A reduced structure: which variables are free, which rows are kept or become bounds,
    with the flat indices that copy the full problem's data into its reduced problem.

    Parameters
    ----------
    full : NodeProblem
        The full problem.
    split : RowSplit
        The split that defines the structure.
    feas_tol : float
        The search's feasibility tolerance (kept by the bound rows of integer variables).

    Attributes
    ----------
    prob : NodeProblem
        The reduced problem (preallocated; :meth:`fill` writes it).
    """

    __slots__ = ("free", "fix", "rows", "brows", "bvar", "erows", "prob", "p_idx", "g_idx",
                 "bcoef_idx", "round_int", "snap_e", "border", "buniq", "bstart", "p_out",
                 "g_out", "bint_tol", "bint_any", "brows_s", "bcoef_s", "bint_tol_s")

    def __init__(self, full: NodeProblem, split: RowSplit, feas_tol: float):
        free, fix, nnz, ecls = split.free, split.fix, split.nnz, split.ecls
        brows = np.flatnonzero(nnz == 1)
        rows = np.flatnonzero(nnz == 2)
        Gb = full.G[np.ix_(brows, free)]
        bvar = np.argmax(Gb != 0.0, axis=1) if brows.size else np.empty(0, dtype=np.int64)
        erows = (np.flatnonzero(~np.frombuffer(ecls, dtype=bool)) if ecls
                 else np.empty(0, dtype=np.int64))
        n, m = full.n, full.G.shape[0]
        self.free, self.fix = free, fix
        self.rows, self.brows, self.bvar, self.erows = rows, brows, bvar, erows
        nf = free.size
        # flat (Fortran-order) indices into the full P and G
        self.p_idx = (free[None, :] * n + free[:, None]).ravel(order="F")
        self.g_idx = (free[None, :] * m + rows[:, None]).ravel(order="F")
        self.bcoef_idx = free[bvar] * m + brows
        # integer bound rows keep their row-space feasibility tolerance when they become bounds:
        # a tiny coefficient (a tight big-M near a mode threshold) would otherwise turn rounding
        # noise of the row bound into an empty integer range
        is_int = np.zeros(n, dtype=bool)
        is_int[np.asarray(full.integer, dtype=np.int64)] = True
        self.bint_tol = np.where(is_int[free[bvar]], feas_tol, 0.0)
        self.bint_any = bool(self.bint_tol.any())
        # bound rows grouped by their variable (for a grouped max / min per tick)
        self.border = np.argsort(bvar, kind="stable")
        sb = bvar[self.border]
        self.buniq, self.bstart = np.unique(sb, return_index=True)
        # the bound rows' data in that grouped order (gathered so per tick)
        self.brows_s = brows[self.border]
        self.bcoef_s = self.bcoef_idx[self.border]
        self.bint_tol_s = self.bint_tol[self.border]
        pos = -np.ones(n, dtype=np.int64)
        pos[free] = np.arange(nf)
        integer = pos[np.asarray(full.integer, dtype=np.int64)]
        integer = integer[integer >= 0]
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
        # the integers and event deviations whose bounds the bound rows tighten: rounded inward
        # / snapped inward onto the grid after (the other bounds are integral / on the grid)
        self.round_int = np.intersect1d(integer, self.buniq)
        self.snap_e = (np.intersect1d(events.e_index, self.buniq) if events is not None
                       else np.empty(0, dtype=np.int64))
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

    def fill(self, p: NodeProblem, split: RowSplit, lb: np.ndarray, ub: np.ndarray,
             grid: np.ndarray | None, tol: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Write the full problem's current data into the reduced problem.

        Parameters
        ----------
        p : NodeProblem
            The full problem.
        split : RowSplit
            This solve's split (its key is this structure's).
        lb, ub : ndarray
            The full problem's normalised bounds.
        grid : ndarray or None
            The event grid (bounds of event deviations are snapped onto it).
        tol : float
            Feasibility tolerance (>= 0) of the bounds from single-variable rows.

        Returns
        -------
        (lb, ub) or None
            The reduced problem's root bounds (fresh arrays, also written into ``prob``), or
            None when the single-variable rows leave an empty box (infeasible).
        """
        free, off, eoff = split.free, split.off, split.eoff
        rp = self.prob
        rows, brows = self.rows, self.brows
        # fill the reduced problem (flat Fortran-order copies)
        p.P.ravel(order="F").take(self.p_idx, out=self.p_out)
        # the free variables' linear term: c plus P's fixed columns times their values
        (p.c + p.P @ split.x_fixed).take(free, out=rp.c)
        Gf = p.G.ravel(order="F")
        Gf.take(self.g_idx, out=self.g_out)
        # the row bounds less the fixed variables' activity
        hl_free = p.hl - off
        hu_free = p.hu - off
        hl_free.take(rows, out=rp.hl)
        hu_free.take(rows, out=rp.hu)
        if self.erows.size:
            rp.A[:, :] = p.A[np.ix_(self.erows, free)]
            rp.b[:] = p.b[self.erows] - eoff[self.erows]
        rlb = lb[free]
        rub = ub[free]
        if brows.size:
            # in the grouped order of the bound rows (border)
            bs = self.brows_s
            coef = Gf[self.bcoef_s]
            lo_num, hi_num = hl_free[bs], hu_free[bs]
            with np.errstate(invalid="ignore"):
                if self.bint_any:
                    bt = self.bint_tol_s
                    lo_num = lo_num - bt * (1.0 + np.abs(p.hl[bs]))
                    hi_num = hi_num + bt * (1.0 + np.abs(p.hu[bs]))
                lo = lo_num / coef
                hi = hi_num / coef
            neg = coef < 0.0
            lo2 = np.where(neg, hi, lo)
            hi2 = np.where(neg, lo, hi)
            # the tightest bound per variable; a NaN one (an infinite row bound times a zero
            # tolerance) is no bound: fmax / fmin ignore NaN
            u = self.buniq
            rlb[u] = np.fmax(rlb[u], np.fmax.reduceat(lo2, self.bstart))
            rub[u] = np.fmin(rub[u], np.fmin.reduceat(hi2, self.bstart))
            ri = self.round_int
            if ri.size:
                rlb[ri] = np.ceil(rlb[ri] - 1e-9)
                rub[ri] = np.floor(rub[ri] + 1e-9)
            if not snap_to_grid(grid, rlb, rub, self.snap_e):
                return None
            # rlb <= rub implies rlb <= the widened rub: the widened test only when it fails
            if (rlb > rub).any() and (rlb > rub + tol * (1 + np.abs(rub))).any():
                return None
            np.minimum(rlb, rub, out=rlb)
        rp.lb[:] = rlb
        rp.ub[:] = rub
        return rlb, rub
