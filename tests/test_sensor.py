"""The onboard range sensor and the re-anchored beliefs (design decision 2, revised)."""

from __future__ import annotations

import numpy as np
import pytest

import cosim
from cosim import rng
from cosim.config import ConfigError
from cosim.control.base import Belief
from cosim.parts import make_sensor
from cosim.parts.sensor import OwnStateSensor, RangeSensor, RangeSensorParams
from cosim.predict import Predictor
from cosim.vehicle import Plant, PlantParams

US = 1_000_000


def _plant(gap_m: float = 10.0, v_front: float = 20.0, v_rear: float = 22.0) -> Plant:
    return Plant([15.0 + gap_m, 10.0], [v_front, v_rear], [0.0, 0.0], PlantParams(), 0.01)


EXACT = {"gap_noise_std_m": 0.0, "range_rate_noise_std_mps": 0.0, "dropout_prob": 0.0,
         "latency_s": 0.0}
"""The range sensor's keys that make it exact (its defaults are a real radar's)."""


def _sensor(plant, **cfg) -> RangeSensor:
    return RangeSensor(plant, 1, RangeSensorParams(**{**EXACT, **cfg}),
                       rng.stream(0, 0, "sensor", 1))


def test_an_exact_sensor_reads_the_true_gap_and_range_rate():
    m = _sensor(_plant()).measure(0)
    assert m.has_range and m.gap_m == pytest.approx(10.0) and m.range_rate_mps == -2.0
    assert m.reading_age_s == 0.0 and (m.x_m, m.v_mps) == (10.0, 22.0)
    lead = RangeSensor(_plant(), 0, RangeSensorParams(),
                       rng.stream(0, 0, "sensor", 0)).measure(0)
    assert not lead.has_range  # the leader has no predecessor


def test_noise_has_the_configured_spread_and_the_same_draws_whatever_the_dropout():
    plant = _plant()
    noisy = _sensor(plant, gap_noise_std_m=0.5, range_rate_noise_std_mps=0.2)
    reads = np.array([[m.gap_m, m.range_rate_mps] for m in
                      (noisy.measure(k * 100_000) for k in range(4000))])
    assert reads[:, 0].mean() == pytest.approx(10.0, abs=0.03)
    assert reads[:, 0].std() == pytest.approx(0.5, rel=0.05)
    assert reads[:, 1].std() == pytest.approx(0.2, rel=0.05)
    # a lossy sensor draws the same numbers: the updates it keeps carry the same noise
    lossy = _sensor(plant, gap_noise_std_m=0.5, range_rate_noise_std_mps=0.2,
                    dropout_prob=0.3)
    kept = [k for k in range(4000) if lossy.measure(k * 100_000).reading_age_s == 0.0]
    assert 0.65 < len(kept) / 4000 < 0.75
    again = _sensor(plant, gap_noise_std_m=0.5, range_rate_noise_std_mps=0.2,
                    dropout_prob=0.3)
    for k in range(kept[-1] + 1):
        m = again.measure(k * 100_000)
        if k in set(kept[:50]):
            assert m.gap_m == reads[k, 0]


def test_between_updates_and_after_dropouts_the_reading_is_dead_reckoned():
    s = _sensor(_plant(), period_s=0.3)
    first = s.measure(0)
    mid = s.measure(200_000)
    assert mid.reading_age_s == pytest.approx(0.2)
    assert mid.gap_m == pytest.approx(first.gap_m + first.range_rate_mps * 0.2)
    always_lost = _sensor(_plant(), dropout_prob=1.0)
    assert not always_lost.measure(0).has_range  # nothing was ever read


def test_no_reading_beyond_the_maximum_range():
    assert not _sensor(_plant(gap_m=250.0), max_range_m=200.0).measure(0).has_range
    assert _sensor(_plant(gap_m=150.0), max_range_m=200.0).measure(0).has_range


