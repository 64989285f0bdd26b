"""The PIQP node-solver adapter: the reference, always installed, and the referee."""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import piqp
import scipy.sparse as sps

from ..problem import NodeProblem
from .protocol import FAILED, INFEASIBLE, OK

__all__ = ["PIQPNodes"]


class PIQPNodes:
    """PIQP set up once on a problem; per tick new data, per node only the bounds change.

    Parameters
    ----------
    prob : NodeProblem
        The problem (its arrays are read at setup and whenever :attr:`stale` is set).
    eps : float
        Absolute tolerance (the relative one is a tenth of it).
    sparse : bool
        PIQP's sparse solver on a fixed sparsity pattern (the union of the nonzeros seen so
        far; a new nonzero triggers a new setup). The scipy matrices are built at setup only;
        per tick their ``data`` arrays are overwritten in place. Otherwise the dense solver.
    primal_inf : float
        Infeasibility tolerance.
    max_iter : int
        Iteration limit.
    gap_rel : float
        0 (default): a solve counts only when PIQP reports it solved (absolute duality gap
        ``eps``). Positive: a solve that ran into the iteration limit also counts when its
        residuals meet ``eps`` and its duality gap is at most ``gap_rel max(1, |objective|)``
        (an objective of ~1e6, e.g. a slack weighed ~1e5 per metre on a tick with a large
        violation, cannot meet an absolute gap of 1e-9 in double precision).
    """

    name: ClassVar[str] = "piqp"
    extra: ClassVar[str] = ""

    def __init__(self, prob: NodeProblem, *, eps: float, sparse: bool = False,
                 primal_inf: float = 1e-9, max_iter: int = 200, gap_rel: float = 0.0):
        self.prob = prob
        self.eps = eps
        self.gap_rel = gap_rel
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

    @staticmethod
    def available() -> bool:
        """PIQP is a core dependency: always True."""
        return True

    @staticmethod
    def _csc(mask: np.ndarray) -> tuple[Any, np.ndarray]:
        """A CSC matrix with ``mask``'s pattern (zero data) and the Fortran-order flat indices
        of its entries in ``data`` order."""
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
        Af = p.A.ravel(order="F") if p.A is not None else None
        # a new setup only when a nonzero appears outside the pattern set up so far
        grow = (not self._setup or Pf[self._p_out].any() or Gf[self._g_out].any()
                or (Af is not None and Af[self._a_out].any()))
        if grow:
            pm = np.triu(p.P) != 0.0
            np.fill_diagonal(pm, True)
            gm = p.G != 0.0
            self._pmask = pm if self._pmask is None else (pm | self._pmask)
            self._gmask = gm if self._gmask is None else (gm | self._gmask)
            self._p_out = self._outside(self._pmask, upper=True)
            self._g_out = self._outside(self._gmask)
            self._Pm, self._pf = self._csc(self._pmask)
            self._Gm, self._gf = self._csc(self._gmask)
            if p.A is not None:
                am = p.A != 0.0
                self._amask = am if self._amask is None else (am | self._amask)
                self._a_out = self._outside(self._amask)
                self._Am, self._af = self._csc(self._amask)
        self._Pm.data[:] = Pf[self._pf]
        self._Gm.data[:] = Gf[self._gf]
        A = None
        if Af is not None:
            self._Am.data[:] = Af[self._af]
            A = self._Am
        if grow:
            lbf = np.where(np.isfinite(p.lb), p.lb, -1e30)
            ubf = np.where(np.isfinite(p.ub), p.ub, 1e30)
            self.solver.setup(self._Pm, p.c, A, p.b, self._Gm, p.hl, p.hu, lbf, ubf)
            self._setup = True
        else:
            self.solver.update(P=self._Pm, c=p.c, A=A, b=p.b, G=self._Gm, h_l=p.hl, h_u=p.hu)

    def _refresh(self) -> None:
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

    def renew(self) -> None:
        """Set up again at the next solve."""
        self._setup = False
        self.stale = True
        self._pmask = self._gmask = self._amask = None

    def active_set(self) -> None:
        """No warm start (an interior-point method starts from its own point)."""
        return None

    def solve(self, lb: np.ndarray, ub: np.ndarray,
              start: object | None = None) -> tuple[int, np.ndarray | None, float]:
        """See :meth:`NodeSolver.solve` (``start`` is ignored; ``dual_obj``: PIQP's dual
        objective; ``-inf`` when not solved)."""
        if self.stale:
            self._refresh()
        s = self.solver
        s.update(x_l=lb, x_u=ub)
        status = s.solve()
        if status == piqp.PIQP_SOLVED:
            return OK, np.array(s.result.x, copy=True), float(s.result.info.dual_obj)
        if status == piqp.PIQP_PRIMAL_INFEASIBLE:
            return INFEASIBLE, None, -math.inf
        if self.gap_rel > 0.0 and status == piqp.PIQP_MAX_ITER_REACHED:
            info = s.result.info
            if (info.primal_res <= self.eps and info.dual_res <= self.eps
                    and abs(info.duality_gap) <= self.gap_rel * max(1.0, abs(info.primal_obj))):
                return OK, np.array(s.result.x, copy=True), float(info.dual_obj)
        return FAILED, None, -math.inf
