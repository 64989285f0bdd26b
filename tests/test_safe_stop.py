"""The safe-stopping check at k = 0 (``controller.smpc.safe_stop``): the cap on u(0), the EB
entry it drives, and the run it makes collision-free."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from cosim.control.base import Belief
from cosim.control.mld import FollowerMLD, MLDParams
from cosim.control.mld.safety import safe_stop_cap
from cosim.solvers import BranchAndBound
from cosim.vehicle import exact_discretisation

PRM = MLDParams.with_(safe_stop=True)
N, TS, F, B = PRM.horizon_steps, PRM.step_s, PRM.driveline_bandwidth_per_s, 4.0


def _belief(sender: int, x0: float, v) -> Belief:
    v = np.asarray(v, dtype=float)
    x = x0 + TS * np.r_[0.0, np.cumsum(v[:-1])]
    return Belief.create(sender, "plan", 0.1, x, v, np.zeros(N + 1), np.zeros(N + 1))


def _min_gap(gap: float, ego: tuple[float, float], ego_input, pred: tuple[float, float],
             pred_input, h_s: float = 1e-3) -> float:
    """The smallest gap on the exact plant (a' = f (u - a), v >= 0) until the ego is at rest
    and the predecessor's speed cannot fall further (both at rest, or it drives on)."""
    phi, gam = exact_discretisation(F, h_s)
    e = np.array([0.0, ego[0], ego[1]])
    p = np.array([gap + PRM.length_m, pred[0], pred[1]])
    low = gap
    t = 0.0
    while t < 60.0:
        e = phi @ e + gam * ego_input(t)
        p = phi @ p + gam * pred_input(t)
        for s_ in (e, p):
            if s_[1] < 0.0:
                s_[1] = 0.0
                s_[2] = 0.0
        t += h_s
        low = min(low, p[0] - PRM.length_m - e[0])
        if e[1] == 0.0 and (p[1] == 0.0 or p[1] >= e[1]) and t > TS:
            break
    return float(low)


def test_cap_keeps_the_gap_at_every_instant_on_the_exact_plant() -> None:
    """Holding u(0) = cap for one period and braking at the limit after, the ego keeps the
    margin (or the present gap, if smaller) at every instant behind a predecessor that brakes
    at its limit from now (whatever its acceleration now, >= -b_p) or drives at random inputs
    >= -b_p; against the worst
    predecessor (already braking at its limit, with the followers' equal limits) the bound is
    tight to a few decimetres."""
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(40):
        v = float(rng.uniform(0.0, 30.0))
        a = float(rng.uniform(-4.0, 3.0))
        vp = max(v + float(rng.uniform(-6.0, 3.0)), 0.0)
        bp = float(rng.choice([3.8, 4.0]))
        # the gap at which a drawn input is the cap
        u_star = float(rng.uniform(-B, 3.0))
        w = v + max(a + B, 0.0) / F + (u_star + B) * TS
        gap = w * w / (2.0 * min(B, bp)) - vp * vp / (2.0 * bp) + 0.5
        if gap < 0.3:
            continue
        cap = safe_stop_cap(gap, v, a, vp, B, bp, F, TS, 0.5)
        assert cap == pytest.approx(u_star, abs=1e-9)
        checked += 1
        ego = lambda t, c=cap: c if t < TS else -B  # noqa: E731
        ap = float(rng.uniform(-bp, 3.0))
        keep = min(0.5, gap) - 1e-6  # the margin, or the present gap if it is smaller
        assert _min_gap(gap, (v, a), ego, (vp, ap), lambda t, bp=bp: -bp) >= keep
        steps = rng.uniform(-bp, 3.0, 700)
        wander = lambda t, st=steps: float(st[min(int(t / TS), 699)])  # noqa: E731
        assert _min_gap(gap, (v, a), ego, (vp, ap), wander) >= keep
        if bp == B:  # equal limits: tight (b_p < b: the ego's credit is b_p, not b)
            worst = _min_gap(gap, (v, a), ego, (vp, -bp), lambda t, bp=bp: -bp)
            assert worst <= 0.5 + 0.02 * v + 0.3
    assert checked >= 15
    # no room at all: -inf; cruising at the desired gap: far above the input bound
    assert safe_stop_cap(0.2, 10.0, 0.0, 5.0, B, 4.0, F, TS, 0.5) < -B
    assert safe_stop_cap(0.4, 0.0, 0.0, 0.0, B, 4.0, F, TS, 0.5) == -np.inf
    assert safe_stop_cap(0.6 * 20.0 + 2.0, 20.0, 0.0, 20.0, B, 4.0, F, TS, 0.5) > 3.0
    # a follower just faster than a leader braking at 3.8, 0.1 m behind it: the stopping
    # points alone would be ordered (the leader stops 5 m further on), the gap closes first
    assert safe_stop_cap(0.1, 30.0, 0.0, 29.9, B, 3.8, F, TS, 0.5) < -B


def test_check_enters_eb_before_the_gap_threshold() -> None:
    """10 m/s, accelerating at +3 m/s^2, 1 m beyond the desired gap (no EB by the threshold)
    behind a predecessor 3 m/s slower braking at its limit: the comfort band (u >= 2.6)
    cannot keep the check, so the ego brakes at the limit now; without the check it may only
    ramp down."""
    v0, x0 = 10.0, 100.0
    gap = PRM.headway_s * v0 + PRM.standstill_m + 1.0
    b = _belief(0, x0 + PRM.length_m + gap, np.maximum(7.0 - 4.0 * TS * np.arange(N + 1), 0.0))
    u0 = {}
    for on in (False, True):
        mld = FollowerMLD(1, (0,), MLDParams.with_(safe_stop=on, leader_input_min_mps2=-4.0))
        td = mld.update(v0, 3.0, 3.0, x0, {0: b})
        res = BranchAndBound(mld.qp).solve()
        assert res.status == "optimal"
        u0[on] = float(res.x[mld.iu[0]])
        assert td.eb_safe_stop is on and td.delta_e0 == int(on)
        assert bool(np.isfinite(td.u_cap_mps2)) is on
    assert u0[False] >= 2.6 - 1e-7
    assert u0[True] == pytest.approx(-4.0, abs=1e-7)


def test_cap_binds_inside_the_comfort_band_and_only_adds_eb() -> None:
    """Random following cases (gap error -0.4..+2 m, the predecessor 5 m/s slower to 2 m/s
    faster, cruising or braking): the optimum's u(0) never exceeds the cap (or the comfort
    band's lower end); the check enters EB only where no input of the comfort band meets the
    cap, and never leaves an EB the threshold set."""
    rng = np.random.default_rng(8)
    entered = 0
    off_prm = MLDParams.with_(leader_input_min_mps2=-3.8)
    on_prm = MLDParams.with_(safe_stop=True, leader_input_min_mps2=-3.8)
    for _ in range(80):
        v0 = float(rng.uniform(1.0, 27.0))
        a0 = float(rng.uniform(-2.0, 3.0))
        u_prev = float(np.clip(a0 + rng.normal(0.0, 0.3), -4.0, 3.0))
        gap = PRM.headway_s * v0 + PRM.standstill_m + float(rng.uniform(-0.4, 2.0))
        vp = max(v0 + float(rng.uniform(-5.0, 2.0)), 0.0)
        decel = float(rng.choice([0.0, -2.0, -3.8]))
        b = _belief(0, 100.0 + PRM.length_m + gap,
                    np.maximum(vp + decel * TS * np.arange(N + 1), 0.0))
        mld, off = FollowerMLD(1, (0,), on_prm), FollowerMLD(1, (0,), off_prm)
        td = mld.update(v0, a0, u_prev, 100.0, {0: b})
        td_off = off.update(v0, a0, u_prev, 100.0, {0: b})
        res, res_off = BranchAndBound(mld.qp).solve(), BranchAndBound(off.qp).solve()
        assert res.status == res_off.status == "optimal"
        u = float(res.x[mld.iu[0]])
        lo = max(u_prev + TS * PRM.input_min_mps2, PRM.input_min_mps2)
        assert td.delta_e0 >= td_off.delta_e0
        assert td.eb_safe_stop == (td.delta_e0 == 1 and td_off.delta_e0 == 0)
        assert td.u_cap_mps2 == pytest.approx(safe_stop_cap(
            gap, v0, a0, vp, 4.0, 3.8, F, TS, PRM.smpc.safe_stop_margin_m), abs=1e-9)
        if td.eb_safe_stop:
            entered += 1
            assert td.u_cap_mps2 < lo and u == pytest.approx(-4.0, abs=1e-7)
        elif td.delta_e0 == 0:
            assert u <= max(td.u_cap_mps2, lo) + 1e-7
    assert entered >= 5


def test_cap_holds_back_a_follower_pulled_by_a_far_neighbour() -> None:
    """Vehicle 2 at 10 m/s, accelerating at +1 m/s^2, hears vehicle 1 (2.5 m/s slower, cruising,
    at the gap where the cap is +1 m/s^2, the middle of the comfort band) and the leader 30 m
    further ahead than its spacing (fast): the far term pulls it forward; the cap holds
    u(0) at +1 m/s^2, below what it chooses without it. The gap error is positive: no EB."""
    v0, x0, lv = 10.0, 100.0, PRM.length_m
    w = v0 + (1.0 + 4.0) / F + (1.0 + 4.0) * TS
    g1 = w * w / 8.0 - 7.5 ** 2 / 8.0 + PRM.smpc.safe_stop_margin_m
    assert g1 > PRM.headway_s * v0 + PRM.standstill_m
    b1 = _belief(1, x0 + lv + g1, np.full(N + 1, 7.5))
    b0 = _belief(0, x0 + 2 * lv + g1 + PRM.headway_s * 7.5 + PRM.standstill_m + 30.0,
                 np.full(N + 1, 15.0))
    u0 = {}
    for on in (False, True):
        mld = FollowerMLD(2, (0, 1), MLDParams.with_(safe_stop=on))
        td = mld.update(v0, 1.0, 1.0, x0, {0: b0, 1: b1})
        res = BranchAndBound(mld.qp).solve()
        assert res.status == "optimal" and td.delta_e0 == 0
        u0[on] = float(res.x[mld.iu[0]])
    assert td.u_cap_mps2 == pytest.approx(1.0, abs=1e-9)
    assert u0[False] > 1.2
    assert u0[True] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.slow
def test_the_fig5_collision_is_gone(tmp_path) -> None:
    """The Fig. 5 run that collided with the linear-mean safety defaults before the check and
    the predicted-EB margin (PER 0.5, r = 9, trial 3: vehicle 9 hits vehicle 8 at 44.0 s) runs
    to 45 s without a collision with them, and still collides with both off (the linear
    reading: studies/presets/linear_reading.toml)."""
    import subprocess

    import pandas as pd

    base = [sys.executable, "-m", "cosim", "run", "--set", "channel.per=0.5",
            "--set", "topology.r=9", "--set", "trial=3", "--set", "duration_s=45",
            "--set", "gp.mean=linear", "--set", "controller.smpc.gap_constraint=chance",
            # the sensing of then: the perfect sensor taken as the truth
            "--set", "sensor.model=perfect", "--set", "estimation.model=raw"]
    legacy = ["--set", "controller.smpc.safe_stop=false",
              "--set", "controller.smpc.eb_predict_margin_m=0"]
    out = {}
    for name, extra in (("defaults", []), ("before", legacy)):
        d = tmp_path / name
        subprocess.run(base + extra + ["--out", str(d)], check=True, capture_output=True)
        m = pd.read_csv(d / "metrics.csv", dtype={"vehicle": str})
        row = m[(m.vehicle == "all") & (m.metric == "collisions")]
        out[name] = int(row["value"].iloc[0])
    assert out == {"defaults": 0, "before": 1}
