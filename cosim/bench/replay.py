"""The tick replay: every follower tick of a closed-loop run solved again by a shadow solver.

The run is the ordinary one (its controllers' solves decide it, its outputs are unchanged).
After each follower tick the engine offers the controller to a sink
(``cosim.simulate.run(scenario, miqp_dump=sink)``); :class:`ShadowSolves` keeps, per
follower, a twin of the controller's :class:`~cosim.solvers.BranchAndBound` with another node
solver (:meth:`~cosim.solvers.BranchAndBound.twin`: the same problem object and options),
alive over the run, and solves the problem the controller has just solved (its arrays still
hold the tick's data). A persistent twin sees the same sequence of data as the controller's
solver, so the check covers what a fresh solve per tick would not: the node solvers' state
carried from tick to tick and node to node.

Reported per run: follower ticks, ticks compared (both optimal), the largest relative
objective difference ``|f_shadow - f_run| / max(1, |f_run|)`` and where, the ticks whose
statuses differ, and the node-limit ticks of each. Command: ``cosim bench mpc -o
replay="channel.per=0.6;topology.r=9"`` (see :func:`cosim.bench.mpc.run_benchmark`).

A tick's optimum can be right while some of its node answers were wrong (a wrong node
solution from a mishandled warm start may only cost nodes, or be pruned away). So the node
answers are audited too: a second twin with the run's own node solver (the same data in the
same order, hence the same warm starts and solver states as the run's: its tick results are
checked to equal the run's bit for bit) has every node answer it takes without PIQP solved by
PIQP as well (:class:`~cosim.solvers.nodes.NodeAudit`): the largest relative difference of
the node optima and the nodes whose verdicts differ. The run's own counters are summed too
(nodes, QP solves, PIQP re-checks, infeasibility proofs, renewals) and the audited twin's
iterations per root and per further node.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

from ..solvers import NODE_SOLVERS, BranchAndBound
from ..solvers.nodes import NodeAudit, node_solver_class

__all__ = ["ShadowSolves", "TickDisagreement", "replay_run"]


@dataclass(frozen=True, slots=True)
class TickDisagreement:
    """One follower tick whose shadow solve returned another status."""

    vehicle: int
    tick: int
    status: str
    shadow_status: str
    objective: float
    shadow_objective: float


class ShadowSolves:
    """A sink for ``cosim.simulate.run(..., miqp_dump=)``: every follower tick solved again.

    Parameters
    ----------
    shadow : str, optional
        The shadow's node solver (a key of :data:`cosim.solvers.NODE_SOLVERS`); default: the
        first installed one other than the controller's.
    audit : bool
        Audit the node answers of the run's node solver (see the module); not done when it
        is PIQP.

    Attributes
    ----------
    node_solvers : tuple of str or None
        (the run's, the shadow's) node solver, once a tick was offered.
    ticks : int
        Follower ticks compared (a tick whose update or solve raised is counted in
        ``no_result`` instead; a controller without a branch-and-bound is skipped).
    compared : int
        Ticks where both the run and the shadow are optimal: their objectives compared.
    max_rel_diff : float
        The largest relative objective difference over the compared ticks (NaN counts as inf).
    worst : tuple of int or None
        (vehicle, tick) of that difference.
    disagreements : list of TickDisagreement
        The ticks whose statuses differ.
    node_limit_ticks, shadow_node_limit_ticks : int
        Ticks at the node limit, in the run and in the shadow.
    node_audit : NodeAudit or None
        The audit of the node answers (None without one).
    twin_mismatches : int
        Ticks whose audited twin's result differs from the run's (status or objective).
    run_counts : dict
        The run's nodes, QP solves, PIQP re-checks, proofs and renewals, summed over its
        ticks.
    """

    def __init__(self, shadow: str | None = None, audit: bool = True):
        if shadow is not None:
            node_solver_class(shadow, "shadow")
        self.shadow = shadow
        self.node_solvers: tuple[str, str] | None = None
        self.ticks = self.compared = self.no_result = 0
        self.max_rel_diff = 0.0
        self.worst: tuple[int, int] | None = None
        self.disagreements: list[TickDisagreement] = []
        self.node_limit_ticks = self.shadow_node_limit_ticks = 0
        self._twins: dict[int, BranchAndBound] = {}
        self._audit_on = audit
        self.node_audit: NodeAudit | None = None
        self._audited: dict[int, BranchAndBound] = {}
        self.twin_mismatches = 0
        self.run_counts = {"nodes": 0, "qp_solves": 0, "rechecks": 0, "proofs": 0,
                           "renewals": 0}

    def _twin(self, vehicle: int, bnb: BranchAndBound) -> BranchAndBound:
        """The vehicle's shadow, built on its first tick (or for a new controller)."""
        twin = self._twins.get(vehicle)
        if twin is None or twin.problem is not bnb.problem:
            other = self.shadow or next(n for n, a in NODE_SOLVERS.items()
                                        if n != bnb.node_solver and a.available())
            twin = self._twins[vehicle] = bnb.twin(other)
            self.node_solvers = (bnb.node_solver, other)
        return twin

    def _audited_twin(self, vehicle: int, bnb: BranchAndBound) -> BranchAndBound | None:
        """The vehicle's audited twin (the run's node solver), built on its first tick."""
        if not self._audit_on or bnb.node_solver == "piqp":
            return None
        twin = self._audited.get(vehicle)
        if twin is None or twin.problem is not bnb.problem:
            if self.node_audit is None:
                self.node_audit = NodeAudit()
            twin = self._audited[vehicle] = bnb.twin(bnb.node_solver, audit=self.node_audit)
        return twin

    def offer(self, vehicle: int, tick: int, controller: Any) -> None:
        """Called after follower ``vehicle``'s tick ``tick``: solve it again, compare."""
        bnb = getattr(controller, "bnb", None)
        if not isinstance(bnb, BranchAndBound):
            return
        res = controller.last_result
        if res is None:  # the tick's update or solve raised (the controller applied u_min)
            self.no_result += 1
            return
        counts = self.run_counts
        counts["nodes"] += res.nodes
        counts["qp_solves"] += res.qp_solves
        for k in ("rechecks", "proofs", "renewals"):
            counts[k] += int(res.info.get(k, 0))
        audited = self._audited_twin(vehicle, bnb)
        if audited is not None:
            again = audited.solve()
            if again.status != res.status or not (again.objective == res.objective or (
                    math.isnan(again.objective) and math.isnan(res.objective))):
                self.twin_mismatches += 1
        shadow = self._twin(vehicle, bnb).solve()
        self.ticks += 1
        self.node_limit_ticks += res.status == "node_limit"
        self.shadow_node_limit_ticks += shadow.status == "node_limit"
        if res.status != shadow.status:
            self.disagreements.append(TickDisagreement(
                int(vehicle), int(tick), res.status, shadow.status, float(res.objective),
                float(shadow.objective)))
        elif res.status == "optimal":
            self.compared += 1
            d = abs(shadow.objective - res.objective) / max(1.0, abs(res.objective))
            if math.isnan(d):
                d = math.inf
            if d > self.max_rel_diff or self.worst is None:
                self.max_rel_diff = d
                self.worst = (int(vehicle), int(tick))

    def summary(self) -> dict[str, Any]:
        """The figures as a plain dict (the attributes; ``status_disagreements``: their
        count, ``disagreements`` and ``node_audit``: as dicts)."""
        return {"node_solvers": self.node_solvers, "ticks": self.ticks,
                "compared": self.compared, "no_result": self.no_result,
                "max_rel_diff": self.max_rel_diff, "worst": self.worst,
                "status_disagreements": len(self.disagreements),
                "disagreements": [asdict(d) for d in self.disagreements],
                "node_limit_ticks": self.node_limit_ticks,
                "shadow_node_limit_ticks": self.shadow_node_limit_ticks,
                "run_counts": dict(self.run_counts),
                "node_audit": asdict(self.node_audit) if self.node_audit is not None else None,
                "twin_mismatches": self.twin_mismatches}


def replay_run(scenario: Any, shadow: str | None = None, audit: bool = True) -> dict[str, Any]:
    """Run a scenario with every follower tick also solved by a shadow (see the module).

    Parameters
    ----------
    scenario : cosim.config.Scenario
        The run (its follower controller should be the SMPC: a linear one offers nothing).
    shadow : str, optional
        The shadow's node solver (default: the first installed one other than the run's).
    audit : bool
        Audit the node answers too (see the module).

    Returns
    -------
    dict
        :meth:`ShadowSolves.summary` plus ``wall_s`` (the run with its shadow solves).
    """
    from ..simulate import run

    sink = ShadowSolves(shadow, audit=audit)
    t0 = time.perf_counter()
    run(scenario, miqp_dump=sink)
    return {**sink.summary(), "wall_s": time.perf_counter() - t0}
