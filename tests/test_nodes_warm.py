"""The node solvers' starts and checks: DAQP's warm starts give the node's solution from any
start, a rejected update is a failed node, infeasibility proofs by bound propagation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.control.mld import MLDParams
from cosim.solvers import NODE_SOLVERS, BranchAndBound, NodeProblem
from cosim.solvers.nodes import (
    FAILED,
    INFEASIBLE,
    OK,
    DAQPNodes,
    NodeAudit,
    PIQPNodes,
    RefereedNodes,
)
from cosim.solvers.propagate import InfeasibilityProof
from tests.mpc_instances import apply_case, build_mld, random_case

pytestmark = pytest.mark.skipif(not NODE_SOLVERS["daqp"].available(),
                                reason="daqp not installed")


def _ticks(count: int, seed: int):
    """One follower's MLD and ``count`` ticks of data written into it in turn."""
    prm = MLDParams.with_(horizon_steps=4, event_grid_points=5)
    rng = np.random.default_rng(seed)
    case = random_case(rng, prm, events=True, close=True)
    mld = build_mld(case, prm)
    for _ in range(count):
        apply_case(mld, random_case(rng, prm, vehicle=case.vehicle, r=len(case.in_neighbors),
                                    events=True, close=True))
        yield mld


def _boxes(p, rng: np.random.Generator, count: int):
    """Random node boxes of ``p``: integers fixed or left free, events narrowed on the grid."""
    ints = np.asarray(p.integer)
    for _ in range(count):
        lb, ub = p.lb.copy(), p.ub.copy()
        fix = ints[rng.random(ints.size) < 0.3]
        val = np.clip(rng.integers(0, 2, fix.size).astype(float), lb[fix], ub[fix])
        lb[fix] = ub[fix] = val
        yield lb, ub


def test_any_start_gives_the_nodes_solution() -> None:
    """The solution of a node does not depend on the active set DAQP starts from: the empty
    one, its parent's, another tick's or an arbitrary one (every constraint marked active on
    a random side) give the same objective as PIQP, and the same verdict."""
    rng = np.random.default_rng(5)
    checked = 0
    for mld in _ticks(6, 11):
        p = mld.qp
        daqp_nodes = DAQPNodes(p, eps=1e-9)
        piqp_nodes = PIQPNodes(p, eps=1e-9, max_iter=500)
        st0, z0, _ = daqp_nodes.solve(p.lb, p.ub)
        root_active = daqp_nodes.active_set()
        assert st0 == OK and root_active is not None
        arbitrary = daqp_nodes._sense.copy()
        mutable = arbitrary == 0
        arbitrary[mutable] = 1 | (2 * rng.integers(0, 2, mutable.sum(), dtype=np.int32))
        for lb, ub in _boxes(p, rng, 8):
            ref, zr, _ = piqp_nodes.solve(lb, ub)
            for start in (None, root_active, arbitrary):
                st, z, _ = daqp_nodes.solve(lb, ub, start)
                if ref == INFEASIBLE:
                    assert st != OK
                    continue
                assert ref == OK
                if st != OK:  # DAQP's false verdicts are the referee's to decide
                    continue
                assert np.all(z >= lb - 1e-8) and np.all(z <= ub + 1e-8)
                gz = p.G @ z
                assert np.all(gz <= p.hu + 1e-7 * (1 + np.abs(p.hu)))
                assert np.all(gz >= p.hl - 1e-7 * (1 + np.abs(p.hl)))
                fr = p.objective(zr)
                assert abs(p.objective(z) - fr) / max(1.0, abs(fr)) < 1e-7
                checked += 1
        daqp_nodes.stale = piqp_nodes.stale = True  # the next tick
    assert checked > 100


def test_a_rejected_update_is_a_failed_node_not_the_previous_solution() -> None:
    """DAQP rejects bounds with lb > ub (its update returns a negative flag and keeps the
    previous data: a solve would return the previous node's solution as optimal). The adapter
    reports the node failed; the next node is solved on its own data."""
    mld = next(_ticks(1, 2))
    p = mld.qp
    nodes = DAQPNodes(p, eps=1e-9)
    assert nodes.solve(p.lb, p.ub)[0] == OK
    lb, ub = p.lb.copy(), p.ub.copy()
    j = int(np.asarray(p.integer)[0])
    lb[j], ub[j] = 1.0, 0.0
    st, z, dual = nodes.solve(lb, ub, nodes.active_set())
    assert (st, z, dual) == (FAILED, None, math.inf) and nodes.active_set() is None
    st, z, _ = nodes.solve(p.lb, p.ub)
    ref = PIQPNodes(p, eps=1e-9).solve(p.lb, p.ub)
    assert st == OK and abs(p.objective(z) - p.objective(ref[1])) < 1e-6 * max(
        1.0, abs(p.objective(ref[1])))


