"""The state estimator's Kalman filter against references we did not write: a numerical integral
of the process noise, scipy's discrete algebraic Riccati equation for the steady state, a batch
weighted least-squares solution of the same linear-Gaussian model, and its statistical
consistency (NEES / NIS) on simulated truths."""

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.linalg import solve_discrete_are

from cosim.estimation.kalman import (
    H_POS_SPEED,
    Forecast,
    Gaussian,
    Track,
    chi2_interval,
    jerk_process_noise,
    jerk_transition,
    nees,
    predict,
    update,
)

Q_JERK = 0.8  # m^2/s^5
R_READ = np.diag([0.3**2, 0.1**2])
STEP_US = 100_000


def test_process_noise_is_the_integral_of_white_jerk():
    dt, q = 0.37, 1.7
    g = np.array([0.0, 0.0, 1.0])

    def integrand(s):
        f = jerk_transition(dt - s)
        return q * np.outer(f @ g, f @ g)

    ref, _ = quad_vec(integrand, 0.0, dt)
    np.testing.assert_allclose(jerk_process_noise(dt, q), ref, rtol=1e-10, atol=1e-14)


def test_predict_moves_the_mean_by_the_kinematics_and_the_known_jerk():
    g = Gaussian.of([10.0, 20.0, -1.0], np.eye(3) * 0.01)
    dt, j = 0.5, 2.0
    p = predict(g, dt, 0.0, jerk_in=j)
    x = 10.0 + 20.0 * dt - 0.5 * dt**2 + j * dt**3 / 6
    v = 20.0 - dt + j * dt**2 / 2
    a = -1.0 + j * dt
    np.testing.assert_allclose(p.mean, [x, v, a], rtol=1e-14)
    f = jerk_transition(dt)
    np.testing.assert_allclose(p.cov, f @ g.cov @ f.T, rtol=1e-12)


def test_a_stopped_vehicle_does_not_reverse():
    g = Gaussian.of([0.0, 0.5, -4.0], np.eye(3) * 0.01)
    p = predict(g, 1.0, Q_JERK, accel_bounds=(-6.0, 2.0))
    assert p.mean[1] == 0.0 and p.mean[2] == 0.0
    # it stays where it stopped: 0.5^2 / (2 * 4) m ahead, not where the clipped path ends
    assert p.mean[0] == pytest.approx(0.5**2 / 8.0, rel=1e-12)
    # with a known jerk the stop is the root of v0 + a0 t + j t^2 / 2
    p = predict(Gaussian.of([0.0, 1.0, -2.0], np.eye(3)), 2.0, Q_JERK, jerk_in=-1.0)
    ts = -2.0 + np.sqrt(6.0)  # the positive root of 1 - 2 t - t^2 / 2
    assert p.mean[0] == pytest.approx(ts - ts**2 - ts**3 / 6.0, rel=1e-12)
    assert p.mean[1] == 0.0
    p = predict(Gaussian.of([0.0, 10.0, -9.0], np.eye(3)), 0.1, Q_JERK, accel_bounds=(-6.0, 2.0))
    assert p.mean[2] == -6.0
    assert p.mean[1] == pytest.approx(10.0 - 0.6)  # the path starts inside the limits too


def test_precise_readings_of_a_stopped_vehicle_stay_consistent():
    """A near-exact gap (1 mm) and a noisy range rate of a vehicle at standstill: the mean
    stays at the reading and the innovations stay in their chi-square range (a mean whose
    speed was clipped while its position went on backwards made this diverge to 1e9 m)."""
    rng = np.random.default_rng(3)
    r = np.diag([1e-3**2, 0.12**2])
    tr = Track(1.0, (-4.0, 2.5), history_s=2.0, jerk_psd_unknown=20.0)
    tr.add_reading(0, (100.0, 5.0), r)            # still moving: it then brakes to a stop
    x_stop = 100.0 + 5.0**2 / 8.0
    for k in range(1, 300):
        t = k * STEP_US / 1e6
        x = 100.0 + 5.0 * t - 2.0 * t * t if t < 1.25 else x_stop
        v = 5.0 - 4.0 * t if t < 1.25 else 0.0
        tr.add_reading(k * STEP_US, (x, v + 0.12 * rng.standard_normal()), r)
    g = tr.estimate(299 * STEP_US)
    assert abs(g.mean[0] - x_stop) < 0.01 and abs(g.mean[1]) < 0.3
    late = [v for (t_us, _), v in tr.nis.items() if t_us > 3_000_000]
    assert max(late) < 20.0 and np.mean(late) < 3.0