def test_a_reading_describes_the_truth_one_latency_earlier():
    plant = _plant()
    s = _sensor(plant, latency_s=0.2)
    assert not s.measure(0).has_range and not s.measure(100_000).has_range
    m = s.measure(200_000)  # the reading of t = 0, 0.2 s old
    assert m.reading_t_us == 0 and m.reading_age_s == pytest.approx(0.2)
    # the predecessor's absolute state then: the ego's state then plus the reading
    assert (m.ahead_x_m, m.ahead_v_mps) == (pytest.approx(25.0), pytest.approx(20.0))
    assert m.gap_m == pytest.approx(10.0 - 2.0 * 0.2)  # dead-reckoned to now


def test_a_bias_shifts_every_gap_reading():
    assert _sensor(_plant(), gap_bias_m=0.7).measure(0).gap_m == pytest.approx(10.7)


def test_the_perfect_sensor_reads_the_truth_at_any_range_and_draws_nothing():
    sc = cosim.Scenario().with_overrides({"sensor.model": "perfect"})
    stream = rng.stream(0, 0, "sensor", 1)
    before = stream.bit_generator.state
    m = make_sensor(sc, _plant(gap_m=900.0), 1, stream).measure(0)
    assert m.gap_m == pytest.approx(900.0) and m.reading_age_s == 0.0
    assert stream.bit_generator.state == before
    assert not sc.sensor.model_params.certainly_draws()


def test_the_default_sensor_is_the_data_sheet_radar():
    p = cosim.Scenario().sensor.model_params
    assert isinstance(p, RangeSensorParams)
    assert (p.gap_noise_std_m, p.range_rate_noise_std_mps, p.max_range_m, p.latency_s) == (
        0.1, 0.12, 250.0, 0.1)
    assert p.certainly_draws()


def test_the_period_must_be_a_multiple_of_the_control_period():
    with pytest.raises(ConfigError, match="sensor.period_s"):
        cosim.Scenario().with_overrides({"sensor.period_s": 0.15})
    with pytest.raises(ConfigError, match="sensor.latency_s"):
        cosim.Scenario().with_overrides({"sensor.latency_s": 0.05})


def test_make_sensor_follows_the_model():
    plant = _plant()
    off = make_sensor(cosim.Scenario().with_overrides({"sensor.model": "none"}), plant, 1,
                      rng.stream(0, 0, "sensor", 1))
    on = make_sensor(cosim.Scenario(), plant, 1, rng.stream(0, 0, "sensor", 1))  # default
    assert isinstance(off, OwnStateSensor) and isinstance(on, RangeSensor)
    # with the range sensor, a follower's controller also knows the vehicle ahead, heard or not
    assert off.known(()) == () and on.known(()) == (0,) and on.known((0,)) == (0,)
    lead = make_sensor(cosim.Scenario(), plant, 0, rng.stream(0, 0, "sensor", 0))
    assert lead.known(()) == ()


def _belief(v, std=None, x0=100.0, source="gp"):
    v = np.asarray(v, float)
    std = np.zeros_like(v) if std is None else np.asarray(std, float)
    x = x0 + np.r_[0.0, np.cumsum(v[:-1]) * 0.1]
    return Belief.create(3, source, 0.4, x, v, std, np.zeros_like(v), 1.5)


def test_reanchoring_keeps_the_shape_and_moves_to_the_measurement():
    p = Predictor(3, 0.1, 0.1)
    b = _belief([10.0, 9.6, 9.2, 8.8], std=[0.3, 0.5, 0.7, 0.9])
    r = p.reanchor(b, 95.0, 8.0, 0.1)
    assert r.x_m[0] == 95.0 and r.v_mps[0] == 8.0
    np.testing.assert_allclose(np.diff(r.v_mps), np.diff(b.v_mps))
    np.testing.assert_allclose(r.x_m[1:], 95.0 + np.cumsum(r.v_mps[:-1]) * 0.1)
    np.testing.assert_allclose(r.v_std_mps, np.sqrt([0.0, 0.16, 0.40, 0.72] + np.full(4, 0.01)))
    assert (r.source, r.age_s, r.u_mps2) == ("gp", 0.4, 1.5)


def test_reanchored_speeds_are_clipped_at_zero_only_when_asked():
    b = _belief([2.0, 1.0, 0.0, -1.0])
    assert Predictor(3, 0.1, 0.1).reanchor(b, 50.0, 1.0).v_mps.min() < 0.0
    clipped = Predictor(3, 0.1, 0.1, clip_speed_at_zero=True).reanchor(b, 50.0, 1.0)
    np.testing.assert_array_equal(clipped.v_mps, [1.0, 0.0, 0.0, 0.0])
    assert clipped.x_m[-1] == clipped.x_m[1]  # stopped: the position stays


