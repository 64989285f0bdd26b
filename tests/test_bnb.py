"""Our branch-and-bound (cosim/solvers) against enumeration and SCIP."""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from cosim.control.mld import MLDParams
from cosim.control.params import SMPCConfig
from cosim.solvers import MIQP, NODE_SOLVERS, BranchAndBound, NodeProblem, solve
from cosim.solvers.nodes import node_solver_class
from cosim.solvers.reference import enumerate_miqp, scip_available, scip_solve
from tests.conftest import first_reading
from tests.mpc_instances import apply_case, build_mld, generate_instances, random_case


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(1.0, abs(b))


def _small_instances(horizon: int, count: int, seed: int, points: int = 5):
    prm = MLDParams.with_(horizon_steps=horizon, event_grid_points=points)
    rng = np.random.default_rng(seed)
    cache: dict = {}
    out = []
    for _ in range(count):
        case = random_case(rng, prm)
        mld = build_mld(case, prm, cache)
        apply_case(mld, case)
        out.append((mld, case, mld.export()))
    return out


@pytest.mark.parametrize("horizon,count,seed,points", [(2, 40, 0, 5), (3, 25, 1, 5),
                                                       (2, 15, 2, 11)])
def test_optimum_equals_exhaustive_enumeration(horizon: int, count: int, seed: int,
                                               points: int) -> None:
    checked_events = 0
    for mld, case, ex in _small_instances(horizon, count, seed, points):
        ref = enumerate_miqp(ex, max_assignments=10**6)
        assert ref["status"] == "optimal"
        # the generic entry point on the exported matrices
        res = solve(ex)
        assert res.status == "optimal"
        assert res.info["reformulated"]
        assert _rel(res.objective, ref["objective"]) < 1e-6
        assert ex.violation(res.x) < 1e-6
        assert res.objective == pytest.approx(ex.objective(res.x), rel=1e-12)
        # the controller's persistent path on the internal problem (the MLD is shared by
        # the cases of one vehicle: write this case again)
        apply_case(mld, case)
        fast = BranchAndBound(mld.qp).solve()
        assert _rel(ex.objective(mld.to_export(fast.x)), ref["objective"]) < 1e-6
        # plain branching on every binary (no event reformulation) agrees too
        plain = solve(ex, reformulate=False)
        assert not plain.info["reformulated"]
        assert _rel(plain.objective, ref["objective"]) < 1e-6
        if NODE_SOLVERS["daqp"].available():
            d = solve(ex, node_solver="daqp")
            assert _rel(d.objective, ref["objective"]) < 1e-6
        checked_events += int(np.any(ex.ub[ex.extras["event_groups"]] > 0.5)
                              and ref["assignments"] > 2 ** 4)
    assert checked_events >= count // 3


@pytest.mark.slow
def test_presolve_is_exact_and_unpresolved_modes_match_enumeration() -> None:
    """Without the mode presolve the modes at k >= 1 are free (harder instances): the optimum
    still equals enumeration, and equals the presolved problem's optimum."""
    prm = MLDParams.with_(horizon_steps=3, event_grid_points=5)
    rng = np.random.default_rng(6)
    cache: dict = {}
    free_modes = 0
    for _ in range(20):
        case = random_case(rng, prm)
        mld = build_mld(case, prm, cache)
        apply_case(mld, case, presolve=False)
        ex = mld.export()
        ref = enumerate_miqp(ex, max_assignments=10**6)
        res = solve(ex)
        assert _rel(res.objective, ref["objective"]) < 1e-6
        apply_case(mld, case, presolve=True)
        pre = solve(mld.export())
        assert _rel(pre.objective, ref["objective"]) < 1e-6
        free_modes += int(np.sum(ex.ub[np.r_[mld.ide[1:], mld.idv[1:]]]
                                 > ex.lb[np.r_[mld.ide[1:], mld.idv[1:]]]))
    assert free_modes == 20 * 4


SAFETY_OPTIONS: dict[str, dict] = {
    "derived_weight": {"slack_linear_weight": -1.0},
    "chance_gap": {"gap_constraint": "chance"},
    "terminal": {"terminal_safety": True},
    "hop_decay": {"hop_decay": 0.5},
    "eb_hold": {"eb_hold_below_guard": True},
    "safe_stop": {"safe_stop": True},
    "eb_margin": {"eb_predict_margin_m": 0.3},
    "all": {"slack_linear_weight": -1.0, "gap_constraint": "chance", "terminal_safety": True,
            "hop_decay": 0.5, "eb_hold_below_guard": True, "leader_input_min_mps2": -3.0,
            "safe_stop": True, "eb_predict_margin_m": 0.3},
}
"""The MIQP's safety options (issue 11), each alone and all together."""


