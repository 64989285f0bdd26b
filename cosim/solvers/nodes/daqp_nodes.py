"""The DAQP node-solver adapter (dual active set), cold-started at every node."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from ..problem import NodeProblem
from .protocol import FAILED, INFEASIBLE, OK

__all__ = ["DAQPNodes"]


class DAQPNodes:
    """DAQP through its documented ``daqp.Model`` API (``setup``, ``update``, ``solve``),
    cold-started at every node: a warm start from the previous solve's active set returned
    wrong node solutions on rare ticks.

    DAQP's constraints are the variable bounds followed by the rows: ``G`` (two-sided
    inequalities), then ``A`` (equalities, constraint type 5). ``update`` changes only what it
    is given: the first node of a tick passes the new ``f``, rows and every bound (and ``H``
    when it changed: its factorisation is the costly part of an update), each further node its
    bounds; every node passes the constraint types too (the documented override of the warm
    start).

    Parameters
    ----------
    prob : NodeProblem
        The problem.
    eps : float
        Unused (DAQP runs with primal tolerance 1e-9, proximal 1e-6, 2000 iterations).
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
        self._sense[n + m:] = 5
        self._Acat = np.empty((m + p, n))
        self._H = np.empty_like(prob.P)  # the H the model holds (a copy of the problem's P)
        self._n, self._m = n, m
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

    def _refresh(self) -> None:
        """The tick's data, with the variable bounds already written: set up on the first
        tick, then one update of ``f``, the rows and every bound (``H`` too if it changed)."""
        p = self.prob
        n, m = self._n, self._m
        self._Acat[:m] = p.G
        np.minimum(p.hu, 1e30, out=self._bu_g)
        np.maximum(p.hl, -1e30, out=self._bl_g)
        if p.A is not None:
            self._Acat[m:] = p.A
            self._bu[n + m:] = p.b
            self._bl[n + m:] = p.b
        if not self._setup:
            self._H[:] = p.P
            self.model.setup(self._H, p.c, self._Acat, self._bu, self._bl, self._sense)
            self.model.settings = {"primal_tol": 1e-9, "eps_prox": 1e-6, "iter_limit": 2000}
            self._setup = True
        elif (p.P != self._H).any():
            self._H[:] = p.P
            self.model.update(H=self._H, f=p.c, A=self._Acat, bupper=self._bu, blower=self._bl,
                              sense=self._sense)
        else:  # the model keeps its H (and its factorisation)
            self.model.update(f=p.c, A=self._Acat, bupper=self._bu, blower=self._bl,
                              sense=self._sense)
        self.stale = False

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> tuple[int, np.ndarray | None, float]:
        """See :meth:`NodeSolver.solve` (an active-set solution is exact: ``dual_obj`` is inf)."""
        np.minimum(ub, 1e30, out=self._bu_x)
        np.maximum(lb, -1e30, out=self._bl_x)
        if self.stale:
            self._refresh()
        else:
            # the constraint types given at every solve: without them DAQP warm-starts from
            # the previous solve's active set (of another node or tick), which left it on
            # wrong node solutions (5,000-node ticks that a fresh model solves at the root)
            self.model.update(bupper=self._bu, blower=self._bl, sense=self._sense)
        x, _, flag, _ = self.model.solve()
        if flag >= 1:
            return OK, np.array(x, copy=True), math.inf
        if flag == -1:
            return INFEASIBLE, None, math.inf
        return FAILED, None, math.inf