def _readings(n, rng, v0=25.0):
    """A true path driven by white jerk (sampled exactly) and noisy range readings of it."""
    f = jerk_transition(STEP_US / 1e6)
    q = jerk_process_noise(STEP_US / 1e6, Q_JERK)
    lq = np.linalg.cholesky(q)
    lr = np.linalg.cholesky(R_READ)
    s = np.array([0.0, v0, 0.0])
    truth, zs = [], []
    for _ in range(n):
        s = f @ s + lq @ rng.standard_normal(3)
        truth.append(s.copy())
        zs.append(H_POS_SPEED @ s + lr @ rng.standard_normal(2))
    return np.array(truth), np.array(zs)


def test_steady_state_covariance_solves_the_riccati_equation():
    rng = np.random.default_rng(1)
    _, zs = _readings(300, rng)
    tr = Track(Q_JERK)
    for i, z in enumerate(zs):
        tr.add_reading((i + 1) * STEP_US, z, R_READ)
    prior = tr.estimate(len(zs) * STEP_US + STEP_US)  # the a-priori covariance one step on
    f = jerk_transition(0.1)
    p_are = solve_discrete_are(f.T, H_POS_SPEED.T, jerk_process_noise(0.1, Q_JERK), R_READ)
    np.testing.assert_allclose(prior.cov, p_are, rtol=1e-8)


def _batch_last_state(times_s, zs, hs, rs, q, prior_mean, prior_cov):
    """The last state's mean and covariance by one weighted least-squares solve over every
    state at once (no recursion): whitened dynamics and measurement residuals stacked."""
    n = len(times_s)
    rows, rhs = [], []

    def add(block_cols, mat_list, target, cov):
        w = np.linalg.inv(np.linalg.cholesky(cov))
        row = np.zeros((len(target), 3 * n))
        for c, m in zip(block_cols, mat_list, strict=True):
            row[:, 3 * c: 3 * c + 3] = w @ m
        rows.append(row)
        rhs.append(w @ target)

    add([0], [np.eye(3)], prior_mean, prior_cov)
    for i in range(n):
        if i > 0:
            dt = times_s[i] - times_s[i - 1]
            f = jerk_transition(dt)
            add([i, i - 1], [np.eye(3), -f], np.zeros(3), jerk_process_noise(dt, q))
        add([i], [hs[i]], zs[i], rs[i])
    a = np.vstack(rows)
    b = np.concatenate(rhs)
    info = a.T @ a
    cov = np.linalg.inv(info)
    mean = cov @ a.T @ b
    return mean[-3:], cov[-3:, -3:]