def _option_live(mld, option: str) -> bool:
    """The option changes something in this tick's problem (its rows are not dropped)."""
    qp, rows = mld.qp, mld._row_slices
    checks = {
        "derived_weight": lambda: qp.ub[mld.i_s] > 0.0 or qp.ub[mld.i_sv] > 0.0,
        "chance_gap": lambda: (mld.tick.events_active
                               and bool(np.isfinite(qp.hl[rows["gap"]]).any())),
        "terminal": lambda: bool(np.isfinite(qp.hl[rows["terminal"]]).any()),
        "hop_decay": lambda: len(mld.in_neighbors) >= 2,
        "eb_hold": lambda: bool(np.isfinite(qp.hu[rows["eb_hold"]]).any()),
        "safe_stop": lambda: mld.tick.eb_safe_stop or qp.ub[mld.iu[0]] < 3.0 - 1e-9,
        "eb_margin": lambda: mld.tick.ref_active,  # every predicted mode boundary moves
    }
    if option == "all":
        return any(f() for f in checks.values())
    return bool(checks[option]())


def _option_instances(option: str, horizon: int, count: int, seed: int, points: int = 5,
                      presolve: bool = True):
    """``count`` small instances on which the option is live (most with the predecessor
    close ahead: the gap, terminal and EB-hold rows are then in the problem)."""
    prm = MLDParams.with_(horizon_steps=horizon, event_grid_points=points, **SAFETY_OPTIONS[option])
    rng = np.random.default_rng(seed)
    cache: dict = {}
    out = []
    for _ in range(100 * count):
        case = random_case(rng, prm, close=bool(rng.random() < 0.8))
        mld = build_mld(case, prm, cache)
        apply_case(mld, case)
        if _option_live(mld, option):
            apply_case(mld, case, presolve=presolve)
            out.append((mld, case, mld.export()))
            if len(out) == count:
                break
    assert len(out) == count, (option, len(out))
    return out


@pytest.mark.parametrize("option", list(SAFETY_OPTIONS))
@pytest.mark.parametrize("horizon,count,seed", [(2, 10, 30), (3, 6, 31)])
def test_safety_options_equal_exhaustive_enumeration(option: str, horizon: int, count: int,
                                                     seed: int) -> None:
    """With each safety option on (its rows live), our optimum is the enumerated one: the
    generic entry point on the export, the controller's persistent path, plain branching."""
    for mld, case, ex in _option_instances(option, horizon, count, seed):
        ref = enumerate_miqp(ex, max_assignments=10**6)
        assert ref["status"] == "optimal"
        res = solve(ex)
        assert res.status == "optimal" and res.info["reformulated"]
        assert _rel(res.objective, ref["objective"]) < 1e-6, (option, res.objective, ref)
        assert ex.violation(res.x) < 1e-6
        apply_case(mld, case)
        fast = BranchAndBound(mld.qp).solve()
        assert _rel(ex.objective(mld.to_export(fast.x)), ref["objective"]) < 1e-6
        assert _rel(solve(ex, reformulate=False).objective, ref["objective"]) < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("option", list(SAFETY_OPTIONS))
def test_safety_options_presolve_is_exact(option: str) -> None:
    """Without the mode presolve (modes free, no rows dropped, the terminal secant the same)
    each option's problem still has the enumerated optimum, and it equals the presolved
    problem's."""
    for mld, case, ex in _option_instances(option, 3, 6, 32, presolve=False):
        ref = enumerate_miqp(ex, max_assignments=10**6)
        assert _rel(solve(ex).objective, ref["objective"]) < 1e-6
        apply_case(mld, case, presolve=True)
        assert _rel(solve(mld.export()).objective, ref["objective"]) < 1e-6


def test_enumeration_can_fail_the_comparison() -> None:
    """The comparison is able to fail: a wrong objective is detected."""
    mld, _, ex = _small_instances(2, 1, 3)[0]
    ref = enumerate_miqp(ex)
    bad = MIQP(ex.P, ex.c + 0.1, ex.A_eq, ex.b_eq, ex.G, ex.h, ex.lb, ex.ub, ex.integer,
               dict(ex.extras))
    assert _rel(solve(bad).objective, ref["objective"]) > 1e-6


