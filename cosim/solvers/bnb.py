"""Our branch-and-bound for MIQPs, with PIQP (or another registered node solver) at the nodes.

Two entry points:

* :func:`solve` takes any :class:`~cosim.solvers.miqp.MIQP` (e.g. loaded from ``.npz``), turns
  it into a :class:`~cosim.solvers.problem.NodeProblem` (reformulating one-hot event groups
  exactly when the export carries their structure, :mod:`cosim.solvers.reformulate`) and
  solves it; the result's ``x`` is in the export's variable order and ``objective`` is the
  export's objective of ``x``;
* :class:`BranchAndBound` is the persistent path used by the controller: built once on a
  node problem whose arrays the caller rewrites in place every tick, then
  :meth:`BranchAndBound.solve` per tick (the node solvers get only new vectors/matrices per
  tick and new variable bounds per node).

A solve is the reduction of :mod:`cosim.solvers.presolve` (fixed variables substituted, rows
dropped or turned into bounds; one cached structure per pattern) followed by the best-first
search of :mod:`cosim.solvers.search` on the reduced problem (node QPs:
:mod:`cosim.solvers.nodes`; optional bound propagation: :mod:`cosim.solvers.propagate`).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from .miqp import MIQP
from .nodes import NodeAudit, node_solver_class
from .presolve import Reduction, root_box, split_rows
from .problem import BnBResult, NodeProblem
from .reformulate import from_miqp, to_export
from .search import Search

__all__ = ["BranchAndBound", "solve"]

_INF = math.inf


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
    node_solver : str
        QP solver at the nodes, a key of :data:`cosim.solvers.nodes.NODE_SOLVERS` (``piqp``,
        ``daqp``). With any other than ``piqp``, its answers are checked and what the checks
        do not confirm is re-solved by PIQP (see :class:`cosim.solvers.nodes.RefereedNodes`).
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
    gap_rel : float
        0 (default): a node QP counts as solved only with PIQP's absolute duality gap
        ``eps``. Positive: one that ran into PIQP's iteration limit also counts when its
        residuals meet ``eps`` and its duality gap is at most ``gap_rel max(1, |objective|)``
        (for objectives of ~1e6, which no absolute gap of 1e-9 can be met on).
    audit : NodeAudit, optional
        Where to record the audit of the node answers taken without PIQP (each solved by PIQP
        too: a check for the tick replay, :mod:`cosim.bench.replay`); None: no audit.

    Raises
    ------
    ValueError
        An unknown ``node_solver`` or ``piqp_backend``, or a node solver that is not
        installed.
    """

    def __init__(self, problem: NodeProblem, *, node_solver: str = "piqp",
                 node_limit: int = 5000, eps: float = 1e-9, feas_tol: float = 1e-8,
                 rel_gap: float = 1e-9, abs_gap: float = 1e-9, max_structures: int = 256,
                 branching: str = "first", propagate: bool | str | None = None,
                 piqp_backend: str = "sparse", gap_rel: float = 0.0,
                 audit: NodeAudit | None = None):
        if piqp_backend not in ("dense", "sparse"):
            raise ValueError(f"piqp_backend must be 'dense' or 'sparse', got {piqp_backend!r}")
        node_solver_class(node_solver)  # a clear error for an unknown or missing one
        self.problem = problem
        self.node_solver = node_solver
        self.node_limit = int(node_limit)
        if propagate is None:  # measured: with the tight presolve it costs more than it saves
            propagate = False
        self._opts = {"node_solver": node_solver, "eps": eps, "feas_tol": feas_tol,
                      "rel_gap": rel_gap, "abs_gap": abs_gap, "branching": branching,
                      "propagate": propagate, "piqp_backend": piqp_backend,
                      "gap_rel": float(gap_rel)}
        self.feas_tol = feas_tol
        self.max_structures = int(max_structures)
        self._cache: dict[bytes, tuple[Reduction, Search]] = {}
        self._audit = audit
        self._int = np.asarray(problem.integer, dtype=np.int64)
        ev = problem.events
        self._grid = np.asarray(ev.grid, dtype=float) if ev is not None else None
        self._phi = ev.phi() if ev is not None else None

    @property
    def structures(self) -> int:
        """Number of reduced structures set up so far."""
        return len(self._cache)

    def twin(self, node_solver: str, audit: NodeAudit | None = None) -> BranchAndBound:
        """A new branch-and-bound on the same problem with the same options but ``node_solver``
        at the nodes (its own structures and node solvers: solving it leaves this one as it
        is), e.g. to check one node solver against another tick by tick; with ``audit``, the
        node answers its node solver gives without PIQP are audited there (see
        :class:`cosim.solvers.nodes.RefereedNodes`)."""
        opts = {k: v for k, v in self._opts.items() if k != "node_solver"}
        return BranchAndBound(self.problem, node_solver=node_solver, node_limit=self.node_limit,
                              max_structures=self.max_structures, audit=audit, **opts)

    def solve(self) -> BnBResult:
        """Solve the problem as it currently is."""
        t0 = time.perf_counter()
        p = self.problem
        box = root_box(p, self._int, self._grid, self._phi)
        if box is None:
            return BnBResult("infeasible", None, _INF, 0, 0, time.perf_counter() - t0)
        lb, ub = box
        split = split_rows(p, lb, ub, self.feas_tol)
        if split is None:
            return BnBResult("infeasible", None, _INF, 0, 0, time.perf_counter() - t0)
        entry = self._cache.get(split.key)
        if entry is None:
            red = Reduction(p, split, self.feas_tol)
            entry = (red, Search(red.prob, **self._opts, audit=self._audit))
            if len(self._cache) >= self.max_structures:
                self._cache.pop(next(iter(self._cache)))
            self._cache[split.key] = entry
        red, search = entry
        root = red.fill(p, split, lb, ub, self._grid, self.feas_tol)
        if root is None:
            return BnBResult("infeasible", None, _INF, 0, 0, time.perf_counter() - t0)
        rlb, rub = root
        search.refresh()
        res = search.run(rlb, rub.copy(), self.node_limit)
        if res.x is not None:
            z = split.x_fixed.copy()
            z[split.free] = res.x
            res.x = z
            res.objective = p.objective(z)
        res.time_s = time.perf_counter() - t0
        return res


def solve(miqp: MIQP, *, node_solver: str = "piqp", node_limit: int = 100_000,
          reformulate: bool = True, **options: Any) -> BnBResult:
    """Solve an MIQP in the export form exactly by our branch-and-bound.

    Parameters
    ----------
    miqp : MIQP
        minimise ``0.5 x'Px + c'x`` s.t. ``A_eq x = b_eq``, ``G x <= h``, ``lb <= x <= ub``,
        ``x[integer]`` integral (integers should be bounded).
    node_solver : str
        QP solver at the nodes (a key of :data:`cosim.solvers.nodes.NODE_SOLVERS`).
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
        x = to_export(res.x, mp)
        res.x = x
        res.objective = float(miqp.objective(x))
    res.info["reformulated"] = mp.groups is not None
    res.time_s = time.perf_counter() - t0
    return res
