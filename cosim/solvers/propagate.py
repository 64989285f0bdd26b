"""Bound propagation on the rows of a node problem (activity bounds; optional in the search).

For every row ``hl <= g'z <= hu`` the smallest and largest activity over the node's box bound
how far each variable can move: ``z_j <= L_j + min(min_{g_j > 0} s_hu / |g_j|,
min_{g_j < 0} s_hl / |g_j|)`` and ``z_j >= U_j - min(min_{g_j > 0} s_hl / |g_j|,
min_{g_j < 0} s_hu / |g_j|)`` with the slacks ``s_hu = hu - min activity``, ``s_hl = max
activity - hl``. Only integers (rounded inward) and event deviations (snapped inward onto the
grid) are tightened; a row whose activity bound cannot meet its side proves the node
infeasible.
"""

from __future__ import annotations

import math

import numpy as np

from .problem import NodeProblem

__all__ = ["BoundPropagation", "InfeasibilityProof"]

_INF = math.inf


class BoundPropagation:
    """Bound tightening of integer and event columns, prepared once per tick.

    Parameters
    ----------
    problem : NodeProblem
        The problem (its arrays may change between ticks: call :meth:`invalidate`).
    columns : ndarray of int
        The columns to tighten: the integers first, then the event deviations.
    n_integer : int
        How many of ``columns`` are integers.
    grid : ndarray or None
        The event grid (None without events).
    spacing : float
        The grid's smallest spacing (its snapping tolerance is ``1e-6`` of it).
    """

    def __init__(self, problem: NodeProblem, columns: np.ndarray, n_integer: int,
                 grid: np.ndarray | None, spacing: float):
        self.problem = problem
        self._J = columns
        self._nJi = n_integer
        self._grid = grid
        self._spacing = spacing
        self._ready = False

    def invalidate(self) -> None:
        """The problem's arrays changed: prepare again at the next call."""
        self._ready = False

    def _prepare(self, hu_tol: np.ndarray, hl_tol: np.ndarray) -> None:
        """The per-tick matrices (built on first use)."""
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
            self._hu_prop = hu_tol + ptol
            self._hl_prop = hl_tol - ptol
        self._ready = True

    def tighten(self, lb: np.ndarray, ub: np.ndarray, hu_tol: np.ndarray,
                hl_tol: np.ndarray) -> bool:
        """Tighten integer and event bounds in place (repeated while it changes something, at
        most three rounds).

        Parameters
        ----------
        lb, ub : ndarray
            The node's variable bounds (changed in place).
        hu_tol, hl_tol : ndarray
            The row bounds widened by the feasibility tolerance (the search's).

        Returns
        -------
        bool
            False when the node is proven infeasible.
        """
        p = self.problem
        J = self._J
        if J.size == 0 or p.G.shape[0] == 0:
            return True
        if not self._ready:
            self._prepare(hu_tol, hl_tol)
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