def test_infeasible_instances_are_reported() -> None:
    mld, _, ex = _small_instances(3, 1, 4)[0]
    # (a) chance budget below the cheapest trajectory: the reformulated path
    chance = int(np.flatnonzero(np.any(ex.G[:, ex.extras["event_groups"].ravel()] != 0,
                                       axis=1))[0])
    h = ex.h.copy()
    h[chance] = 0.9 * ex.extras["event_groups"].shape[0] * np.min(
        ex.G[chance, ex.extras["event_groups"].ravel()])
    inf_a = MIQP(ex.P, ex.c, ex.A_eq, ex.b_eq, ex.G, h, ex.lb, ex.ub, ex.integer,
                 dict(ex.extras))
    ra = solve(inf_a)
    assert ra.status == "infeasible" and ra.x is None and math.isinf(ra.objective)
    assert enumerate_miqp(inf_a)["status"] == "infeasible"
    # (b) integer-infeasible although the relaxation is feasible: 0.3 <= w <= 0.7
    w = int(ex.extras["event_groups"][0, 0])
    rows = np.zeros((2, ex.n))
    rows[0, w], rows[1, w] = 1.0, -1.0
    inf_b = MIQP(ex.P, ex.c, ex.A_eq, ex.b_eq, np.vstack([ex.G, rows]),
                 np.r_[ex.h, 0.7, -0.3], ex.lb, ex.ub, ex.integer, dict(ex.extras))
    rb = solve(inf_b)
    assert not rb.info["reformulated"]  # the extra rows on w defeat the reformulation
    assert rb.status == "infeasible"
    # (c) the persistent path
    qp = mld.qp
    old = qp.hu[mld.m_core]  # the chance row
    qp.hu[mld.m_core] = 0.5
    assert BranchAndBound(qp).solve().status == "infeasible"
    qp.hu[mld.m_core] = old
    assert BranchAndBound(qp).solve().status == "optimal"


def test_node_limit_is_honoured_and_flagged() -> None:
    rng = np.random.default_rng(8)
    prm = MLDParams()
    found = 0
    for _ in range(200):
        case = random_case(rng, prm, events=True)
        mld = build_mld(case, prm)
        apply_case(mld, case)
        full = BranchAndBound(mld.qp).solve()
        if full.nodes < 6:
            continue
        lim = BranchAndBound(mld.qp, node_limit=3).solve()
        assert lim.status == "node_limit"
        assert lim.nodes <= 3
        assert lim.bound <= full.objective + 1e-9
        if lim.x is not None:
            assert lim.objective >= full.objective - 1e-9 * max(1.0, abs(full.objective))
        found += 1
        if found >= 5:
            break
    assert found >= 5


def test_result_fields_and_generic_miqp() -> None:
    """solve on a hand-made MIQP without any event metadata."""
    # min (x0 - 0.4)^2 + (x1 - 1.6)^2 + x2, x0 binary, x1 integer in [0, 3], x0 + x1 <= 2
    P = np.diag([2.0, 2.0, 0.0])
    c = np.array([-0.8, -3.2, 1.0])
    G = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    h = np.array([2.0, 0.0])
    m = MIQP(P, c, np.zeros((0, 3)), np.zeros(0), G, h, np.array([0.0, 0.0, 0.0]),
             np.array([1.0, 3.0, 5.0]), np.array([0, 1]))
    r = solve(m)
    assert r.status == "optimal"
    assert np.allclose(r.x, [0.0, 2.0, 0.0], atol=1e-7)
    assert r.objective == pytest.approx(m.objective(r.x))
    assert r.nodes >= 1 and r.qp_solves >= r.nodes and r.time_s > 0.0


def test_tiny_coefficient_row_on_a_binary_is_not_infeasible() -> None:
    """A row with a tiny coefficient on a single binary and a row bound that is zero up to
    rounding (a tight big-M at a mode threshold, met in a real PER 0, 3-look-ahead run):
    8.6e-7 * z <= -3.6e-15 holds at z = 0 within the feasibility tolerance. Turned into a
    bound without that tolerance it read z <= -4.1e-9, an empty integer range."""
    # min (x - 1)^2 + z, z binary
    P = np.diag([2.0, 0.0])
    c = np.array([-2.0, 1.0])
    G = np.array([[0.0, 8.63892356761653e-07], [1.0, 0.0]])
    h = np.array([-3.552713678800501e-15, 5.0])
    m = MIQP(P, c, np.zeros((0, 2)), np.zeros(0), G, h, np.array([-5.0, 0.0]),
             np.array([5.0, 1.0]), np.array([1]))
    r = solve(m)
    assert r.status == "optimal"
    assert np.allclose(r.x, [1.0, 0.0], atol=1e-7)


def test_node_solver_registry() -> None:
    """One registry of node-solver adapters, read-only, each with its availability check."""
    assert set(NODE_SOLVERS) == {"piqp", "daqp"}
    with pytest.raises(TypeError):
        NODE_SOLVERS["other"] = NODE_SOLVERS["piqp"]  # type: ignore[index]
    for name, adapter in NODE_SOLVERS.items():
        assert adapter.name == name and isinstance(adapter.available(), bool)
    assert NODE_SOLVERS["piqp"].available() and NODE_SOLVERS["piqp"].extra == ""
    assert NODE_SOLVERS["daqp"].extra == "daqp"
    with pytest.raises(ValueError, match="node_solver must be one of 'piqp', 'daqp', got 'nope'"):
        BranchAndBound(_two_variable_qp(-1.0), node_solver="nope")
    # the configuration's choices are the registry's names
    assert SMPCConfig.__dataclass_fields__["node_solver"].metadata["choices"] == ("piqp", "daqp")


