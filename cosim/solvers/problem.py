"""The problem the branch-and-bound works on, and the result it returns.

:class:`NodeProblem` is a convex QP with integrality marks (the MLD writes its arrays in place
every tick); :class:`EventBlock` describes its reformulated event groups (continuous deviations
``e_k`` on a grid with epigraph variables ``t_k``); :class:`BnBResult` is the outcome of one
solve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["EventBlock", "NodeProblem", "BnBResult"]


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
        return float(z @ (0.5 * (self.P @ z) + self.c))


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
        The solution (export variable order for :func:`cosim.solvers.solve`, problem order
        otherwise).
    objective : float
        Objective of ``x`` (``inf`` without one).
    nodes : int
        Nodes whose relaxation was solved.
    qp_solves : int
        QP solves, PIQP re-checks of DAQP's nodes included.
    time_s : float
        Wall time of the solve (s).
    bound : float
        Lower bound on the optimum proven at the end.
    info : dict
        Diagnostics: ``failures`` (node QPs that failed), ``propagated`` (nodes closed by
        bound propagation), ``rechecks`` (PIQP re-solves of another node solver's nodes),
        ``proofs`` (its infeasibility verdicts accepted on a propagation proof), ``renewals``
        (its second opinions from a renewed model);
        :func:`cosim.solvers.solve` adds ``reformulated`` (or ``error``).
    """

    status: str
    x: np.ndarray | None
    objective: float
    nodes: int
    qp_solves: int
    time_s: float
    bound: float = -math.inf
    info: dict[str, Any] = field(default_factory=dict)