def _braking_run(**extra):
    sc = cosim.Scenario().with_overrides({"duration_s": 25.0, "controller.name": "linear",
                                          "channel.per": 0.6, "topology.r": 1, **extra})
    return cosim.run(sc)


def test_the_run_records_the_sensed_gap_which_equals_the_true_gap():
    r = _braking_run(**{"sensor.model": "perfect"})
    ts = r.timeseries
    f = ts[ts.vehicle > 0]
    np.testing.assert_allclose(f.sensed_gap_m, f.gap_m, atol=1e-9)
    assert ts[ts.vehicle == 0].sensed_gap_m.isna().all()
    v = r.trace.v_mps
    np.testing.assert_allclose(r.trace.sensed_range_rate_mps[:, 1:], v[:, :-1] - v[:, 1:],
                               atol=1e-9)
    assert "sensed_gap_m" not in _braking_run(**{"sensor.model": "none"}).timeseries.columns


@pytest.mark.slow
def test_a_predecessor_that_is_not_heard_is_followed_by_its_sensor_belief():
    """leader_only: followers 2..9 hear only the leader; with the sensor they still know the
    vehicle ahead (a 'sensor' belief): the SMPC keeps its distance from it; the linear
    baseline keeps following the heard leader (its feed-forward needs packets)."""
    from cosim.engine import Simulation

    base = {"duration_s": 40.0, "topology.name": "leader_only"}
    sc = cosim.Scenario().with_overrides({**base, "sensor.model": "range"})
    sim = Simulation(sc)
    assert sim.vehicles[5].estimator.in_neighbors == (0, 4)
    assert sim.vehicles[5].controller.mld.in_neighbors == (0, 4)
    r = cosim.run(sc)
    assert r.metric("collisions") == 0 and r.metric("min_gap_m") > 0.5
    lin = {**base, "controller.name": "linear"}
    on = cosim.run(cosim.Scenario().with_overrides({**lin, "sensor.model": "range"}))
    off = cosim.run(cosim.Scenario().with_overrides(lin))
    assert on.metric("collisions") == off.metric("collisions") == 0


def test_gp_forecasts_clipped_at_zero_stop_and_stay_stopped():
    """A linear-trend forecast of a vehicle braking to a stop: without the clip it reverses."""
    from cosim.gp import GPModel
    from cosim.network.beacon import Beacon

    t = np.array([-0.4, -0.3, -0.2, -0.1, 0.0])
    v = 1.6 - 4.0 * (t + 0.4)  # 1.6 -> 0.0 m/s at -4 m/s^2
    model = GPModel(t, v, gamma_s=5.0, noise_mps=1e-3, mean="linear")
    plan = np.zeros(8)
    pkt = Beacon(sender=1, seq=0, t_gen_us=0, x_m=0.0, v_mps=0.0, a_mps2=-4.0, u_mps2=-4.0,
                 speed_samples_mps=v, sample_period_s=0.1, gp_gamma_s=5.0,
                 gp_noise_mps=1e-3, gp_signal_mps=1.0, gp_mean="linear", plan_t_us=0,
                 plan_x_m=plan, plan_v_mps=plan, plan_a_mps2=plan, plan_step_s=0.1, gp=model)
    raw = Predictor(7, 0.1, 0.0).belief(pkt, 300_000)
    assert raw.source == "gp" and raw.v_mps.min() < -1.0 and raw.x_m[-1] < raw.x_m[0]
    clipped = Predictor(7, 0.1, 0.0, clip_speed_at_zero=True).belief(pkt, 300_000)
    assert (clipped.v_mps == 0.0).all()
    assert np.ptp(clipped.x_m) == 0.0 and clipped.x_m[0] >= 0.0
    mean, _ = Predictor(7, 0.1, 0.0, clip_speed_at_zero=True).gp_forecast(pkt, np.arange(5.0))
    assert (mean >= 0.0).all()