def test_a_node_solver_that_is_not_installed_is_named_with_the_choices(monkeypatch) -> None:
    monkeypatch.setattr(NODE_SOLVERS["daqp"], "available", staticmethod(lambda: False))
    with pytest.raises(ValueError, match=r"controller.smpc.node_solver = 'daqp': .*"
                       r"cosim\[daqp\].*installed: 'piqp'"):
        node_solver_class("daqp", "controller.smpc.node_solver")
    assert node_solver_class("piqp") is NODE_SOLVERS["piqp"]


def _two_variable_qp(h: float) -> NodeProblem:
    """min (x0 - 1)^2 + (x1 - 1)^2 s.t. x0 + x1 <= h, 0 <= x <= 1 (infeasible for h < 0)."""
    return NodeProblem(P=np.asfortranarray(np.diag([2.0, 2.0])), c=np.array([-2.0, -2.0]),
                       G=np.asfortranarray([[1.0, 1.0]]), hl=np.array([-math.inf]),
                       hu=np.array([h]), lb=np.zeros(2), ub=np.ones(2),
                       integer=np.empty(0, dtype=np.int64))


@pytest.mark.skipif(not NODE_SOLVERS["daqp"].available(), reason="daqp not installed")
def test_daqp_infeasible_verdict_is_proven_or_confirmed_by_piqp() -> None:
    """DAQP's infeasibility verdict is taken when bound propagation proves it (here: x >= 0
    and x0 + x1 <= -1), else a renewed DAQP and then PIQP decide (x free, x0 + x1 <= -1 and
    x0 + x1 >= 1: no row's activity is bounded, propagation cannot tell)."""
    r = BranchAndBound(_two_variable_qp(-1.0), node_solver="piqp").solve()
    assert r.status == "infeasible" and r.qp_solves == 1
    d = BranchAndBound(_two_variable_qp(-1.0), node_solver="daqp").solve()
    assert d.status == "infeasible" and d.qp_solves == 1  # DAQP's verdict, proven
    assert d.info["proofs"] == 1 and d.info["rechecks"] == 0
    free = NodeProblem(P=np.asfortranarray(np.eye(2)), c=np.zeros(2),
                       G=np.asfortranarray([[1.0, 1.0], [1.0, 1.0]]),
                       hl=np.array([-math.inf, 1.0]), hu=np.array([-1.0, math.inf]),
                       lb=np.full(2, -math.inf), ub=np.full(2, math.inf),
                       integer=np.empty(0, dtype=np.int64))
    u = BranchAndBound(free, node_solver="daqp").solve()
    assert u.status == "infeasible" and u.qp_solves == 3  # DAQP, DAQP renewed, PIQP
    assert u.info["proofs"] == 0 and u.info["renewals"] == 1 and u.info["rechecks"] == 1
    ok = BranchAndBound(_two_variable_qp(1.0), node_solver="daqp").solve()
    assert ok.status == "optimal" and ok.qp_solves == 1
    assert np.allclose(ok.x, [0.5, 0.5], atol=1e-7)


def test_twin_solves_the_same_problem_with_another_node_solver() -> None:
    prm = MLDParams.with_(horizon_steps=3, event_grid_points=5)
    rng = np.random.default_rng(8)
    case = random_case(rng, prm, events=True)
    mld = build_mld(case, prm)
    bb = BranchAndBound(mld.qp, node_solver="daqp", node_limit=777, gap_rel=1e-12)
    twin = bb.twin("piqp")
    assert twin.problem is bb.problem and twin.node_solver == "piqp"
    assert twin.node_limit == 777 and twin._opts == {**bb._opts, "node_solver": "piqp"}
    for _ in range(3):  # persistent: new data each time, both solvers kept
        apply_case(mld, random_case(rng, prm, vehicle=case.vehicle, r=len(case.in_neighbors)))
        a, b = bb.solve(), twin.solve()
        assert a.status == b.status == "optimal"
        assert _rel(a.objective, b.objective) < 1e-6
    with pytest.raises(ValueError, match="node_solver must be one of"):
        bb.twin("nope")


def test_the_tick_replay_command_on_a_short_run() -> None:
    """``cosim bench mpc -o replay=...``: every follower tick compared, reported."""
    from cosim.bench.mpc import report_markdown, run_benchmark

    res = run_benchmark(replay="duration_s=1;topology.r=2|duration_s=0.5;controller.name=linear",
                        shadow="piqp")
    smpc, linear = res["replay"]
    assert smpc["node_solvers"] == ("daqp", "piqp") and smpc["ticks"] == 9 * 10
    assert smpc["status_disagreements"] == 0 and smpc["max_rel_diff"] < 1e-6
    assert linear["ticks"] == 0 and linear["node_solvers"] is None  # nothing to replay
    md = report_markdown(res)
    assert "| duration_s = 1, topology.r = 2 (1 s) | daqp / piqp | 90 | 90 |" in md
    with pytest.raises(ValueError, match="shadow must be one of"):
        run_benchmark(replay="duration_s=1", shadow="nope")


