"""The DAQP node-solver adapter (dual active set), warm-started from given active sets."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from ..problem import NodeProblem
from .protocol import FAILED, INFEASIBLE, OK

__all__ = ["DAQPNodes"]

_ACTIVE, _LOWER, _IMMUTABLE = 1, 2, 4  # DAQP's constraint-type bits (its documented sense)


class DAQPNodes:
    """DAQP through its documented ``daqp.Model`` API (``setup``, ``update``, ``solve``),
    warm-started from an active set given explicitly at every solve.

    DAQP's constraints are the variable bounds followed by the rows: ``G`` (two-sided
    inequalities), then ``A`` (equalities, constraint type 5). ``update`` changes only what it
    is given: the first node of a tick passes the new ``f``, rows and every bound (and ``H``
    when it changed: its factorisation is the costly part of an update), each further node its
    bounds. Every solve passes the constraint types too, with the active-set bits (DAQP's
    documented "active: imposed as an equality at the start" and "lower") of the set to start
    from: given explicitly, DAQP factorises that set afresh on the current data instead of
    continuing from whatever state its previous solve left. A node starts from the ``start``
    it is given (:meth:`active_set` of its parent's solve); a tick's root from the active set
    of the previous tick's root (of this problem structure); the first root, and a node given
    none, from the empty set. A working set is only a starting point of DAQP's iterations:
    the solution it returns does not depend on it beyond DAQP's tolerances.

    An ``update`` that DAQP rejects (it returns a negative flag, e.g. for a lower bound above
    an upper one, and then keeps the previous data: a ``solve`` would return the previous
    node's solution as optimal) is a failed node, for the referee to decide.

    Parameters
    ----------
    prob : NodeProblem
        The problem.
    eps : float
        Unused (DAQP runs with primal tolerance 1e-8, proximal 1e-6, 2000 iterations).
    sparse : bool
        Unused (DAQP is dense).
    """

    name: ClassVar[str] = "daqp"
    extra: ClassVar[str] = "daqp"

    def __init__(self, prob: NodeProblem, *, eps: float, sparse: bool = False):
        import daqp  # the optional dependency: imported only when DAQP nodes are asked for

        self.prob = prob
        self.model = daqp.Model()
        self._setup = False
        self.stale = True
        n = prob.n
        m = prob.G.shape[0]
        p = prob.A.shape[0] if prob.A is not None else 0
        # the constraints' bounds (variables, G rows, A rows) and types (5: an equality)
        self._bu = np.empty(n + m + p)
        self._bl = np.empty(n + m + p)
        self._sense = np.zeros(n + m + p, dtype=np.int32)
        self._sense[n + m:] = _ACTIVE | _IMMUTABLE
        self._lower = np.int32(_LOWER)
        self._root_start = self._sense  # the active set the next tick's root starts from
        self._active: np.ndarray | None = None  # the last solve's, as constraint types
        self._Acat = np.empty((m + p, n))
        self._H = np.empty_like(prob.P)  # the H the model holds (a copy of the problem's P)
        self._n, self._m = n, m
        self.iterations = 0
        """DAQP's iterations in the last solve."""
        # the variables' and the G rows' parts of the bounds (views, written per node / tick)
        self._bu_x, self._bl_x = self._bu[:n], self._bl[:n]
        self._bu_g, self._bl_g = self._bu[n:n + m], self._bl[n:n + m]

    @staticmethod
    def available() -> bool:
        """True when the optional DAQP package can be imported."""
        try:
            import daqp  # noqa: F401
        except ImportError:  # pragma: no cover - depends on the environment
            return False
        return True

    def _refresh(self) -> int:
        """The tick's data, with the variable bounds already written: set up on the first
        tick, then one update of ``f``, the rows, every bound and the root's start (``H`` too
        if it changed). Returns DAQP's flag (negative: rejected)."""
        p = self.prob
        n, m = self._n, self._m
        self._Acat[:m] = p.G
        np.minimum(p.hu, 1e30, out=self._bu_g)
        np.maximum(p.hl, -1e30, out=self._bl_g)
        if p.A is not None:
            self._Acat[m:] = p.A
            self._bu[n + m:] = p.b
            self._bl[n + m:] = p.b
        self.stale = False
        if not self._setup:
            self._H[:] = p.P
            flag, _ = self.model.setup(self._H, p.c, self._Acat, self._bu, self._bl, self._sense)
            self.model.settings = {"primal_tol": 1e-8, "eps_prox": 1e-6, "iter_limit": 2000}
            self._setup = flag >= 0
            self.stale = not self._setup
            return flag
        start = self._root_start
        if (p.P != self._H).any():
            self._H[:] = p.P
            return self.model.update(H=self._H, f=p.c, A=self._Acat, bupper=self._bu,
                                     blower=self._bl, sense=start)
        # the model keeps its H (and its factorisation)
        return self.model.update(f=p.c, A=self._Acat, bupper=self._bu, blower=self._bl,
                                 sense=start)

    def renew(self) -> None:
        """A fresh model at the next solve (set up again, started from the empty set): DAQP's
        verdicts depend on the state its earlier solves left (measured on a PER 0.6, r = 9
        run: a fresh model solved 110 of the 120 nodes a persistent one called infeasible
        without a proof)."""
        import daqp

        self.model = daqp.Model()
        self._setup = False
        self.stale = True
        self._root_start = self._sense
        self._active = None

    def active_set(self) -> np.ndarray | None:
        """The active set of the last solve if it was solved (its constraint types with the
        active and lower bits; the caller may keep it: a new array per solve), else None."""
        return self._active

    def solve(self, lb: np.ndarray, ub: np.ndarray,
              start: np.ndarray | None = None) -> tuple[int, np.ndarray | None, float]:
        """See :meth:`NodeSolver.solve` (an active-set solution is exact: ``dual_obj`` is inf).

        Parameters
        ----------
        lb, ub : ndarray
            The node's variable bounds.
        start : ndarray of int32, optional
            The active set to start from (an :meth:`active_set` of this adapter); ignored at a
            tick's root (which starts from the previous root's).
        """
        np.minimum(ub, 1e30, out=self._bu_x)
        np.maximum(lb, -1e30, out=self._bl_x)
        self._active = None
        root = self.stale
        if root:
            flag = self._refresh()
        else:
            flag = self.model.update(bupper=self._bu, blower=self._bl,
                                     sense=self._sense if start is None else start)
        if flag < 0:  # rejected: the model still holds the previous node's data
            self.stale = True
            return FAILED, None, math.inf
        x, _, flag, info = self.model.solve()
        self.iterations = int(info["iterations"])
        if flag >= 1:
            lam = info["lam"]  # nonzero on the final working set, negative at a lower bound
            active = (self._sense | (lam != 0.0)) | ((lam < 0.0) * self._lower)
            self._active = active
            if root:
                self._root_start = active
            return OK, np.array(x, copy=True), math.inf
        if flag == -1:
            return INFEASIBLE, None, math.inf
        return FAILED, None, math.inf
