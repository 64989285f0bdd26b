"""QP solvers at the branch-and-bound nodes: adapters behind one Protocol, and their registry.

An adapter is set up once on a :class:`~cosim.solvers.problem.NodeProblem`; when the problem's
arrays change (a new tick) it is marked ``stale`` and reads them again at its next solve; per
node only the variable bounds change. :data:`NODE_SOLVERS` maps the names the configuration
uses (``controller.smpc.node_solver``) to the adapter classes:

* ``piqp`` (:class:`PIQPNodes`): the reference, always installed; also the referee of every
  other adapter's verdicts;
* ``daqp`` (:class:`DAQPNodes`): DAQP's dual active-set solver, cold-started at every node; a
  core dependency since it became the default node solver (2026-12-23).

:class:`RefereedNodes` is what the search calls: the chosen adapter first; every verdict other
than "solved" (infeasible, failed) is re-solved by PIQP, and a PIQP failure (in practice an
infeasible node whose certificate the strict tolerance does not accept) gets a second opinion
from a PIQP instance with a looser infeasibility tolerance and more iterations.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, ClassVar, Protocol

import numpy as np
import piqp
import scipy.sparse as sps

from .problem import NodeProblem

__all__ = ["NodeSolver", "PIQPNodes", "DAQPNodes", "NODE_SOLVERS", "RefereedNodes",
           "OK", "INFEASIBLE", "FAILED"]

OK, INFEASIBLE, FAILED = 0, 1, 2
"""Node verdicts: solved, infeasible, failed (iteration limit, numerical trouble)."""

_INF = math.inf
# the clamp values as 0-d float64 arrays: the same operands as the Python floats, without their
# conversion in every ufunc call (~0.3 us each)
_BIG = np.array(1e30)
_NEG_BIG = np.array(-1e30)
_BIG.setflags(write=False)
_NEG_BIG.setflags(write=False)


class NodeSolver(Protocol):
    """A QP solver at the nodes of one :class:`NodeProblem`.

    Attributes
    ----------
    name : str
        The name in :data:`NODE_SOLVERS` (and in ``controller.smpc.node_solver``).
    extra : str
        The optional dependency group that installs it (``pip install 'cosim[extra]'``);
        empty for a core dependency.
    stale : bool
        Set by the owner when the problem's arrays changed: the next :meth:`solve` reads them.
    """

    name: ClassVar[str]
    extra: ClassVar[str]
    stale: bool

    def __init__(self, prob: NodeProblem, *, eps: float, sparse: bool = False) -> None: ...

    @staticmethod
    def available() -> bool:
        """True when the solver's package can be imported."""
        ...

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> tuple[int, np.ndarray | None, float]:
        """Solve the node with variable bounds ``lb``, ``ub``.

        Returns
        -------
        status : int
            :data:`OK`, :data:`INFEASIBLE` or :data:`FAILED`.
        z : ndarray or None
            The solution (a copy), None unless solved.
        dual_obj : float
            The dual objective of the solution (a lower bound on the node's optimum), or
            ``inf`` when the solution is exact (an active-set solver): the node's bound is
            then its primal objective.
        """
        ...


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
        self.dual_obj = -_INF

    @staticmethod
    def available() -> bool:
        """PIQP is a core dependency: always True."""
        return True

    @staticmethod
    def _csc(mask: np.ndarray) -> tuple[Any, np.ndarray]:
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
        # (count_nonzero: the truth of any(), NaN counted, -0.0 not)
        grow = (not self._setup or np.count_nonzero(Pf.take(self._p_out))
                or np.count_nonzero(Gf.take(self._g_out))
                or (Af is not None and np.count_nonzero(Af.take(self._a_out))))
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

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> tuple[int, np.ndarray | None, float]:
        """See :meth:`NodeSolver.solve` (``dual_obj``: PIQP's dual objective)."""
        if self.stale:
            self._refresh()
        s = self.solver
        s.update(x_l=lb, x_u=ub)
        status = s.solve()
        if status == piqp.PIQP_SOLVED:
            res = s.result  # one wrapper of the result (a property access each)
            self.dual_obj = float(res.info.dual_obj)
            return OK, np.array(res.x, copy=True), self.dual_obj
        if status == piqp.PIQP_PRIMAL_INFEASIBLE:
            return INFEASIBLE, None, self.dual_obj
        if self.gap_rel > 0.0 and status == piqp.PIQP_MAX_ITER_REACHED:
            info = s.result.info
            if (info.primal_res <= self.eps and info.dual_res <= self.eps
                    and abs(info.duality_gap) <= self.gap_rel * max(1.0, abs(info.primal_obj))):
                self.dual_obj = float(info.dual_obj)
                return OK, np.array(s.result.x, copy=True), self.dual_obj
        return FAILED, None, self.dual_obj