@pytest.mark.slow
def test_the_tick_replay_finds_no_disagreement_between_the_node_solvers() -> None:
    """Every follower tick of a closed-loop run also solved by a persistent shadow with the
    other node solver (PIQP vs the default DAQP): the same statuses and optima."""
    from cosim.bench.replay import replay_run
    from cosim.config import Scenario

    sc = Scenario(duration_s=10.0).with_overrides({"channel.per": 0.5, "topology.r": 3})
    rep = replay_run(sc)
    assert rep["node_solvers"] == ("daqp", "piqp")
    assert rep["ticks"] == 9 * 100 and rep["no_result"] == 0
    assert rep["status_disagreements"] == 0, rep["disagreements"]
    assert rep["compared"] == rep["ticks"] - rep["node_limit_ticks"]
    assert rep["max_rel_diff"] < 1e-6, (rep["max_rel_diff"], rep["worst"])


def _scip_job(miqp: MIQP) -> dict:
    # SCIP stops on a node limit, not a wall-clock limit, so which instances it proves optimal
    # does not depend on the machine's load (the time limit is only a safety net)
    return scip_solve(miqp, gap=1e-7, feastol=1e-6, time_limit_s=600.0,
                      settings={"presolving/maxrounds": 0, "limits/nodes": 5000})


@pytest.mark.slow
@pytest.mark.skipif(not scip_available(), reason="pyscipopt not installed")
def test_agrees_with_scip_on_realistic_instances() -> None:
    inst = generate_instances(200, seed=7)
    miqps = [m for _, m in inst]
    assert sum(np.any(m.ub[m.extras["event_groups"]] > m.lb[m.extras["event_groups"]])
               for m in miqps) >= 120
    with ProcessPoolExecutor(max_workers=2) as pool:
        scip = list(pool.map(_scip_job, miqps, chunksize=10))
    compared = bounded = 0
    worst = 0.0
    cache: dict = {}
    for (case, m), s in zip(inst, scip, strict=True):
        mld = build_mld(case, MLDParams(), cache)
        apply_case(mld, case)
        ours = BranchAndBound(mld.qp).solve()
        assert ours.status == "optimal"
        f = m.objective(mld.to_export(ours.x))
        if s["status"] == "optimal":
            d = _rel(f, s["objective"])
            worst = max(worst, d)
            assert d < 1e-6, (f, s["objective"])
            compared += 1
        else:  # SCIP's node limit: our optimum must lie within its proven bounds
            assert f >= s["dual_bound"] - 1e-6 * max(1.0, abs(f))
            assert f <= s["primal_bound"] + 1e-6 * max(1.0, abs(f))
            bounded += 1
    assert compared >= 190, (compared, bounded)


def _scip_scaled_job(args: tuple[MIQP, list[int]]) -> dict:
    """SCIP on the MIQP with the slack columns scaled by their linear weight (s' = rho s, an
    equivalent MIQP; x mapped back), feasibility tolerance 1e-8, gap 1e-9. Unscaled, SCIP's
    tolerance lets a slack go ~1e-7 below 0, which a linear weight of ~1e5 turns into an
    objective gain of ~1e-2 (and its tolerance 1e-9 made its LP solver fail on some
    instances); where the slack is active, a row violated by SCIP's default tolerance 1e-6
    saves the slack's marginal cost (~5e3 per m) times 1e-6 (found: 4e-6 relative)."""
    miqp, cols = args
    d = np.ones(miqp.n)
    d[cols] = 1.0 / np.maximum(1.0, np.abs(miqp.c[cols]))
    scaled = MIQP(miqp.P * d[:, None] * d[None, :], miqp.c * d, miqp.A_eq * d, miqp.b_eq,
                  miqp.G * d, miqp.h, miqp.lb / d, miqp.ub / d, miqp.integer,
                  dict(miqp.extras))
    out = scip_solve(scaled, gap=1e-9, feastol=1e-8, time_limit_s=600.0,
                     settings={"presolving/maxrounds": 0, "limits/nodes": 20000})
    if out["x"] is not None:
        out["x"] = out["x"] * d
        out["objective"] = miqp.objective(out["x"])
    return out