class InfeasibilityProof:
    """A proof that a node's box holds no point meeting every row within the feasibility
    tolerance: activity-bound propagation over all columns (continuous ones included, no
    integrality), prepared once per tick.

    Per round, every row's smallest and largest activity over the box (a sum with one
    infinite term or none: the rest is finite) either cannot meet a side of the row, which
    proves the node empty, or bounds each column it involves (``z_j <= L_j + (hu - amin) /
    g_j`` for ``g_j > 0``, and the three other cases); a column whose bounds cross proves it
    empty too. The rows (``hl <= G z <= hu`` and the equalities ``A z = b``) are widened by
    ``feas_tol (1 + |bound|)``, as the search's incumbents are checked, and the proof needs a
    margin of ``1e-9 (1 + |value|)`` beyond them: it is a proof for the widened rows, so the
    node holds no incumbent the search could accept and its relaxation is empty within that
    tolerance.

    Parameters
    ----------
    problem : NodeProblem
        The problem (its arrays may change between ticks: call :meth:`invalidate`).
    feas_tol : float
        The search's row tolerance.
    rounds : int
        Propagation rounds at most.
    """

    def __init__(self, problem: NodeProblem, feas_tol: float, rounds: int = 4):
        self.problem = problem
        self.feas_tol = feas_tol
        self.rounds = int(rounds)
        self._ready = False

    def invalidate(self) -> None:
        """The problem's arrays changed: prepare again at the next call."""
        self._ready = False

    def _prepare(self) -> None:
        p = self.problem
        tol = self.feas_tol
        G, hl, hu = p.G, p.hl, p.hu
        if p.A is not None and p.A.shape[0]:
            G = np.vstack([G, p.A])
            hl = np.r_[hl, p.b]
            hu = np.r_[hu, p.b]
        with np.errstate(invalid="ignore"):
            self._hu = hu + tol * (1.0 + np.abs(hu))
            self._hl = hl - tol * (1.0 + np.abs(hl))
        self._G = G
        self._Gp, self._Gn = np.maximum(G, 0.0), np.minimum(G, 0.0)
        self._Pf, self._Nf = (G > 0.0).astype(float), (G < 0.0).astype(float)
        # the nonzeros by column (for the columns' bounds): row, column, value
        cols, rows = np.nonzero(G.T)
        g = G[rows, cols]
        self._r, self._c, self._pos, self._inv = rows, cols, g > 0.0, 1.0 / g
        self._cols, self._starts = np.unique(cols, return_index=True)
        self._ready = True

    def proves(self, lb: np.ndarray, ub: np.ndarray) -> bool:
        """True when the box ``[lb, ub]`` (not changed) is proven to hold no point meeting
        the widened rows; False when the propagation cannot tell."""
        if not self._ready:
            self._prepare()
        lb = lb.copy()
        ub = ub.copy()
        if self._G.shape[0] == 0:
            return bool((lb > ub).any())
        hu, hl = self._hu, self._hl
        r, c, pos, inv = self._r, self._c, self._pos, self._inv
        cols, starts = self._cols, self._starts
        for k in range(self.rounds):
            if (lb > ub + 1e-9 * (1.0 + np.abs(ub))).any():
                return True
            lo_inf, hi_inf = np.isneginf(lb), np.isposinf(ub)
            L = np.where(lo_inf, 0.0, lb)
            U = np.where(hi_inf, 0.0, ub)
            amin = self._Gp @ L + self._Gn @ U  # the finite part of the smallest activity
            amax = self._Gp @ U + self._Gn @ L
            lo_f, hi_f = lo_inf.astype(float), hi_inf.astype(float)
            nmin = self._Pf @ lo_f + self._Nf @ hi_f  # its number of infinite terms
            nmax = self._Pf @ hi_f + self._Nf @ lo_f
            with np.errstate(invalid="ignore"):
                if ((nmin == 0.0) & (amin > hu + 1e-9 * (1.0 + np.abs(amin)))).any() or (
                        (nmax == 0.0) & (amax < hl - 1e-9 * (1.0 + np.abs(amax)))).any():
                    return True
            if k == self.rounds - 1:
                break
            # each nonzero bounds its column where the rest of its row's activity is finite:
            # z_j <= L_j + (hu - amin) / g_j (g_j > 0) or z_j >= U_j + (hu - amin) / g_j
            # (g_j < 0) from the upper side, the mirror images from the lower one
            Lc, Uc = L[c], U[c]
            lo_c, hi_c = lo_inf[c], hi_inf[c]
            nmin_r, nmax_r = nmin[r], nmax[r]
            ok_min = (nmin_r == 0.0) | ((nmin_r == 1.0) & np.where(pos, lo_c, hi_c))
            ok_max = (nmax_r == 0.0) | ((nmax_r == 1.0) & np.where(pos, hi_c, lo_c))
            with np.errstate(invalid="ignore", over="ignore"):
                from_hu = np.where(ok_min, np.where(pos, Lc, Uc) + (hu - amin)[r] * inv, np.nan)
                from_hl = np.where(ok_max, np.where(pos, Uc, Lc) - (amax - hl)[r] * inv, np.nan)
            # upper bounds: from_hu of positive entries, from_hl of negative ones
            upper = np.where(pos, from_hu, from_hl)
            lower = np.where(pos, from_hl, from_hu)
            upper[np.isnan(upper)] = np.inf
            lower[np.isnan(lower)] = -np.inf
            up = np.minimum.reduceat(upper, starts)
            dn = np.maximum.reduceat(lower, starts)
            if not ((up < ub[cols]).any() or (dn > lb[cols]).any()):
                break
            ub[cols] = np.minimum(ub[cols], up)
            lb[cols] = np.maximum(lb[cols], dn)
        return False