def test_filter_equals_the_batch_least_squares_solution():
    rng = np.random.default_rng(2)
    times_us = np.cumsum(rng.integers(20_000, 300_000, size=12))
    _, zs = _readings(12, rng)
    tr = Track(Q_JERK)
    hs, rs, zz = [], [], []
    for k, (t, z) in enumerate(zip(times_us, zs, strict=True)):
        if k % 4 == 3:  # a packet: the whole state, nearly exact
            zp = np.array([z[0], z[1], 0.3])
            rp = np.diag([1e-4, 1e-4, 1e-2])
            tr.add_packet(int(t), zp, rp, Forecast())
            hs.append(np.eye(3))
            rs.append(rp)
            zz.append(zp)
        else:
            tr.add_reading(int(t), z, R_READ)
            hs.append(H_POS_SPEED)
            rs.append(R_READ)
            zz.append(z)
    est = tr.estimate(int(times_us[-1]))
    prior_mean = np.array([zz[0][0], zz[0][1], 0.0])
    mean, cov = _batch_last_state(times_us / 1e6, zz, hs, rs, Q_JERK, prior_mean,
                                  np.diag([1e6, 1e4, 9.0]))
    np.testing.assert_allclose(est.mean, mean, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(est.cov, cov, rtol=1e-7, atol=1e-12)


def test_a_late_packet_gives_the_in_order_estimate():
    rng = np.random.default_rng(3)
    _, zs = _readings(20, rng)
    pkt_t = 7 * STEP_US + 30_000
    pkt = (np.array([zs[7][0] + 1.0, zs[7][1], -0.5]), np.diag([1e-4, 1e-4, 1e-3]))

    class Ramp(Forecast):
        def accel(self, t_us):
            return -0.5 + 1e-6 * (t_us - pkt_t)

        def speed_var(self, t_us):
            return 0.01 * max(t_us - pkt_t, 0) / 1e6

    in_order, late = Track(Q_JERK), Track(Q_JERK)
    for i, z in enumerate(zs):
        t = (i + 1) * STEP_US
        if t > pkt_t and not in_order.nis.get((pkt_t, "packet")):
            in_order.add_packet(pkt_t, *pkt, Ramp())
        in_order.add_reading(t, z, R_READ)
        late.add_reading(t, z, R_READ)
    assert late.add_packet(pkt_t, *pkt, Ramp())  # arrives after 13 later readings
    a, b = in_order.estimate(21 * STEP_US), late.estimate(21 * STEP_US)
    np.testing.assert_allclose(b.mean, a.mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.cov, a.cov, rtol=1e-12, atol=1e-15)
    # an older packet than one already fused is ignored
    assert not late.add_packet(pkt_t - 1, *pkt, Ramp())


def test_uncertainty_grows_with_age():
    tr = Track(Q_JERK)
    tr.add_reading(0, [0.0, 20.0], R_READ)
    tr.add_reading(STEP_US, [2.0, 20.0], R_READ)
    stds = [tr.estimate(STEP_US + k * 500_000).std for k in range(6)]
    for s0, s1 in zip(stds, stds[1:], strict=False):
        assert np.all(s1 > s0)


def test_nees_and_nis_are_consistent_on_a_simulated_truth():
    rng = np.random.default_rng(4)
    truth, zs = _readings(3000, rng)
    tr = Track(Q_JERK, history_s=0.5)
    nees_v = []
    for i, z in enumerate(zs):
        t = (i + 1) * STEP_US
        tr.add_reading(t, z, R_READ)
        if i >= 20:
            nees_v.append(nees(tr.estimate(t), truth[i]))
    lo, hi = chi2_interval(3)
    inside = np.mean((np.array(nees_v) >= lo) & (np.array(nees_v) <= hi))
    assert 0.93 <= inside <= 0.97
    assert np.mean(nees_v) == pytest.approx(3.0, rel=0.08)
    nis = np.array([v for (t, _), v in tr.nis.items() if t > 20 * STEP_US])
    assert np.mean(nis) == pytest.approx(2.0, rel=0.1)


def test_update_with_an_exact_measurement_takes_it():
    g = Gaussian.of([0.0, 10.0, 0.0], np.diag([4.0, 1.0, 1.0]))
    post, _ = update(g, np.array([1.0, 11.0]), H_POS_SPEED, np.eye(2) * 1e-12)
    np.testing.assert_allclose(post.mean[:2], [1.0, 11.0], atol=1e-9)


# -- the packets' forecasts and the shared packet-only estimates -----------------------------

from tests.test_predict import _packet  # noqa: E402  (the predictor tests' packet)


def test_a_packet_forecast_follows_its_plan_then_its_gp():
    from cosim.estimation.tracks import PacketForecast
    from cosim.predict import Predictor

    pred = Predictor(7, 0.1, fresh_age_s=0.1)
    pkt = _packet()
    fc = PacketForecast(pkt, pred.gp_model)
    assert fc.accel(350_000) == pytest.approx(-2.0)
    assert fc.speed_var(600_000) == 0.0 and fc._gp_a is None  # the GP not evaluated
    mean, std = pred.gp_model(pkt).predict(np.array([1.0, 1.1]))
    assert fc.accel(1_000_000) == pytest.approx((mean[1] - mean[0]) / 0.1)
    assert fc.speed_var(1_000_000) == pytest.approx(std[0] ** 2)
    no_gp = PacketForecast(_packet(gp=False), pred.gp_model)
    assert no_gp.accel(1_500_000) == 0.0 and no_gp.speed_var(1_500_000) == 0.0


def test_packet_estimates_are_shared_and_grow_with_age():
    from cosim.estimation.tracks import PacketEstimates, PacketForecast, packet_state_cov
    from cosim.predict import Predictor

    pred = Predictor(7, 0.1, fresh_age_s=0.1)
    est = PacketEstimates(Q_JERK, packet_state_cov(0.01, 0.01, 0.05), (-6.0, 2.0),
                          lambda p: PacketForecast(p, pred.gp_model))
    pkt = _packet()
    g1 = est.estimate(pkt, 200_000)
    assert est.estimate(pkt, 200_000) is g1
    # on the plan the mean follows the plan's constant deceleration exactly
    assert g1.mean == pytest.approx([100.0 + 20 * 0.2 - 0.04, 19.6, -2.0])
    stds = [est.estimate(pkt, t).std for t in (200_000, 700_000, 1_500_000, 3_000_000)]
    for s0, s1 in zip(stds, stds[1:], strict=False):
        assert np.all(s1 > s0)


# -- one follower's fused beliefs ------------------------------------------------------------

def _fusion(reading_std=(0.5, 0.1), z=2.33, max_age_s=2.0):
    from cosim.estimation.fusion import Fusion, packet_forecast_factory
    from cosim.estimation.tracks import PacketEstimates, packet_state_cov
    from cosim.predict import Predictor

    pred = Predictor(7, 0.1, fresh_age_s=0.2, clip_speed_at_zero=True)
    shared = PacketEstimates(Q_JERK, packet_state_cov(0.01, 0.01, 0.05), (-6.0, 2.0),
                             packet_forecast_factory(pred))
    cov = None if reading_std is None else np.diag(np.square(reading_std))
    return Fusion(4, shared, pred, cov, z, max_age_s), pred


def _cruise_packet(sender, t_gen_us, x0, v, a=0.0, seq=None, n=7):
    from cosim.network.beacon import Beacon

    t = t_gen_us / 1e6
    x = x0 + v * t + 0.5 * a * t * t
    vv = v + a * t
    plan_v = np.maximum(vv + a * 0.1 * np.arange(n + 1), 0.0)
    plan_x = x + 0.1 * np.concatenate(([0.0], np.cumsum(plan_v[:-1])))
    return Beacon(sender=sender, seq=t_gen_us // 100_000 if seq is None else seq,
                  t_gen_us=t_gen_us, x_m=x, v_mps=vv, a_mps2=a, u_mps2=a,
                  speed_samples_mps=np.full(5, vv), sample_period_s=0.1, gp_gamma_s=np.nan,
                  gp_noise_mps=np.nan, gp_signal_mps=np.nan, gp_mean="centred",
                  plan_t_us=t_gen_us, plan_x_m=plan_x, plan_v_mps=plan_v,
                  plan_a_mps2=np.full(n + 1, a), plan_step_s=0.1)


def test_noisy_readings_are_filtered_and_the_margin_is_z_sigma():
    fusion, pred = _fusion(reading_std=(0.5, 0.1), z=2.0)
    rng = np.random.default_rng(5)
    errs, margins = [], []
    for k in range(1, 200):  # the predecessor cruises at 20 m/s from x = 100 m; no packets
        t = k * STEP_US
        true_x = 100.0 + 20.0 * t / 1e6
        fusion.observe_reading(t, true_x + 0.5 * rng.standard_normal(),
                               20.0 + 0.1 * rng.standard_normal())
        b = fusion.beliefs({}, {}, t)[3]
        g = fusion.track.estimate(t)
        errs.append(g.mean[0] - true_x)
        margins.append(g.mean[0] - b.x_m[0])
        assert b.source == "sensor"
        assert b.x_m[0] == pytest.approx(g.mean[0] - 2.0 * g.std[0])
    errs = np.array(errs[50:])
    assert np.std(errs) < 0.25  # the raw readings' 0.5 m halved at least
    assert np.all(np.array(margins[50:]) > 0.0)
    assert np.mean(np.abs(errs) <= np.array(margins[50:])) > 0.9  # z = 2: ~95 % covered


def test_a_fresher_packet_beats_a_stale_reading():
    fusion, pred = _fusion(reading_std=(0.1, 0.05))
    # a reading at 0 s of a vehicle cruising at 20 m/s, then it brakes at -4 m/s^2 from 0.1 s
    fusion.observe_reading(0, 100.0, 20.0)
    t_now = 900_000
    pkt = _cruise_packet(3, 100_000, 100.0, 20.0, a=0.0, seq=1)
    latest = {3: pkt}
    fusion.beliefs({3: pred.belief(pkt, 200_000)}, latest, 200_000)
    brake = _cruise_packet(3, 700_000, 100.0 + 20.0 * 0.1 - 0.5 * 4 * 0.0, 20.0, seq=7)
    # the braking packet: generated at 0.7 s, after 0.6 s at -4 m/s^2 (v = 17.6)
    from dataclasses import replace
    brake = replace(brake, x_m=100.0 + 20.0 * 0.7 - 2.0 * 0.36, v_mps=17.6, a_mps2=-4.0,
                    plan_v_mps=np.maximum(17.6 - 0.4 * np.arange(8), 0.0),
                    plan_a_mps2=np.full(8, -4.0))
    latest = {3: brake}
    b = fusion.beliefs({3: pred.belief(brake, t_now)}, latest, t_now)[3]
    assert b.v_mps[0] == pytest.approx(17.6 - 4.0 * 0.2, abs=0.1)  # not the reading's 20
    held = 100.0 + 20.0 * 0.9  # the stale reading dead-reckoned
    assert b.x_m[0] < held - 0.5


def test_a_packet_too_old_is_no_ghost_but_the_predecessor_stays():
    fusion, pred = _fusion(reading_std=None, max_age_s=2.0)
    old = {2: _cruise_packet(2, 0, 130.0, 27.0), 3: _cruise_packet(3, 0, 110.0, 27.0)}
    now = 3_000_000
    beliefs = {j: pred.belief(p, now) for j, p in old.items()}
    out = fusion.beliefs(beliefs, old, now)
    assert set(out) == {3}
    # the predecessor's estimate after 3 s on its last packet alone: metres of uncertainty
    assert beliefs[3].x_m[0] - out[3].x_m[0] > 1.0
    assert out[3].v_std_mps[0] > 0.5


def test_the_initial_packet_is_fused():
    """The steady-state packet every receiver holds at t = 0 has seq -1: it is fused like any
    other (a follower must not start from one noisy reading with an unknown acceleration)."""
    fusion, pred = _fusion(reading_std=(0.1, 0.12))
    pkt = _cruise_packet(3, -100_000, 102.0, 27.0, seq=-1)
    out = fusion.beliefs({3: pred.belief(pkt, 0)}, {3: pkt}, 0)
    assert fusion.track.started
    assert out[3].v_mps[0] == pytest.approx(27.0, abs=1e-3)
    assert fusion.track.estimate(0).std[0] < 0.02


def test_without_a_forecast_the_larger_jerk_noise_applies():
    """Beyond a packet's plan (or with no packet) the vehicle's manoeuvres are unknown: the
    track's covariance grows with the unknown-jerk density."""
    known = Track(Q_JERK, jerk_psd_unknown=20.0)
    known.add_reading(0, [0.0, 20.0], R_READ)
    p_unknown = known.estimate(1_000_000).cov
    same = Track(Q_JERK)
    same.add_reading(0, [0.0, 20.0], R_READ)
    assert p_unknown[0, 0] > same.estimate(1_000_000).cov[0, 0] + 0.5


def test_a_vehicle_unseen_for_long_is_bounded_by_braking_from_its_last_estimate():
    """Without readings or packets the covariance grows without bound; the belief's position
    stays at or ahead of where braking at the limit from the last estimate's lower bounds
    would have stopped it (it does not reverse)."""
    fusion, pred = _fusion(reading_std=(0.1, 0.1))
    fusion.observe_reading(0, 100.0, 20.0)
    b = fusion.beliefs({}, {}, 30_000_000)[3]  # 30 s later
    g = fusion.track.estimate(30_000_000)
    assert g.mean[0] - 2.33 * g.std[0] < 0.0  # the plain bound would be far behind
    assert b.x_m[0] >= 100.0 - 1.0 and b.x_m[0] <= 100.0 + 20.0**2 / (2 * 6.0) + 1.0