@pytest.mark.slow
@pytest.mark.skipif(not scip_available(), reason="pyscipopt not installed")
@pytest.mark.parametrize("option", list(SAFETY_OPTIONS))
def test_safety_options_agree_with_scip(option: str) -> None:
    """Realistic N = 7 instances (half of them with the predecessor close ahead) with each
    safety option on: our optimum is SCIP's to 1e-6 relative (SCIP on the equivalent MIQP
    with scaled slacks, see :func:`_scip_scaled_job`)."""
    prm = MLDParams.with_(**SAFETY_OPTIONS[option])
    inst = generate_instances(40, seed=41, params=prm, close_share=0.5)
    cols = [2 * prm.horizon_steps, 2 * prm.horizon_steps + 1]  # the export's s, s_v
    with ProcessPoolExecutor(max_workers=2) as pool:
        scip = list(pool.map(_scip_scaled_job, [(m, cols) for _, m in inst], chunksize=5))
    compared = live = 0
    cache: dict = {}
    for (case, m), s in zip(inst, scip, strict=True):
        mld = build_mld(case, prm, cache)
        apply_case(mld, case)
        live += int(_option_live(mld, option))
        ours = BranchAndBound(mld.qp).solve()
        assert ours.status == "optimal"
        f = m.objective(mld.to_export(ours.x))
        assert (mld.i_s, mld.i_sv) == tuple(cols)
        if s["status"] == "optimal":
            assert _rel(f, s["objective"]) < 1e-6, (option, f, s["objective"])
            compared += 1
        else:
            assert f >= s["dual_bound"] - 1e-6 * max(1.0, abs(f))
            assert f <= s["primal_bound"] + 1e-6 * max(1.0, abs(f))
    assert compared >= 36, compared
    assert live >= 10, (option, live)


def _scip_file_job(path: str) -> dict:
    return _scip_job(MIQP.load(path))


@pytest.mark.slow
@pytest.mark.skipif(not scip_available(), reason="pyscipopt not installed")
def test_agrees_with_scip_on_dumped_real_instances(tmp_path) -> None:
    """The MIQPs met in real closed-loop runs (PER 0.6, 1- and 9-look-ahead, through the
    braking at 15-30 s), dumped with the solution the controller applied: that solution's
    objective is SCIP's optimum to 1e-6 relative, and so is ``solve`` on the export."""
    import cosim
    from cosim.control.dump import MIQPDump

    files: list[str] = []
    for r in (1, 9):
        folder = tmp_path / f"r{r}"
        sc = first_reading(**{
            "duration_s": 30.0, "channel.per": 0.6, "topology.r": r,
            "output.timeseries": False, "output.packets": False})
        cosim.run(sc, miqp_dump=MIQPDump(folder, every=10))
        found = sorted(str(f) for f in folder.glob("*.npz"))
        assert len(found) >= 200
        pick = np.linspace(0, len(found) - 1, 110).round().astype(int)
        files += [found[i] for i in pick]
    miqps = [MIQP.load(f) for f in files]
    with_events = sum(np.any(m.ub[m.extras["event_groups"]] > m.lb[m.extras["event_groups"]])
                      for m in miqps)
    assert with_events >= 100
    with ProcessPoolExecutor(max_workers=2) as pool:
        scip = list(pool.map(_scip_file_job, files, chunksize=10))
    compared = 0
    for m, s in zip(miqps, scip, strict=True):
        applied = float(m.extras["objective"])
        assert applied == pytest.approx(m.objective(m.extras["x"]), rel=1e-12, abs=1e-9)
        ours = solve(m)
        assert ours.status == "optimal"
        assert _rel(ours.objective, applied) < 1e-6
        if s["status"] == "optimal":
            assert _rel(applied, s["objective"]) < 1e-6, (applied, s["objective"])
            compared += 1
        else:  # SCIP's node limit: the applied optimum lies within SCIP's proven bounds
            assert applied >= s["dual_bound"] - 1e-6 * max(1.0, abs(applied))
            assert applied <= s["primal_bound"] + 1e-6 * max(1.0, abs(applied))
    assert compared >= 200, compared


def test_benchmark_smoke(tmp_path) -> None:
    """The benchmark runs on a saved instance directory and reports every solver it ran."""
    from cosim.bench.mpc import report_markdown, run_benchmark

    gen = run_benchmark(count=6, seed=3, solvers=("ours-piqp",), save_dir=tmp_path)
    assert gen["instances"] == 6 and len(list(tmp_path.glob("*.npz"))) == 6
    res = run_benchmark(tmp_path, solvers=("ours-piqp", "ours-generic", "enumerate", "nope"))
    s = res["summary"]
    assert s["ours-piqp"]["solved"] == 6 and s["ours-generic"]["solved"] == 6
    assert s["ours-generic"]["max_rel_diff"] < 1e-6
    assert res["skipped"]["nope"] == "unknown solver"
    md = report_markdown(res)
    assert "| ours, B&B + PIQP nodes" in md and "python -m cosim.bench.mpc" in md
    # the form `cosim bench mpc --quick -o count=50 -o solvers=...` passes (strings)
    q = run_benchmark(quick=True, count="50", solvers="ours-piqp,ours-generic")
    assert q["instances"] == 30 and set(q["summary"]) == {"ours-piqp", "ours-generic"}


