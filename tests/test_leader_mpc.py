"""The leader's MPC: its DAQP solve against the PIQP reference, on the ticks of closed-loop runs
and on random states, with every kind of constraint active somewhere."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize

from cosim.config import Scenario
from cosim.control import leader_mpc
from cosim.control.base import Observation
from cosim.control.leader_mpc import LeaderMPC, LeaderMPCParams, make_leader
from cosim.leader import make_profile
from cosim.vehicle import euler_rollout

TS = 0.1


def _closed_loop(ctl: LeaderMPC, seconds: float, v0_mps: float) -> list[Observation]:
    """The observations of a leader driven by ``ctl`` on the controllers' Euler model (speed
    kept >= 0, as the plant does)."""
    p = ctl.p
    x, v, a, u = 0.0, v0_mps, 0.0, 0.0
    seen = []
    for k in range(round(seconds / p.step_s)):
        obs = Observation(t_s=k * p.step_s, vehicle=0, x_m=x, v_mps=v, a_mps2=a,
                          u_prev_mps2=u, beliefs={})
        seen.append(obs)
        u = ctl.tick(obs).u_mps2
        xs, vs, as_ = euler_rollout(x, v, a, np.array([u]), p.step_s,
                                    p.driveline_bandwidth_per_s)
        x, v, a = float(xs[0]), max(float(vs[0]), 0.0), float(as_[0])
    assert ctl.failures == 0 and ctl.fallbacks == 0
    return seen


def _random(p: LeaderMPCParams, count: int, seed: int) -> list[Observation]:
    """Random states in the bounds (speeds up to 2 m/s over the limit)."""
    rng = np.random.default_rng(seed)
    return [Observation(t_s=float(rng.uniform(0.0, 60.0)), vehicle=0, x_m=0.0,
                        v_mps=float(rng.uniform(0.0, p.speed_max_mps + 2.0)),
                        a_mps2=float(rng.uniform(p.accel_min_mps2, p.accel_max_mps2)),
                        u_prev_mps2=float(rng.uniform(p.input_min_mps2, p.input_max_mps2)),
                        beliefs={}) for _ in range(count)]


def _cases() -> list[tuple[LeaderMPC, list[Observation]]]:
    """(controller, tick observations): the paper's stop and restart with the default leader
    (its input bound -3.8 and comfort bound active), with the followers' input bound -4 (= the
    acceleration bound), a reference over the speed limit, a slower driveline (f = 7 / s: the
    accelerations differ from the inputs, their bounds bind) and random states."""
    sc = Scenario()
    cases = []
    for overrides in ({}, {"leader.input_min_mps2": 0.0}):
        s = sc.with_overrides(overrides)
        ctl = make_leader(s, make_profile(s.leader))
        cases.append((ctl, _closed_loop(ctl, 60.0, 27.0)))
    fast = sc.with_overrides({"leader.profile": "table", "leader.table_time_s": [0.0, 5.0, 20.0],
                              "leader.table_speed_mps": [30.0, 38.0, 10.0]})
    ctl = make_leader(fast, make_profile(fast.leader))
    cases.append((ctl, _closed_loop(ctl, 30.0, 30.0)))
    slow = LeaderMPC(LeaderMPCParams(driveline_bandwidth_per_s=7.0), make_profile(sc.leader))
    cases.append((slow, _closed_loop(slow, 60.0, 27.0)))
    cases.append((slow, _random(slow.p, 400, 1)))
    ctl = make_leader(sc, make_profile(sc.leader))
    cases.append((ctl, _random(ctl.p, 400, 2)))
    return cases


def _certified(ctl: LeaderMPC, c: np.ndarray, rows: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               x: np.ndarray, at_lo: np.ndarray, at_hi: np.ndarray) -> bool:
    """Whether ``x`` is the optimum of the QP (cost ``c``, constraints ``lo <= rows x <= hi``:
    the variables' bounds, then ``G``'s rows) with the constraints ``at_lo`` and ``at_hi``
    active: feasible within 1e-9 relative, and the cost's gradient a combination of the active
    rows with multipliers of the right signs (non-negative least squares) within 1e-9 of
    ``|P| |x| + |c|`` (round-off). The cost being strictly convex, such a point is the only
    optimum."""
    ax = rows @ x
    slack = 1e-9 * (1.0 + np.abs(ax))
    if np.any(ax < lo - slack) or np.any(ax > hi + slack):
        return False
    grad = ctl._P @ x + c  # = sum over the active rows of -mu a (at a lower bound), mu >= 0
    active = at_lo | at_hi
    if active.any():
        signed = (np.where(at_hi, -1.0, 1.0)[:, None] * rows)[active]
        residual = scipy.optimize.nnls(signed.T, grad)[1]
    else:
        residual = np.linalg.norm(grad)
    scale = np.linalg.norm(ctl._P, 2) * np.linalg.norm(x) + np.linalg.norm(c)
    return residual <= 1e-9 * scale


def _polished(ctl: LeaderMPC, c: np.ndarray, h_l: np.ndarray, h_u: np.ndarray,
              ref: leader_mpc._PIQPLeaderQP) -> np.ndarray:
    """The exact optimum on an active set read off PIQP's last solution (``ref``'s).

    The candidate sets: the constraints whose PIQP multiplier exceeds 1e-3 .. 1e-9 of the
    largest, then those within 1e-8 .. 1e-4 of a bound at PIQP's point. On each in turn, the
    cost is minimised with the set's constraints held at their bounds (the KKT system, in least
    squares: the rows may be dependent at degenerate vertices; refined twice, its condition
    is ~1e9), until :func:`_certified` certifies the minimiser (the optimum's strongly active
    constraints in the set, none that is inactive at the optimum).
    """
    nv = ctl._P.shape[0]
    res = ref._solver.result
    rows = np.vstack([np.eye(nv), ctl._G])
    lo, hi = np.concatenate([ctl._lb, h_l]), np.concatenate([ctl._ub, h_u])
    ax = rows @ res.x
    z_lo, z_hi = np.concatenate([res.z_bl, res.z_l]), np.concatenate([res.z_bu, res.z_u])
    z_max = max(float(z_lo.max()), float(z_hi.max()), 1e-300)
    candidates = [(z_lo > rel * z_max, z_hi > rel * z_max) for rel in 10.0 ** -np.arange(3, 10)]
    candidates += [((np.abs(ax - lo) <= tol) & ~(np.abs(ax - hi) <= tol), np.abs(ax - hi) <= tol)
                   for tol in 10.0 ** -np.arange(8, 3, -1)]
    for at_lo, at_hi in candidates:
        active = at_lo | at_hi
        a = rows[active]
        k = a.shape[0]
        kkt = np.block([[ctl._P, a.T], [a, np.zeros((k, k))]])
        rhs = np.concatenate([-c, np.where(at_hi, hi, lo)[active]])
        sol = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
        for _ in range(2):
            sol += np.linalg.lstsq(kkt, rhs - kkt @ sol, rcond=None)[0]
        x = sol[:nv]
        if _certified(ctl, c, rows, lo, hi, x, at_lo, at_hi):
            return x
    raise AssertionError("no certified optimum on the active sets read off PIQP's solution")


def test_daqp_solves_the_leaders_qp_as_the_piqp_reference_does():
    """Every tick's QP, solved by the controller's DAQP model and by the PIQP reference
    polished on its active set to the certified optimum (:func:`_polished`): DAQP's inputs and
    slacks agree with the optimum within 1e-8, and its cost is never above PIQP's (PIQP's own
    solutions are up to ~1e-5 off on the closed-loop ticks, ~1e-2 above the speed limit). The
    inputs' bounds, the comfort bounds, the acceleration bounds, the speed limit and v >= 0
    are each active on some ticks."""
    active = dict.fromkeys(("input", "comfort", "accel", "speed limit", "standstill"), 0)
    ticks = 0
    worst = worst_piqp = 0.0
    for ctl, observations in _cases():
        p, n = ctl.p, ctl.p.horizon_steps
        ref = leader_mpc._PIQPLeaderQP(ctl._P, ctl._G, ctl._lb, ctl._ub)
        for obs in observations:
            c, h_l, h_u = ctl._vectors(obs)
            x = ctl._qp.solve(c, h_l, h_u)
            x_piqp = ref.solve(c, h_l, h_u)
            assert x is not None and x_piqp is not None
            x = x.copy()
            x_ref = _polished(ctl, c, h_l, h_u, ref)
            worst = max(worst, float(np.max(np.abs(x - x_ref))))
            worst_piqp = max(worst_piqp, float(np.max(np.abs(x_piqp - x_ref))))
            cost, cost_piqp = (0.5 * z @ ctl._P @ z + c @ z for z in (x, x_piqp))
            assert cost <= cost_piqp + 1e-12 * (1.0 + abs(cost_piqp))
            ticks += 1
            u, rows = x[:n], ctl._G @ x
            active["input"] += bool(np.any(np.isclose(u, p.input_min_mps2, rtol=0, atol=1e-9)
                                           | np.isclose(u, p.input_max_mps2, rtol=0, atol=1e-9)))
            gap_l, gap_u = rows - h_l, h_u - rows
            if not np.isclose(p.driveline_bandwidth_per_s * p.step_s, 1.0):  # else a(k+1) = u(k)
                active["accel"] += bool(np.any(np.minimum(gap_l[:n], gap_u[:n]) < 1e-9))
            active["comfort"] += bool(np.any(np.minimum(gap_l[3 * n:], gap_u[3 * n:]) < 1e-9))
            active["standstill"] += bool(np.any(gap_l[n:2 * n] < 1e-9))  # v(k) + s(k) >= 0
            active["speed limit"] += bool(np.any((gap_u[2 * n:3 * n] < 1e-9) & (x[n:] > 1e-6)))
    assert worst <= 1e-8, worst
    assert worst_piqp <= 2e-2, worst_piqp
    assert all(count > 0 for count in active.values()), active
    assert ticks == 2900


def test_a_tick_daqp_does_not_solve_is_solved_by_the_reference(monkeypatch):
    """DAQP failing on every tick: each tick is solved again by PIQP (counted as a fallback,
    two QP solves), and the commands are those of the PIQP-only controller."""
    sc = Scenario()
    ref = make_leader(sc, make_profile(sc.leader))
    ref_ctl = LeaderMPC(ref.p, ref.reference, qp_solver="piqp")
    monkeypatch.setattr(leader_mpc._DAQPLeaderQP, "solve", lambda self, c, h_l, h_u: None)
    ctl = LeaderMPC(ref.p, ref.reference)
    for obs in _random(ctl.p, 20, 3):
        cmd, cmd_ref = ctl.tick(obs), ref_ctl.tick(obs)
        assert cmd.solved and cmd.info["qp_solves"] == 2.0
        assert cmd.u_mps2 == cmd_ref.u_mps2 and np.array_equal(cmd.plan_v_mps, cmd_ref.plan_v_mps)
    assert ctl.fallbacks == 20 and ctl.failures == 0 and ref_ctl.fallbacks == 0


def test_an_unknown_qp_solver_is_refused():
    with pytest.raises(ValueError, match="qp_solver"):
        LeaderMPC(LeaderMPCParams(), None, qp_solver="osqp")
