"""QP solvers at the branch-and-bound nodes: one adapter per module, and their registry.

=========================  ===================================================================
module                     concern
=========================  ===================================================================
:mod:`.protocol`           :class:`NodeSolver`, the protocol every adapter follows; verdicts
:mod:`.piqp_nodes`         :class:`PIQPNodes`: the reference, always installed; also the
                           referee of every other adapter's verdicts
:mod:`.daqp_nodes`         :class:`DAQPNodes`: DAQP's dual active-set solver, a node
                           warm-started from its parent's active set, a tick's root from the
                           previous root's; a core dependency since it became the default
                           node solver (2026-12-23)
=========================  ===================================================================

:data:`NODE_SOLVERS` maps each adapter's ``name`` (the values of
``controller.smpc.node_solver``) to its class; :func:`node_solver_class` looks one up with an
error naming the key and the choices. :class:`RefereedNodes` is what the search calls: the
chosen adapter first; PIQP re-solves what can be wrong (a solution that does not meet the
node's constraints, an infeasibility verdict that bound propagation does not prove, a
failure), and a PIQP failure (in practice an infeasible node whose certificate the strict
tolerance does not accept) gets a second opinion from a PIQP instance with a looser
infeasibility tolerance and more iterations.

Adding an adapter: a module with a class following :class:`NodeSolver`, and its class in the
tuple :data:`NODE_SOLVERS` is built from.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from ..problem import NodeProblem
from ..propagate import InfeasibilityProof
from .daqp_nodes import DAQPNodes
from .piqp_nodes import PIQPNodes
from .protocol import FAILED, INFEASIBLE, OK, NodeSolver

__all__ = ["NodeSolver", "PIQPNodes", "DAQPNodes", "NODE_SOLVERS", "node_solver_class",
           "NodeAudit", "RefereedNodes", "OK", "INFEASIBLE", "FAILED"]


def _by_name(*adapters: type[NodeSolver]) -> Mapping[str, type[NodeSolver]]:
    """A read-only mapping of the adapters by their ``name`` (in this order)."""
    table: dict[str, type[NodeSolver]] = {}
    for a in adapters:
        if a.name in table:
            raise ValueError(f"node solver {a.name!r}: two adapters with this name")
        table[a.name] = a
    return MappingProxyType(table)


NODE_SOLVERS: Mapping[str, type[NodeSolver]] = _by_name(PIQPNodes, DAQPNodes)
"""The node-solver adapters by their ``name`` (read-only)."""


def node_solver_class(name: str, key: str = "node_solver") -> type[NodeSolver]:
    """The installed adapter registered as ``name``.

    Parameters
    ----------
    name : str
        A key of :data:`NODE_SOLVERS`.
    key : str
        How messages name the setting (e.g. ``controller.smpc.node_solver``).

    Raises
    ------
    ValueError
        ``name`` is not registered, or its package is not installed; the message names
        ``key`` and the choices (and the extra that installs the missing package).
    """
    adapter = NODE_SOLVERS.get(name)
    if adapter is None:
        raise ValueError(f"{key} must be one of {', '.join(map(repr, NODE_SOLVERS))}, "
                         f"got {name!r}")
    if not adapter.available():
        installed = [n for n, a in NODE_SOLVERS.items() if a.available()]
        raise ValueError(f"{key} = {name!r}: its package is not installed (pip install "
                         f"'cosim[{adapter.extra}]'); installed: "
                         f"{', '.join(map(repr, installed))}")
    return adapter


@dataclass
class NodeAudit:
    """Every node another adapter answered without PIQP, solved by PIQP too (the tick replay's
    check of the node answers themselves, :mod:`cosim.bench.replay`).

    Attributes
    ----------
    nodes : int
        Nodes audited.
    max_rel_diff : float
        The largest ``|f - f_piqp| / max(1, |f_piqp|)`` of the node optima where both solved.
    disagreements : int
        Nodes whose verdicts differ (solved vs infeasible; a PIQP failure is not counted).
    piqp_failed : int
        Nodes PIQP failed on (not compared).
    roots, children : int
        Nodes the adapter solved first at a tick's root and further in the tree.
    root_iterations, child_iterations : int
        The adapter's iterations (its ``iterations`` attribute, if it has one) over those.
    """

    nodes: int = 0
    max_rel_diff: float = 0.0
    disagreements: int = 0
    piqp_failed: int = 0
    roots: int = 0
    children: int = 0
    root_iterations: int = 0
    child_iterations: int = 0


class RefereedNodes:
    """The node QPs of one search: the chosen adapter, PIQP as reference and referee.

    With ``node_solver = "piqp"`` every node is solved by PIQP. Otherwise the chosen adapter
    solves first, and its answer is taken when it can be checked:

    * a solution that meets the node's rows within ``feas_tol`` (scaled by ``1 + |bound|``,
      as the search checks its incumbents) and its bounds within it (scaled by ``1 + |z|``):
      a wrong solution, e.g. from a start the adapter mishandled, is never passed on;
    * an infeasibility verdict that :class:`~cosim.solvers.propagate.InfeasibilityProof`
      proves (DAQP's verdicts come without a certificate, and some are false).

    Any other answer (a solution that does not meet them, an unproven verdict, a failure) gets
    a second opinion from the same adapter renewed (:meth:`NodeSolver.renew`: without the
    state its earlier solves left), taken under the same check; what remains is re-solved by
    PIQP, which decides.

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
    gap_rel : float
        See :class:`PIQPNodes`.
    feas_tol : float
        The tolerance of the chosen adapter's solutions and of the infeasibility proofs (the
        search's row tolerance).
    audit : NodeAudit, optional
        Where to record the audit of the chosen adapter's answers (each also solved by a PIQP
        instance of its own); None: no audit.

    Attributes
    ----------
    rechecks : int
        PIQP re-solves of the chosen adapter's nodes so far.
    proofs : int
        Infeasibility verdicts accepted on a proof so far.
    renewals : int
        Second opinions of the renewed adapter so far.
    """

    def __init__(self, prob: NodeProblem, node_solver: str, *, eps: float, sparse: bool,
                 gap_rel: float = 0.0, feas_tol: float = 1e-8,
                 audit: NodeAudit | None = None):
        self.prob = prob
        self._eps = eps
        self._sparse = sparse
        self._gap_rel = gap_rel
        self._feas_tol = feas_tol
        self._piqp = PIQPNodes(prob, eps=eps, sparse=sparse, gap_rel=gap_rel)
        self._piqp2: PIQPNodes | None = None
        self._first: NodeSolver | None = None
        if node_solver != PIQPNodes.name:
            self._first = node_solver_class(node_solver)(prob, eps=eps, sparse=sparse)
        self._proof = InfeasibilityProof(prob, feas_tol)
        self._rows: tuple[np.ndarray, np.ndarray] | None = None  # widened row bounds
        self.rechecks = self.proofs = self.renewals = 0
        self.audit = audit
        self._auditor = PIQPNodes(prob, eps=eps, sparse=sparse, gap_rel=gap_rel,
                                  max_iter=500) if audit is not None else None

    def mark_stale(self) -> None:
        """The problem's arrays changed: every solver reads them again at its next solve."""
        self._piqp.stale = True
        if self._piqp2 is not None:
            self._piqp2.stale = True
        if self._first is not None:
            self._first.stale = True
        self._proof.invalidate()
        self._rows = None
        if self._auditor is not None:
            self._auditor.stale = True

    def _meets(self, z: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> bool:
        """Whether ``z`` meets the node's bounds and rows within the tolerance."""
        p, tol = self.prob, self._feas_tol
        if self._rows is None:
            with np.errstate(invalid="ignore"):
                self._rows = (p.hl - tol * (1.0 + np.abs(p.hl)),
                              p.hu + tol * (1.0 + np.abs(p.hu)))
        # the bounds (an infinite one is met: its difference is -inf; NaN meets nothing)
        if not (np.maximum(lb - z, z - ub) <= tol * (1.0 + np.abs(z))).all():
            return False
        hl, hu = self._rows
        gz = p.G @ z
        if not ((gz <= hu) & (gz >= hl)).all():
            return False
        if p.A is not None and p.A.shape[0]:
            return not (np.abs(p.A @ z - p.b) > tol * (1.0 + np.abs(p.b))).any()
        return True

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

    def solve(self, lb: np.ndarray, ub: np.ndarray, start: object | None = None
              ) -> tuple[int, np.ndarray | None, int, float, object | None]:
        """Solve one node relaxation.

        Parameters
        ----------
        lb, ub : ndarray
            The node's variable bounds.
        start : object, optional
            The chosen adapter's warm start (the parent node's ``active``).

        Returns
        -------
        status : int
            :data:`OK`, :data:`INFEASIBLE` or :data:`FAILED` (the referee's verdict, or the
            chosen adapter's when it needs none).
        z : ndarray or None
            The solution.
        qp_solves : int
            QP solves spent (confirmations and second opinions included).
        dual_obj : float
            See :meth:`NodeSolver.solve`.
        active : object or None
            The warm start for this node's children (the chosen adapter's
            :meth:`NodeSolver.active_set`; None when PIQP solved the node).
        """
        if self._first is None:
            return (*self._piqp_solve(lb, ub), None)
        first = self._first
        root = first.stale
        st, z, dual = first.solve(lb, ub, start)
        if self.audit is not None:
            self._count(root, first)
        if st == OK and self._meets(z, lb, ub):
            return self._audited(lb, ub, (st, z, 1, dual, first.active_set()))
        if st == INFEASIBLE and self._proof.proves(lb, ub):
            self.proofs += 1
            return self._audited(lb, ub, (st, None, 1, dual, None))
        # a second opinion of the same solver without the state of its earlier solves
        self.renewals += 1
        first.renew()
        st, z, dual = first.solve(lb, ub)
        if st == OK and self._meets(z, lb, ub):
            return self._audited(lb, ub, (st, z, 2, dual, first.active_set()))
        self.rechecks += 1
        st2, z2, n2, dual2 = self._piqp_solve(lb, ub)
        return st2, z2, 2 + n2, dual2, None

    def _count(self, root: bool, first: NodeSolver) -> None:
        a = self.audit
        it = int(getattr(first, "iterations", 0))
        if root:
            a.roots += 1
            a.root_iterations += it
        else:
            a.children += 1
            a.child_iterations += it

    def _audited(self, lb: np.ndarray, ub: np.ndarray, answer: tuple) -> tuple:
        """``answer`` (the chosen adapter's, taken without PIQP), audited if asked for."""
        a = self.audit
        if a is None:
            return answer
        st, z = answer[0], answer[1]
        st_p, z_p, _ = self._auditor.solve(lb, ub)
        a.nodes += 1
        if st_p == FAILED:
            a.piqp_failed += 1
        elif st_p != st:
            a.disagreements += 1
        elif st == OK:
            p = self.prob
            f_p = p.objective(z_p)
            d = abs(p.objective(z) - f_p) / max(1.0, abs(f_p))
            a.max_rel_diff = max(a.max_rel_diff, d if d == d else math.inf)
        return answer