@pytest.mark.slow
@pytest.mark.skipif(not scip_available(), reason="pyscipopt not installed")
def test_safety_options_agree_with_scip_on_dumped_real_instances(tmp_path) -> None:
    """The MIQPs met in a real closed-loop run with every safety option on (PER 0.6,
    9-look-ahead, through the braking at 15-30 s): the solution the controller applied is
    SCIP's optimum to 1e-6 relative, and so is ``solve`` on the export."""
    import cosim
    from cosim.control.dump import MIQPDump

    sc = cosim.Scenario().with_overrides({
        "duration_s": 30.0, "channel.per": 0.6, "topology.r": 9,
        "controller.smpc.slack_linear_weight": -1.0,
        "controller.smpc.gap_constraint": "chance", "controller.smpc.terminal_safety": True,
        "controller.smpc.hop_decay": 0.5, "controller.smpc.eb_hold_below_guard": True,
        "leader.input_min_mps2": -3.0, "output.timeseries": False, "output.packets": False})
    cosim.run(sc, miqp_dump=MIQPDump(tmp_path, every=10))
    found = sorted(str(f) for f in tmp_path.glob("*.npz"))
    assert len(found) >= 200
    N = sc.controller.horizon_steps
    cols = [2 * N, 2 * N + 1]  # the export's s, s_v
    every = [MIQP.load(f) for f in found]
    # every tick whose gap slack is free (its soft rows live), then an even sample
    free = [i for i, m in enumerate(every) if m.ub[cols[0]] > 0.0][:30]
    rest = [i for i in range(len(every)) if i not in free]
    pick = free + [rest[j] for j in np.linspace(0, len(rest) - 1, 80 - len(free))
                   .round().astype(int)]
    miqps = [every[i] for i in pick]
    with ProcessPoolExecutor(max_workers=2) as pool:
        scip = list(pool.map(_scip_scaled_job, [(m, cols) for m in miqps], chunksize=10))
    compared = slack_free = 0
    for m, s in zip(miqps, scip, strict=True):
        applied = float(m.extras["objective"])
        ours = solve(m)
        assert ours.status == "optimal"
        assert _rel(ours.objective, applied) < 1e-6
        slack_free += int(m.ub[cols[0]] > 0.0)
        if s["status"] == "optimal":
            assert _rel(applied, s["objective"]) < 1e-6, (applied, s["objective"])
            compared += 1
        else:
            assert applied >= s["dual_bound"] - 1e-6 * max(1.0, abs(applied))
            assert applied <= s["primal_bound"] + 1e-6 * max(1.0, abs(applied))
    assert compared >= 72, compared
    assert slack_free >= 10, slack_free


class _SlackFreeExports:
    """A dump sink keeping the export of every follower tick whose gap slack is free."""

    def __init__(self) -> None:
        self.miqps: list[MIQP] = []

    def offer(self, vehicle: int, tick: int, controller) -> None:
        mld = controller.mld
        if mld.qp.ub[mld.i_s] > 0.0:
            self.miqps.append(mld.export())