class DAQPNodes:
    """DAQP (dual active set, cold-started at every node: a warm start from the previous
    solve's active set returned wrong node solutions on rare ticks); a core dependency.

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
        self._bu = np.empty(n + m + p)
        self._bl = np.empty(n + m + p)
        self._sense = np.zeros(n + m + p, dtype=np.int32)
        self._sense[n + m:] = 5
        self._n = n
        self._m = m
        self._Acat = np.empty((m + p, n))
        self._P: np.ndarray | None = None  # the problem's P when _H was taken
        self._H: np.ndarray | None = None
        self._eps = eps
        # views of the variable-bound and row-bound parts (written in place)
        self._bu_x, self._bl_x = self._bu[:n], self._bl[:n]
        self._bu_g, self._bl_g = self._bu[n:n + m], self._bl[n:n + m]
        self._bu_e, self._bl_e = self._bu[n + m:], self._bl[n + m:]
        # the two wrapper behaviours the lean update path relies on, checked on this install
        self._shared = _daqp_shares_buffers(daqp)

    @staticmethod
    def available() -> bool:
        """True when the optional DAQP package can be imported."""
        try:
            import daqp  # noqa: F401
        except ImportError:  # pragma: no cover - depends on the environment
            return False
        return True

    def _refresh(self) -> None:
        p = self.prob
        m = self._m
        self._Acat[:m] = p.G
        if p.A is not None:
            self._Acat[m:] = p.A
            self._bu_e[:] = p.b
            self._bl_e[:] = p.b
        np.minimum(p.hu, _BIG, out=self._bu_g)
        np.maximum(p.hl, _NEG_BIG, out=self._bl_g)
        P = p.P
        if P is not self._P:  # the C-ordered H of this P object (the problem's arrays are
            self._P = P       # rewritten in place: its view stays valid)
            self._H = P.T if P.flags.fnc else P  # symmetric: the transpose is C-ordered
        if not self._setup:
            np.minimum(p.ub, 1e30, out=self._bu_x)
            np.maximum(p.lb, -1e30, out=self._bl_x)
            self.model.setup(self._H, p.c, self._Acat, self._bu, self._bl, self._sense)
            self.model.settings = {"primal_tol": 1e-9, "eps_prox": 1e-6, "iter_limit": 2000}
            self._setup = True
        elif self._shared:
            # the model holds ``_bu``, ``_bl`` (and ``_Acat``) themselves: the row bounds just
            # written are read by the next update; a new H, f or A recomputes DAQP's bound
            # terms from them anyway (the same C work as passing them again), and every solve
            # writes its node's variable bounds and updates the bounds before solving
            self.model.update(H=self._H, f=p.c, A=self._Acat)
        else:
            self.model.update(H=self._H, f=p.c, A=self._Acat, bupper=self._bu, blower=self._bl)
        self.stale = False

    def solve(self, lb: np.ndarray, ub: np.ndarray) -> tuple[int, np.ndarray | None, float]:
        """See :meth:`NodeSolver.solve` (an active-set solution is exact: ``dual_obj`` is inf)."""
        if self.stale:
            self._refresh()
        np.minimum(ub, _BIG, out=self._bu_x)
        np.maximum(lb, _NEG_BIG, out=self._bl_x)
        # the constraint types given again at every solve: without them DAQP warm-starts from
        # the previous solve's active set (of another node or tick), which left it on wrong node
        # solutions (5,000-node ticks that a fresh model solves at the root). The model holds
        # ``_bl`` itself (set up with it): ``bupper`` alone sets the same update flag
        if self._shared:
            self.model.update(bupper=self._bu, sense=self._sense)
        else:
            self.model.update(bupper=self._bu, blower=self._bl, sense=self._sense)
        x, _, flag, _ = self.model.solve()  # x: a fresh array where _shared (checked)
        if flag >= 1:
            return OK, (x if self._shared else x.copy()), _INF
        if flag == -1:
            return INFEASIBLE, None, _INF
        return FAILED, None, _INF


def _daqp_shares_buffers(daqp: Any) -> bool:
    """Whether this DAQP wrapper keeps reading the bound arrays a model was set up with
    (contiguous float64 arrays are held, not copied) and returns a fresh solution array
    per solve: :class:`DAQPNodes` then skips passing ``blower`` again and copying ``x``.

    Checked on a one-variable QP (``min x^2 / 2``, ``5 <= x <= 10`` as a row) with its own
    model: the row's lower bound raised to 7 in place, only ``bupper`` passed again. Both
    are behaviours of daqp 0.11's ``Model``, not documented API: a wrapper that copies its
    inputs or reuses its output buffer gets the path that passes and copies everything.
    """
    try:
        bu = np.array([10.0, 10.0])
        bl = np.array([-10.0, 5.0])
        sense = np.zeros(2, dtype=np.int32)
        model = daqp.Model()
        model.setup(np.ones((1, 1)), np.zeros(1), np.ones((1, 1)), bu, bl, sense)
        x1, _, f1, _ = model.solve()
        bl[1] = 7.0
        model.update(bupper=bu, sense=sense)
        x2, _, f2, _ = model.solve()
        return bool(f1 >= 1 and f2 >= 1 and x2 is not x1 and abs(float(x1[0]) - 5.0) < 1e-9
                    and abs(float(x2[0]) - 7.0) < 1e-9)
    except Exception:  # any surprise: the path that passes and copies everything
        return False


NODE_SOLVERS: Mapping[str, type[NodeSolver]] = MappingProxyType({
    PIQPNodes.name: PIQPNodes,
    DAQPNodes.name: DAQPNodes,
})
"""The node-solver adapters by name (read-only). Adding one: a class following
:class:`NodeSolver` and one line here."""


class RefereedNodes:
    """The node QPs of one search: the chosen adapter, PIQP as reference and referee.

    With ``node_solver = "piqp"`` every node is solved by PIQP. Otherwise the chosen adapter
    solves first and every verdict other than solved is re-solved by PIQP (which then decides).
    A PIQP failure gets a second opinion from a PIQP instance with infeasibility tolerance 1e-7
    and 500 iterations, set up only when first needed. ``gap_rel`` goes to both PIQP instances
    (see :class:`PIQPNodes`).

    Parameters
    ----------
    prob : NodeProblem
        The problem.
    node_solver : str
        A key of :data:`NODE_SOLVERS`.
    eps : float
        PIQP's absolute tolerance.
    sparse : bool
        PIQP's sparse backend (see :class:`PIQPNodes`).
    """

    def __init__(self, prob: NodeProblem, node_solver: str, *, eps: float, sparse: bool,
                 gap_rel: float = 0.0):
        self.prob = prob
        self._eps = eps
        self._sparse = sparse
        self._gap_rel = gap_rel
        self._piqp = PIQPNodes(prob, eps=eps, sparse=sparse, gap_rel=gap_rel)
        self._piqp2: PIQPNodes | None = None
        self._first: NodeSolver | None = None
        if node_solver != PIQPNodes.name:
            self._first = NODE_SOLVERS[node_solver](prob, eps=eps, sparse=sparse)

    def mark_stale(self) -> None:
        """The problem's arrays changed: every solver reads them again at its next solve."""
        self._piqp.stale = True
        if self._piqp2 is not None:
            self._piqp2.stale = True
        if self._first is not None:
            self._first.stale = True

    def _piqp_solve(self, lb: np.ndarray,
                    ub: np.ndarray) -> tuple[int, np.ndarray | None, int, float]:
        st, z, dual = self._piqp.solve(lb, ub)
        if st != FAILED:
            return st, z, 1, dual
        if self._piqp2 is None:
            self._piqp2 = PIQPNodes(self.prob, eps=self._eps, primal_inf=1e-7, max_iter=500,
                                    sparse=self._sparse, gap_rel=self._gap_rel)
        st, z, dual = self._piqp2.solve(lb, ub)
        return st, z, 2, dual

    def solve(self, lb: np.ndarray,
              ub: np.ndarray) -> tuple[int, np.ndarray | None, int, float]:
        """Solve one node relaxation.

        Returns
        -------
        status : int
            :data:`OK`, :data:`INFEASIBLE` or :data:`FAILED` (the referee's verdict).
        z : ndarray or None
            The solution.
        qp_solves : int
            QP solves spent (confirmations and second opinions included).
        dual_obj : float
            See :meth:`NodeSolver.solve`.
        """
        if self._first is None:
            return self._piqp_solve(lb, ub)
        st, z, dual = self._first.solve(lb, ub)
        if st == OK:
            return st, z, 1, dual
        st2, z2, n2, dual2 = self._piqp_solve(lb, ub)
        return st2, z2, 1 + n2, dual2
