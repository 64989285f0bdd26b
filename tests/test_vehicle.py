"""The exact plant, the controllers' forward-Euler model and the leader profiles."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cosim import ConfigError
from cosim.config import LeaderConfig
from cosim.control.leader_mpc import LeaderMPC, LeaderMPCParams
from cosim.control.mld import FollowerMLD, MLDParams
from cosim.leader import make_profile, read_trace
from cosim.vehicle import (
    Plant,
    PlantParams,
    euler_condensed,
    euler_matrices,
    euler_positions,
    euler_positions_of_speeds,
    euler_rollout,
    exact_discretisation,
)


def test_exact_discretisation_matches_ode_integration():
    f, h, u = 10.0, 0.1, -3.0
    phi, gamma = exact_discretisation(f, h)
    s0 = np.array([1.0, 20.0, 0.5])
    sol = solve_ivp(lambda t, s: [s[1], s[2], f * (u - s[2])], (0, h), s0, rtol=1e-12,
                    atol=1e-12)
    assert np.allclose(phi @ s0 + gamma * u, sol.y[:, -1], atol=1e-9)


def test_euler_model_one_step_and_condensed_horizon():
    ts, f, n = 0.1, 10.0, 5
    A, B = euler_matrices(ts, f)
    s0 = np.array([1.0, 20.0, 0.5])
    # x+ = x + t_s v, v+ = v + t_s a, a+ = a + t_s f (u - a)
    assert np.allclose(A @ s0 + B * -3.0, [1.0 + ts * 20.0, 20.0 + ts * 0.5,
                                           0.5 + ts * f * (-3.0 - 0.5)], rtol=0, atol=1e-12)
    S0, Su = euler_condensed(ts, f, n)
    assert S0.shape == (n + 1, 3, 3) and Su.shape == (n + 1, 3, n)
    assert np.array_equal(S0[0], np.eye(3)) and not Su[0].any()
    rng = np.random.default_rng(0)
    u = rng.uniform(-4.0, 3.0, n)
    xs, vs, as_ = euler_rollout(s0[0], s0[1], s0[2], u, ts, f)
    cond = S0[1:] @ s0 + Su[1:] @ u
    assert np.allclose(cond, np.column_stack([xs, vs, as_]), rtol=0, atol=1e-12)
    for k in range(1, n + 1):  # causal: u(j) for j >= k does not act on s(k)
        assert not Su[k][:, k:].any()
    # positions from planned speeds: x(k) = x(0) + t_s (v(0) + ... + v(k-1))
    assert np.allclose(euler_positions(s0[0], s0[1], vs, ts), xs, rtol=0, atol=1e-12)


def test_one_euler_model_in_every_controller():
    """The leader's MPC and the follower MIQP use the condensed matrices of cosim.vehicle
    (bit for bit)."""
    for ts, f, n in ((0.1, 10.0, 7), (0.2, 10.0, 4), (0.05, 7.0, 9)):
        S0, Su = euler_condensed(ts, f, n)
        leader = LeaderMPC(LeaderMPCParams(horizon_steps=n, step_s=ts,
                                           driveline_bandwidth_per_s=f), reference=None)
        assert np.array_equal(leader._s, S0[1:]) and np.array_equal(leader._t, Su[1:])
        mld = FollowerMLD(1, (0,), MLDParams.with_(horizon_steps=n, step_s=ts,
                                             driveline_bandwidth_per_s=f))
        assert np.array_equal(mld._S0, S0) and np.array_equal(mld._Su, Su)


def test_plant_stops_at_zero_speed_and_stays_stopped_while_braking():
    p = Plant([0.0, -10.0], [1.0, 1.0], [0.0, 0.0], PlantParams(), 0.01)
    p.u_mps2[:] = -4.0
    for _ in range(200):
        p.step()
        assert (p.v_mps >= 0.0).all()
    assert np.all(p.v_mps == 0.0) and np.all(p.a_mps2 == 0.0)
    # exact stopping distance with the lag: v(t) = 1 - 4 (t - (1 - e^{-10 t}) / 10) = 0 at
    # t = 0.34688 s, x(t) = 0.20623 m; the zero crossing is resolved to O(h^2)
    assert p.x_m[0] == pytest.approx(0.2062267, abs=1e-4)
    p.u_mps2[:] = 1.0
    p.step()
    assert (p.v_mps > 0.0).all()


def test_plant_tracks_min_gap_and_collision_onsets():
    p = Plant([0.0, -6.0], [0.0, 2.0], [0.0, 0.0], PlantParams(length_m=5.0), 0.01)
    for _ in range(100):
        p.step()
    assert p.collisions[1] == 1 and p.min_gap_m[1] < 0.0 and p.collision_time_s[1] > 0.0


# -- collisions -------------------------------------------------------------------------------

H = 0.01
L = 5.0


def _plant(x, v, a, action):
    return Plant(x, v, a, PlantParams(length_m=L), H, collision_action=action)


def _run(p, seconds):
    for _ in range(round(seconds / H)):
        p.step()


@pytest.mark.parametrize("action", ["ghost", "stop", "end"])
def test_a_constant_speed_follower_hits_a_stopped_predecessor_at_the_analytic_instant(action):
    """Leader at rest at 0; follower 1.003 m behind at a constant 2 m/s (a = u = 0): contact at
    t = 0.5015 s, inside a sub-step, at 2 m/s."""
    p = _plant([0.0, -L - 1.003], [0.0, 2.0], [0.0, 0.0], action)
    _run(p, 1.0)
    assert p.collisions.tolist() == [0, 1]
    assert p.first_collision_s[1] == pytest.approx(0.5015, abs=1e-9)
    assert p.impact_speed_mps[1] == pytest.approx(2.0, abs=1e-9)
    assert np.isnan(p.first_collision_s[0]) and np.isnan(p.impact_speed_mps[0])
    if action == "ghost":  # drives through: 2 m/s for the remaining 0.4985 s
        assert p.min_gap_m[1] == pytest.approx(-2.0 * 0.4985, abs=1e-9)
        assert p.v_mps[1] == 2.0 and p.collision_time_s[1] == pytest.approx(0.5, abs=1e-9)
    else:  # at rest in contact (stop), or frozen at the instant of contact (end)
        assert p.gaps_m()[0] == pytest.approx(0.0, abs=1e-9)
        assert p.min_gap_m[1] >= -1e-9 and p.x_m[0] == 0.0
    if action == "stop":
        assert p.v_mps.tolist() == [0.0, 0.0] and p.a_mps2.tolist() == [0.0, 0.0]
        assert p.rest_since_s == pytest.approx([0.5015, 0.5015], abs=1e-9)
        assert p.at_rest.all() and p.ended_at_s is None
    if action == "end":
        assert p.ended_at_s == pytest.approx(0.5015, abs=1e-9)
        assert p.v_mps[1] == pytest.approx(2.0, abs=1e-9)
        frozen = p.state.copy()
        p.u_mps2[:] = 3.0
        p.step()
        assert np.array_equal(p.state, frozen)


def test_stop_impact_speed_under_constant_deceleration_and_both_vehicles_stop():
    """Predecessor at 1 m/s, follower 2 m behind at 5 m/s braking at a constant 1 m/s^2
    (a = u): the gap 2 - 4 t + t^2 / 2 closes at t = 4 - sqrt(12) with relative speed
    sqrt(12); both vehicles then stay at rest whatever they are commanded."""
    p = _plant([0.0, -L - 2.0], [1.0, 5.0], [0.0, -1.0], "stop")
    p.u_mps2[:] = [0.0, -1.0]
    _run(p, 0.6)
    t_c = 4.0 - np.sqrt(12.0)
    assert p.first_collision_s[1] == pytest.approx(t_c, abs=1e-9)
    assert p.impact_speed_mps[1] == pytest.approx(np.sqrt(12.0), abs=1e-9)
    assert p.x_m[0] == pytest.approx(t_c, abs=1e-9)  # the front stopped where it was
    p.u_mps2[:] = [3.0, 3.0]
    _run(p, 1.0)
    assert p.v_mps.tolist() == [0.0, 0.0] and p.a_mps2.tolist() == [0.0, 0.0]
    assert p.x_m[0] == pytest.approx(t_c, abs=1e-9)
    assert p.gaps_m()[0] == pytest.approx(0.0, abs=1e-9) and p.collisions[1] == 1


@pytest.mark.parametrize("second_gap_m, second_t_s", [(0.5, 0.7515), (0.0005, 0.50175)])
def test_stop_pile_up_one_contact_after_the_other(second_gap_m, second_t_s):
    """A second follower at the same 2 m/s hits the first one once it is at rest, a quarter
    second later or (gap 0.5 mm) inside the same sub-step; the leader drives on."""
    x1 = -L - 1.003
    p = _plant([10.0, 0.0, x1, x1 - L - second_gap_m], [2.0, 0.0, 2.0, 2.0], np.zeros(4),
               "stop")
    p.u_mps2[1] = -4.0  # vehicle 1 at rest, braking: stays there
    _run(p, 1.0)
    assert p.collisions.tolist() == [0, 0, 1, 1]
    assert p.first_collision_s[2:] == pytest.approx([0.5015, second_t_s], abs=1e-9)
    assert p.impact_speed_mps[2:] == pytest.approx([2.0, 2.0], abs=1e-9)
    assert p.gaps_m()[1:] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert (p.min_gap_m[1:] >= -1e-9).all()
    assert p.v_mps.tolist() == [2.0, 0.0, 0.0, 0.0] and p.x_m[0] == pytest.approx(12.0)


def test_stop_nothing_ever_drives_through_another_vehicle():
    """Twelve vehicles with random inputs, closely spaced: every gap stays >= 0 (rounding
    aside) at every sub-step, and contacts pile up."""
    rng = np.random.default_rng(7)
    n = 12
    x0 = -np.arange(n) * (L + 1.0)
    p = _plant(x0, rng.uniform(5.0, 15.0, n), np.zeros(n), "stop")
    for k in range(600):
        if k % 10 == 0:
            p.u_mps2[:] = rng.uniform(-4.0, 3.0, n)
        p.step()
        assert (p.gaps_m() >= -1e-9).all(), k
        assert (p.v_mps >= 0.0).all()
    assert p.collisions.sum() >= 3
    resting = p.at_rest
    assert (p.v_mps[resting] == 0.0).all() and (p.a_mps2[resting] == 0.0).all()
    assert np.isfinite(p.rest_since_s[resting]).all()
    assert (p.min_gap_m[1:] >= -1e-9).all()


def test_end_stops_at_the_first_of_two_collisions_in_one_sub_step():
    """Contacts due at 5.2 ms (2 m/s into a vehicle at rest) and 6.5625 ms (closing at 8 m/s)
    in the same sub-step: the plant freezes at the first one."""
    x1 = -L - 0.0104
    p = _plant([0.0, x1, x1 - L - 0.0525], [0.0, 2.0, 10.0], np.zeros(3), "end")
    p.step()
    p.step()  # nothing happens once ended
    assert p.ended_at_s == pytest.approx(0.0052, abs=1e-9)
    assert p.collisions.tolist() == [0, 1, 0]
    assert p.gaps_m()[1] > 0.0  # the second contact (at 6.5625 ms) never happened


def test_unknown_collision_action_is_rejected():
    with pytest.raises(ValueError, match="bounce"):
        _plant([0.0, -10.0], [0.0, 0.0], [0.0, 0.0], "bounce")


def test_paper_and_table_profiles():
    paper = make_profile(LeaderConfig())
    assert paper.speed_mps(14.99) == 27.0 and paper.speed_mps(15.0) == 0.0
    assert paper.speed_mps(30.0) == 25.0 and paper.initial_speed_mps == 27.0
    lin = make_profile(LeaderConfig(profile="table", table_time_s=[0.0, 10.0],
                                    table_speed_mps=[10.0, 20.0], table_interpolation="linear"))
    assert lin.speed_mps(5.0) == pytest.approx(15.0) and lin.speed_mps(50.0) == 20.0


@pytest.mark.parametrize("body, fragment", [
    ("time_s,speed_mps\n0,10\n1,nan\n", "non-finite"),
    ("time_s,speed_mps\n0,10\n0,11\n", "strictly increasing"),
    ("time_s,speed_mps\n0,10\n1,-1\n", "< 0"),
    ("t,v\n0,10\n", "time_s,speed_mps"),
    ("time_s,speed_mps\n0,abc\n", "not two numbers"),
    ("time_s,speed_mps\n", "no data rows"),
])
def test_bad_traces_are_rejected_with_the_row(tmp_path, body, fragment):
    f = tmp_path / "trace.csv"
    f.write_text(body)
    with pytest.raises(ConfigError, match=fragment):
        read_trace(f)


def test_trace_profile_interpolates(tmp_path):
    f = tmp_path / "trace.csv"
    f.write_text("time_s,speed_mps\n0,0\n10,20\n")
    prof = make_profile(LeaderConfig(profile="trace", trace_csv=str(f)))
    assert prof.speed_mps(5.0) == pytest.approx(10.0) and prof.initial_speed_mps == 0.0


def test_euler_positions_are_those_of_the_speeds_v0_then_the_plan() -> None:
    plan = np.array([20.0, 19.5, 19.0, 18.0])
    x = euler_positions(100.0, 21.0, plan, 0.2)
    np.testing.assert_array_equal(
        x, euler_positions_of_speeds(100.0, np.array([21.0, 20.0, 19.5, 19.0]), 0.2))
    np.testing.assert_allclose(x, [104.2, 108.2, 112.1, 115.9], rtol=0, atol=1e-12)