@pytest.mark.slow
@pytest.mark.skipif(not scip_available(), reason="pyscipopt not installed")
def test_large_slack_weights_are_solved_with_the_relative_gap(tmp_path) -> None:
    """With a slack weight of 1.5e5 per metre (the derived one of a 9-look-ahead follower) a
    collided follower's tick (violation ~5 m) has an objective of ~1e6: PIQP converges but
    cannot meet the absolute duality gap 1e-9, and our B&B failed on most such ticks of this
    run (PER 0.5, 1-look-ahead). Accepting its solves at a relative gap of 1e-12 (what the
    controller does with such weights) solves every one, to SCIP's optimum."""
    import cosim

    sink = _SlackFreeExports()
    sc = first_reading(**{
        "duration_s": 30.0, "channel.per": 0.5, "output.timeseries": False,
        "output.packets": False})
    cosim.run(sc, miqp_dump=sink)
    N = sc.controller.horizon_steps
    cols = [2 * N, 2 * N + 1]
    failed_strict = 0
    solved = []
    for m in sink.miqps:
        m.c[cols] = 1.5e5
        strict = solve(m)
        failed_strict += int(strict.status != "optimal")
        rel = solve(m, gap_rel=1e-12)
        assert rel.status == "optimal"
        if strict.status == "optimal":
            assert _rel(rel.objective, strict.objective) < 1e-12
        else:
            solved.append((m, rel.objective))
    assert failed_strict >= 10, failed_strict
    pick = solved[:: max(1, len(solved) // 8)][:8]
    with ProcessPoolExecutor(max_workers=2) as pool:
        scip = list(pool.map(_scip_scaled_job, [(m, cols) for m, _ in pick]))
    for (_, f), s in zip(pick, scip, strict=True):
        assert s["status"] == "optimal"
        assert _rel(f, s["objective"]) < 1e-6, (f, s["objective"])


class _TickExports:
    """A dump sink keeping the exports of chosen (vehicle, tick) pairs."""

    def __init__(self, wanted: set[tuple[int, int]]) -> None:
        self.wanted = wanted
        self.miqps: dict[tuple[int, int], tuple[MIQP, float]] = {}

    def offer(self, vehicle: int, tick: int, controller) -> None:
        if (vehicle, tick) in self.wanted:
            mld = controller.mld
            from cosim.control.mld.safety import derived_slack_linear_weight

            self.miqps[(vehicle, tick)] = (mld.export(), derived_slack_linear_weight(
                mld.params, mld.vehicle, mld.in_neighbors))


@pytest.mark.slow
def test_the_legacy_slack_weight_is_not_exact_and_the_derived_one_is() -> None:
    """Vehicle 6 of the PER 0.6, 9-look-ahead run creeps at 0.64-0.74 m/s below the moving
    guard at t = 35.7-36.0 s (EB mode, the input free): keeping its gap is feasible (the hard
    problem, slack fixed at 0, has a solution), yet with the slack weight 1e3 per metre the
    optimum violates the gap by 6-8 cm; with the derived weight (84,186 per metre for its six
    in-neighbours) it keeps the gap."""
    import cosim

    ticks = {(6, k) for k in range(357, 361)}
    sink = _TickExports(ticks)
    sc = first_reading(**{
        "duration_s": 36.2, "channel.per": 0.6, "topology.r": 9, "output.timeseries": False,
        "output.packets": False})
    cosim.run(sc, miqp_dump=sink)
    assert set(sink.miqps) == ticks
    i_s = 2 * sc.controller.horizon_steps
    violated = 0
    for m, derived in sink.miqps.values():
        assert derived == pytest.approx(84186.0)
        hard = MIQP(m.P, m.c, m.A_eq, m.b_eq, m.G, m.h, m.lb, np.where(
            np.arange(m.n) == i_s, 0.0, m.ub), m.integer, dict(m.extras))
        assert solve(hard).status in ("optimal", "inexact")  # the gap can be kept
        assert m.c[i_s] == 1e3
        violated += int(solve(m).x[i_s] > 0.02)
        exact = MIQP(m.P, np.where(np.isin(np.arange(m.n), [i_s, i_s + 1]), derived, m.c),
                     m.A_eq, m.b_eq, m.G, m.h, m.lb, m.ub, m.integer, dict(m.extras))
        r = solve(exact, gap_rel=1e-12)
        assert r.status in ("optimal", "inexact") and r.x[i_s] < 1e-6
    assert violated >= 3, violated


def test_branching_reads_the_relaxation_within_the_nodes_box() -> None:
    """A relaxation value just outside its bounds (a node QP meets them up to its tolerance)
    is read within the box: an event deviation just below its lower bound (a grid point) is
    on the grid, not between the two points below it (which gave a left child with ub < lb,
    which DAQP rejects, and a right child with the parent's box); an integer just below its
    lower bound is integral."""
    from cosim.solvers.search import Search

    prm = MLDParams.with_(horizon_steps=3, event_grid_points=5)
    rng = np.random.default_rng(3)
    case = random_case(rng, prm, events=True)
    mld = build_mld(case, prm)
    apply_case(mld, case)
    p = mld.qp
    search = Search(p, "piqp", eps=1e-9, feas_tol=1e-8, rel_gap=1e-9, abs_gap=1e-9)
    ev = p.events
    g = np.asarray(ev.grid, dtype=float)
    lb, ub = p.lb.copy(), p.ub.copy()
    z = np.clip(np.zeros(p.n), lb, ub)
    lb[ev.e_index], ub[ev.e_index] = g[0], g[-1]
    z[ev.e_index] = g[0]
    e0 = int(ev.e_index[0])
    lb[e0], ub[e0] = g[2], g[4]
    z[e0] = g[2] - 1e-7
    assert search._select_event(z, lb, ub)[0] == -1
    z[e0] = 0.5 * (g[2] + g[3])  # inside: branched between its neighbours
    assert search._select_event(z, lb, ub) == (e0, g[2], g[3])
    ints = np.asarray(p.integer)
    lb[ints], ub[ints] = 1.0, 1.0
    z[ints] = 1.0
    z[ev.e_index] = g[0]
    z[e0] = g[2]
    z[ints[0]] = 1.0 - 1e-5
    ub[ints[0]] = 2.0  # not fixed: without the box it would be fractional (floor 0 < lb)
    assert search._select(z, lb, ub, None)[0] == -1