def test_warm_started_search_agrees_with_piqp_tick_by_tick() -> None:
    """The persistent search with warm-started DAQP nodes (roots from the previous tick's
    root, children from their parents) and its PIQP twin: the same optima over a sequence of
    ticks."""
    gen = _ticks(12, 7)
    mld = next(gen)
    bb = BranchAndBound(mld.qp, node_solver="daqp")
    twin = bb.twin("piqp")
    for _ in gen:
        a, b = bb.solve(), twin.solve()
        assert a.status == b.status
        if a.status == "optimal":
            assert abs(a.objective - b.objective) / max(1.0, abs(b.objective)) < 1e-6


def _qp(G, hl, hu, lb, ub) -> NodeProblem:
    n = len(lb)
    return NodeProblem(P=np.asfortranarray(np.eye(n)), c=np.zeros(n),
                       G=np.asfortranarray(np.array(G, dtype=float)),
                       hl=np.array(hl, dtype=float), hu=np.array(hu, dtype=float),
                       lb=np.array(lb, dtype=float), ub=np.array(ub, dtype=float),
                       integer=np.empty(0, dtype=np.int64))


def test_infeasibility_proof() -> None:
    """Proven: a row no point of the box meets (x0 + x1 <= 0.5 with x0 >= 1, x1 >= 0); one
    that needs a column tightened first (x0 <= x1, x1 <= 0.5 with x1 unbounded above, x0 >=
    1); crossing bounds. Not proven: a box that meets the rows within the tolerance (a row
    violated by less than it), and random feasible problems."""
    inf = math.inf
    assert InfeasibilityProof(_qp([[1, 1]], [-inf], [0.5], [1, 0], [2, 1]), 1e-8).proves(
        np.array([1.0, 0.0]), np.array([2.0, 1.0]))
    chain = _qp([[1, -1], [0, 1]], [-inf, -inf], [0.0, 0.5], [1, 0], [2, inf])
    assert InfeasibilityProof(chain, 1e-8).proves(chain.lb, chain.ub)
    assert not InfeasibilityProof(chain, 1e-8, rounds=1).proves(chain.lb, chain.ub)
    assert InfeasibilityProof(chain, 1e-8).proves(np.array([1.0, 0.0]), np.array([0.5, 1.0]))
    near = _qp([[1, 1]], [-inf], [1.0 - 1e-9], [0.5, 0.5], [1, 1])
    assert not InfeasibilityProof(near, 1e-8).proves(near.lb, near.ub)
    rng = np.random.default_rng(0)
    for _ in range(200):
        n, m = 6, 9
        G = rng.normal(size=(m, n)) * (rng.random((m, n)) < 0.4)
        lb = np.where(rng.random(n) < 0.2, -inf, rng.uniform(-2, 0, n))
        ub = np.where(rng.random(n) < 0.2, inf, rng.uniform(0, 2, n))
        x = np.clip(rng.normal(size=n), np.maximum(lb, -2), np.minimum(ub, 2))
        gx = G @ x
        hl = np.where(rng.random(m) < 0.3, -inf, gx - rng.uniform(0, 0.1, m))
        hu = np.where(rng.random(m) < 0.3, inf, gx + rng.uniform(0, 0.1, m))
        hu[0] = hl[0] = gx[0]  # an equality-like row met exactly
        assert not InfeasibilityProof(_qp(G, hl, hu, lb, ub), 1e-8).proves(lb, ub)


def _audited_ticks(count: int, seed: int) -> NodeAudit:
    audit = NodeAudit()
    gen = _ticks(count, seed)
    mld = next(gen)
    bb = BranchAndBound(mld.qp, node_solver="daqp", audit=audit)
    for _ in gen:
        bb.solve()
    return audit


def test_the_node_audit_catches_wrong_solutions_from_a_stale_start(monkeypatch) -> None:
    """The replay's node audit (every node answer taken without PIQP solved by PIQP too)
    is clean for the warm-started adapter, and catches the 2026-12-23 class of bug: a warm
    start on stale data (here: a node with a start solved without its new bounds, so DAQP
    returns the previous node's solution), even where the solution check is fooled (here:
    switched off)."""
    clean = _audited_ticks(40, 4)
    assert clean.children > 20 and clean.nodes >= clean.roots + clean.children - 5
    assert clean.max_rel_diff < 1e-6 and clean.disagreements == 0
    solve = DAQPNodes.solve

    def stale(self, lb, ub, start=None):
        if start is not None and not self.stale:  # the previous node's bounds kept
            x, _, flag, _ = self.model.solve()
            return (OK, np.array(x), math.inf) if flag >= 1 else (FAILED, None, math.inf)
        return solve(self, lb, ub, start)

    monkeypatch.setattr(DAQPNodes, "solve", stale)
    monkeypatch.setattr(RefereedNodes, "_meets", lambda self, z, lb, ub: True)
    wrong = _audited_ticks(40, 4)
    assert wrong.max_rel_diff > 1e-6 or wrong.disagreements > 0
