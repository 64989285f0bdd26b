"""What every node-solver adapter is: the :class:`NodeSolver` protocol and its verdicts."""

from __future__ import annotations

from typing import ClassVar, Protocol

import numpy as np

from ..problem import NodeProblem

__all__ = ["NodeSolver", "OK", "INFEASIBLE", "FAILED"]

OK, INFEASIBLE, FAILED = 0, 1, 2
"""Node verdicts: solved, infeasible, failed (iteration limit, numerical trouble)."""


class NodeSolver(Protocol):
    """A QP solver at the nodes of one :class:`NodeProblem`.

    It is set up once on the problem; when the problem's arrays change (a new tick) its owner
    sets :attr:`stale` and it reads them again at its next solve; per node only the variable
    bounds change, and the node may come with a warm start its parent's solve produced.

    Attributes
    ----------
    name : str
        Its key in :data:`cosim.solvers.NODE_SOLVERS` (and in ``controller.smpc.node_solver``).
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

    def renew(self) -> None:
        """Forget every state earlier solves left: set up afresh at the next solve."""
        ...

    def active_set(self) -> object | None:
        """A warm start for the children of the last node solved: the adapter's own token
        (e.g. an active set), to be passed back as ``start``; None when it has none (or the
        last solve did not succeed)."""
        ...

    def solve(self, lb: np.ndarray, ub: np.ndarray,
              start: object | None = None) -> tuple[int, np.ndarray | None, float]:
        """Solve the node with variable bounds ``lb``, ``ub``, starting from ``start`` (an
        :meth:`active_set` of this adapter, normally the parent's; None: its default start).
        The solution must not depend on ``start`` beyond the solver's tolerances.

        Returns
        -------
        status : int
            :data:`OK`, :data:`INFEASIBLE` or :data:`FAILED`.
        z : ndarray or None
            The solution (an array the caller owns), None unless solved.
        dual_obj : float
            The dual objective of the solution (a lower bound on the node's optimum), or
            ``inf`` when the solution is exact (an active-set solver): the node's bound is
            then its primal objective.
        """
        ...
