"""The SimPy engine: same-instant order, determinism, loss streams, physical sanity."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import simpy

import cosim
from cosim.engine import BEACON, CONTROL, DELIVERY, PLANT, PhasedTimeout
from cosim.metrics import compute_metrics
from cosim.tables import read_table
from tests.conftest import first_reading, linear


def test_same_instant_order_is_plant_delivery_control_beacon():
    env = simpy.Environment(initial_time=0)
    seen = []
    for prio, name in [(BEACON, "beacon"), (CONTROL, "control"), (DELIVERY, "delivery"),
                       (PLANT, "plant")]:
        ev = PhasedTimeout(env, 100, prio, name)
        ev.callbacks.append(lambda e: seen.append((env.now, e.value)))
    PhasedTimeout(env, 99, BEACON, "earlier").callbacks.append(
        lambda e: seen.append((env.now, e.value)))
    env.run()
    assert seen == [(99, "earlier"), (100, "plant"), (100, "delivery"), (100, "control"),
                    (100, "beacon")]


def test_zero_latency_packets_reach_the_next_tick(paper_linear_run):
    """With zero latency a follower at tick k holds the packet generated at tick k-1."""
    aoi = paper_linear_run.trace.aoi_s
    assert np.allclose(aoi, 0.1)


@pytest.mark.parametrize("latency_s, expected_age_s", [(0.1, 0.1), (0.15, 0.2), (0.05, 0.1)])
def test_a_packet_arriving_at_a_tick_is_visible_to_it(latency_s, expected_age_s):
    r = cosim.run(linear(duration_s=2.0, **{"channel.latency_s": latency_s,
                                            "gp.enabled": False}))
    aoi = r.trace.aoi_s[3:]  # after the initial packets have been replaced
    assert np.allclose(aoi, expected_age_s)
    pk = r.packets
    assert np.allclose(pk.latency_s, latency_s)


def _csv_digest(result, tmp_path, name):
    out = tmp_path / name
    result.write(out)
    return {f: hashlib.sha256((out / f).read_bytes()).hexdigest()
            for f in ("timeseries.csv", "packets.csv", "metrics.csv")}


def test_same_seed_gives_byte_identical_csv(tmp_path):
    sc = linear(duration_s=20.0, **{"channel.per": 0.4, "topology.r": 3})
    a = _csv_digest(cosim.run(sc), tmp_path, "a")
    b = _csv_digest(cosim.run(sc), tmp_path, "b")
    assert a == b
    c = _csv_digest(cosim.run(sc.with_overrides({"seed": 7})), tmp_path, "c")
    assert c["packets.csv"] != a["packets.csv"]


def test_at_per_zero_the_seed_changes_nothing(tmp_path):
    sc = linear(duration_s=20.0, **{"sensor.model": "perfect"})
    a = _csv_digest(cosim.run(sc), tmp_path, "a")
    b = _csv_digest(cosim.run(sc.with_overrides({"seed": 12345})), tmp_path, "b")
    assert a == b


def _lost(per, seed=3):
    r = cosim.run(linear(duration_s=30.0, seed=seed, **{"channel.per": per, "topology.r": 2}))
    p = r.packets
    return set(map(tuple, p.loc[p.delivered == 0, ["sender", "receiver", "seq"]].values)), p


def test_packets_lost_at_a_lower_per_are_a_subset_of_those_at_a_higher_per():
    low, p_low = _lost(0.2)
    high, p_high = _lost(0.5)
    assert low and low < high
    assert len(p_low) == len(p_high)
    # and the rates are what was asked
    assert abs(len(low) / len(p_low) - 0.2) < 0.03
    assert abs(len(high) / len(p_high) - 0.5) < 0.03


def test_physical_sanity_of_the_paper_run(paper_linear_run):
    r = paper_linear_run
    ts = r.timeseries
    sc = r.scenario
    assert len(ts) == 600 * 10
    ahead = ["gap_m", "gap_error_m", "sensed_gap_m", "sensed_range_rate_mps"]
    assert not ts.drop(columns=ahead).isna().any().any()
    # the leader has nothing ahead; every follower's exact radar reads the true gap
    assert ts.loc[ts.vehicle == 0, ahead].isna().all().all()
    assert ts.loc[ts.vehicle > 0, ahead].notna().all().all()
    fol = ts[ts.vehicle > 0]
    assert np.allclose(fol.sensed_gap_m, fol.gap_m, atol=1e-9)
    assert (ts.v_mps >= 0.0).all()
    assert ts.a_mps2.between(sc.platoon.accel_min_mps2 - 1e-9,
                             sc.platoon.accel_max_mps2 + 1e-9).all()
    assert ts.u_mps2.between(sc.platoon.input_min_mps2, sc.platoon.input_max_mps2).all()
    x = ts.pivot(index="t_s", columns="vehicle", values="x_m").to_numpy()
    gap = ts.pivot(index="t_s", columns="vehicle", values="gap_m").to_numpy()
    assert np.allclose(gap[:, 1:], x[:, :-1] - x[:, 1:] - sc.platoon.length_m, atol=1e-12)
    assert r.metric("collisions") == 0
    assert r.metric("min_gap_m") > 0.0
    # the leader follows the paper's reference: stops, then reaches 25 m/s
    v0 = ts[ts.vehicle == 0].set_index("t_s").v_mps
    assert v0.loc[29.0] < 0.5 and abs(v0.loc[59.9] - 25.0) < 0.2
    # every follower is back at its equilibrium gap at the end
    last = ts[ts.t_s == ts.t_s.max()]
    assert (last.loc[last.vehicle > 0, "gap_error_m"].abs() < 0.5).all()


def test_run_counts_packets_per_link(paper_linear_run):
    p = paper_linear_run.packets
    assert len(p) == 600 * 9  # 9 links, one beacon per period each
    assert (p.delivered == 1).all()
    assert paper_linear_run.metric("delivery_ratio") == 1.0


def test_smpc_runs_are_deterministic(tmp_path):
    sc = cosim.Scenario().with_overrides({"duration_s": 8.0, "channel.per": 0.5,
                                          "topology.r": 3, "controller.name": "smpc"})
    a = _csv_digest(cosim.run(sc), tmp_path, "a")
    b = _csv_digest(cosim.run(sc), tmp_path, "b")
    assert a == b


def test_the_belief_mode_is_the_controllers_declaration():
    from cosim.engine import Simulation

    held = Simulation(linear(duration_s=1.0))
    assert [v.estimator.mode for v in held.vehicles] == ["predict"] + ["hold"] * 9
    used = Simulation(linear(duration_s=1.0, **{"controller.linear.use_beliefs": True}))
    assert {v.estimator.mode for v in used.vehicles} == {"predict"}
    assert all(v.estimator.mode == v.controller.belief_mode for v in used.vehicles)


def test_a_gp_is_fitted_only_where_a_receiver_can_use_it():
    """The linear baseline holds packets: its senders fit no GP and its packets carry none,
    while every other output is that of fitting them; beliefs (use_beliefs), recorded
    predictions and the SMPC fit every beaconing vehicle's GP (10 Hz; the last vehicle
    beacons only when predictions are recorded)."""
    from cosim.engine import Simulation

    held = Simulation(linear(duration_s=2.0))
    assert not any(v.sender.fits_gp for v in held.vehicles)
    res = held.run()
    assert res.gp_fits == 0
    pkts = [p for v in held.vehicles for p in v.estimator.table.latest.values()]
    assert pkts and not any(p.has_gp for p in pkts)
    for over, senders in (({"controller.linear.use_beliefs": True}, 9),
                          ({"output.predictions": True}, 10), ({"controller.name": "smpc"}, 9)):
        sim = Simulation(linear(duration_s=2.0, **over))
        assert sim.run().gp_fits == 2 * 10 * senders, over
        assert all(p.has_gp for v in sim.vehicles for p in v.estimator.table.latest.values()
                   if p.seq >= 0)
    # the fits' absence changes nothing a hold-mode receiver sees
    on = cosim.run(linear(duration_s=10.0, **{"channel.per": 0.5}))
    off = cosim.run(linear(duration_s=10.0, **{"channel.per": 0.5, "gp.enabled": False}))
    assert on.timeseries.equals(off.timeseries)


def test_the_engine_counts_the_events_it_schedules():
    """2 s of the linear baseline, r = 1, PER 0: 200 plant steps, 20 tick instants (every
    vehicle ticks at each), 9 x 20 beacons (the last vehicle is heard by nobody) and as many
    deliveries."""
    from cosim.engine import Simulation

    tr = Simulation(linear(duration_s=2.0)).run()
    assert len(tr.packets) == 180
    assert tr.events == 200 + 20 + 180 + 180


def test_the_recorder_keeps_each_ticks_measurement_command_and_diagnostics():
    from cosim.control.base import Command
    from cosim.parts import Measurement, Recorder
    from cosim.vehicle import Plant, PlantParams

    rec = Recorder(3, 2, [(0, 1)])
    plan = np.zeros(2)
    rec.control(0, 1, Measurement(1.0, 2.0, 3.0, 4.5, -0.5, 0.0),
                Command(0.25, plan, plan, plan, eb=True, solved=False,
                        info={"nodes": 7, "qp_solves": 9.0, "node_limit": 1.0,
                              "solve_time_s": 0.01}))
    rec.control(1, 0, Measurement(5.0, 6.0, 7.0), Command(-1.0, plan, plan, plan))
    plant = Plant(np.array([10.0, 0.0]), np.full(2, 20.0), np.zeros(2), PlantParams(), 0.01)
    tr = rec.trace(t_s=np.array([0.0, 0.1]), plant=plant, stale=np.zeros(2, int), gp_fits=0,
                   gp_failures=0, wall_time_s=0.0, events=0, ended_at_s=0.2)
    assert (tr.x_m[0, 1], tr.v_mps[0, 1], tr.a_mps2[0, 1], tr.u_mps2[0, 1]) == (1, 2, 3, 0.25)
    assert (tr.sensed_gap_m[0, 1], tr.sensed_range_rate_mps[0, 1]) == (4.5, -0.5)
    assert tr.eb[0, 1] and not tr.solved[0, 1] and tr.node_limit[0, 1]
    assert (tr.nodes[0, 1], tr.qp_solves[0, 1], tr.solve_time_s[0, 1]) == (7, 9, 0.01)
    assert not tr.events_active[0, 1] and not tr.eb_safe_stop[0, 1]
    # no range reading: NaN; without diagnostics: zeros; a tick not (yet) recorded is "solved"
    assert np.isnan(tr.sensed_gap_m[1, 0]) and tr.nodes[1, 0] == 0 and tr.solved[1, 0]
    assert tr.x_m.shape == (2, 2) and tr.eb.dtype == bool and tr.x_m.flags.c_contiguous
    assert tr.solved[1, 1] and tr.x_m[1, 1] == 0.0


def test_a_progress_callback_sees_the_simulated_time_and_changes_no_output(tmp_path):
    sc = linear(duration_s=3.5, **{"channel.per": 0.3, "topology.r": 2})
    seen: list[float] = []
    with_cb = cosim.run(sc, progress=seen.append)
    assert seen == [0.0, 1.0, 2.0, 3.0, 3.5]  # the start, every simulated second, the end
    assert _csv_digest(with_cb, tmp_path, "cb") == _csv_digest(cosim.run(sc), tmp_path, "no")
    ended: list[float] = []
    r = cosim.run(_blind_linear("end"), progress=ended.append)
    assert ended[-1] == r.trace.ended_at_s and ended[:-1] == [float(t) for t in range(18)]


def test_the_default_fresh_age_is_a_beacon_period_plus_jitter_plus_the_worst_p95():
    from cosim.engine import Simulation

    lat = {"channel.latency_model": "uniform", "channel.latency_min_s": 0.01,
           "channel.latency_max_s": 0.05, "timing.beacon_jitter_s": 0.02}
    sim = Simulation(linear(duration_s=1.0, **lat))
    p95 = max(lk.latency.p95_s for lk in sim.links)
    assert p95 == pytest.approx(0.048)
    ages = {v.estimator.predictor.fresh_age_us for v in sim.vehicles}
    assert ages == {round((0.1 + 0.02 + p95) * 1e6)}
    fixed = Simulation(linear(duration_s=1.0, **lat, **{"prediction.fresh_age_s": 0.3}))
    assert {v.estimator.predictor.fresh_age_us for v in fixed.vehicles} == {300_000}


def test_the_linear_baseline_drives_differently_with_beliefs_and_the_range_sensor():
    # the sensor replaces the belief's gap and speed; use_beliefs must still matter: the
    # feed-forward is then the input the belief predicts (a no-op before 2026-12-23)
    runs = {}
    for use in (False, True):
        res = cosim.run(linear(duration_s=20.0, **{"channel.per": 0.5,
                                                   "controller.linear.use_beliefs": use}))
        assert res.scenario.sensor.model == "range"
        ts = res.timeseries
        runs[use] = ts[ts.vehicle == 1].u_mps2.to_numpy()
    assert runs[False].shape == runs[True].shape
    assert not np.array_equal(runs[False], runs[True])


# -- collisions: stop, end, ghost ---------------------------------------------------------

def _blind_linear(action: str, **overrides) -> cosim.Scenario:
    """The linear baseline with every packet lost (PER 1): each follower keeps its
    predecessor's last packet, so vehicle 1 runs into the braking leader at 17.85 s (and,
    with collision.action = "stop", every follower into the vehicle at rest ahead of it).
    Blind: no range sensor, and the leader brakes at the followers' limit (the first reading)."""
    return linear(duration_s=25.0, **{"channel.per": 1.0, "collision.action": action,
                                      "sensor.model": "none", "leader.input_min_mps2": 0.0,
                                      "output.safety_metrics": True, **overrides})


@pytest.fixture(scope="module")
def blind_runs():
    return {a: cosim.run(_blind_linear(a, **{"output.predictions": a == "end"}))
            for a in ("ghost", "stop", "end")}


def test_ghost_drives_through_and_counts(blind_runs):
    r = blind_runs["ghost"]
    tr = r.trace
    assert tr.collisions.tolist() == [0, 1] + [0] * 8
    assert tr.first_collision_s[1] == pytest.approx(17.85125, abs=1e-4)
    assert tr.impact_speed_mps[1] == pytest.approx(12.005, abs=1e-3)
    assert tr.min_gap_m[1] < -50.0 and tr.end_cause == "duration" and tr.ended_at_s == 25.0
    assert r.metric("first_collision_s", 1) == tr.first_collision_s[1]
    assert r.metric("impact_speed_mps") == tr.impact_speed_mps[1]


def test_stop_pairs_come_to_rest_in_contact_and_pile_up(blind_runs):
    tr = blind_runs["stop"].trace
    ghost = blind_runs["ghost"].trace
    # every follower hits the vehicle at rest ahead of it, 18.2 m closed at 27 m/s apart
    assert tr.collisions.tolist() == [0] + [1] * 9
    assert tr.first_collision_s[1] == ghost.first_collision_s[1]
    assert tr.impact_speed_mps[1] == ghost.impact_speed_mps[1]
    assert np.diff(tr.first_collision_s[1:]) == pytest.approx(18.2 / 27.0, abs=0.01)
    assert tr.impact_speed_mps[2:] == pytest.approx(27.0, abs=1e-6)
    assert (tr.min_gap_m[1:] >= -1e-9).all() and tr.min_gap_m[1:].min() < 1e-9
    gaps = tr.x_m[:, :-1] - tr.x_m[:, 1:] - 5.0
    assert (gaps >= -1e-9).all()  # nothing drives through another vehicle
    assert np.abs(gaps[-1]).max() < 1e-9 and (tr.v_mps[-1] == 0.0).all()
    assert (tr.a_mps2[-1] == 0.0).all()
    # at rest from the first contact of each vehicle (as front or rear) on
    assert tr.rest_since_s[0] == tr.first_collision_s[1]
    assert np.array_equal(tr.rest_since_s[1:], tr.first_collision_s[1:])
    after = tr.t_s[:, None] > tr.rest_since_s[None, :]
    assert (tr.v_mps[after] == 0.0).all()
    # before the first collision everything is as in the ghost run, bit for bit
    k = int(np.searchsorted(tr.t_s, tr.first_collision_s[1]))
    assert np.array_equal(tr.x_m[:k], ghost.x_m[:k])
    assert tr.collision_time_s[1] == pytest.approx(25.0 - tr.first_collision_s[1], abs=0.011)


def test_end_outputs_stop_at_the_first_collision(blind_runs, tmp_path):
    r = blind_runs["end"]
    tr, ghost = r.trace, blind_runs["ghost"].trace
    t_c = ghost.first_collision_s[1]
    assert tr.end_cause == "collision" and tr.ended_at_s == t_c
    k = int(np.ceil(t_c / 0.1))  # the ticks before the collision (the last at 17.8 s)
    assert len(tr.t_s) == k and tr.t_s[-1] < t_c
    for name in ("x_m", "v_mps", "u_mps2", "eb", "solved", "source", "aoi_s"):
        arr = getattr(tr, name)
        assert len(arr) == k and np.array_equal(arr, getattr(ghost, name)[:k]), name
    assert tr.collisions.sum() == 1 and tr.min_gap_m[1] == pytest.approx(0.0, abs=1e-9)
    assert tr.impact_speed_mps[1] == ghost.impact_speed_mps[1]
    assert (tr.packets["t_send_us"] < t_c * 1e6).all()
    assert r.metric("ended_at_s") == t_c
    files = {p.name: p for p in r.write(tmp_path)}
    ts = read_table(files["timeseries.csv"])
    assert len(ts) == k * 10 and ts.t_s.max() == pytest.approx(17.8)
    pred = read_table(files["predictions.csv"])
    assert pred.t_s.max() == pytest.approx(17.8)
    manifest = files["manifest.json"].read_text()
    assert '"cause": "collision"' in manifest and "run ended by the first collision" in \
        r.summary()


@pytest.mark.parametrize("action", ["stop", "end"])
def test_without_a_collision_stop_and_end_change_nothing(tmp_path, action):
    sc = linear(duration_s=8.0, **{"channel.per": 0.3})
    ghost = cosim.run(sc)
    assert ghost.trace.collisions.sum() == 0
    a = _csv_digest(ghost, tmp_path, "ghost")
    b = _csv_digest(cosim.run(sc.with_overrides({"collision.action": action})), tmp_path,
                    action)
    assert a == b


def test_end_at_time_zero_is_a_config_error():
    sc = linear(duration_s=2.0, **{"platoon.standstill_m": 0.0, "collision.action": "end",
                                   "leader.profile": "table", "leader.table_time_s": [0.0],
                                   "leader.table_speed_mps": [0.0]})
    with pytest.raises(cosim.ConfigError) as err:
        cosim.run(sc)
    assert err.value.key == "collision.action"


@pytest.fixture(scope="module")
def smpc_ghost_run():
    """The first reading's SMPC (communication only, ghost collisions, EB counted after a
    collision) at PER 0.5, r = 1: vehicles 3 and 4 collide at 21.8 s and 24.0 s."""
    return cosim.run(first_reading(**{"channel.per": 0.5, "duration_s": 25.0,
                                      "output.safety_metrics": True}))


@pytest.mark.slow
def test_smpc_eb_after_the_first_collision_is_dropped_when_so_configured(smpc_ghost_run):
    r = smpc_ghost_run
    tr = r.trace
    assert tr.collisions.tolist() == [0, 0, 0, 1, 1, 0, 0, 0, 0, 0]
    sc = r.scenario.with_overrides({"collision.eb_after_collision": False})
    m = compute_metrics(tr, sc).set_index(["vehicle", "metric"]).value
    for i in range(1, 10):
        before = tr.t_s < (tr.first_collision_s[i] if i in (3, 4) else np.inf)
        assert m[str(i), "eb_duration_s"] == pytest.approx(0.1 * tr.eb[before, i].sum())
        if i not in (3, 4):
            assert m[str(i), "eb_duration_s"] == r.metric("eb_duration_s", i)
    assert m["3", "eb_duration_s"] < r.metric("eb_duration_s", 3) - 1.0  # EB after the crash
    assert m["all", "eb_duration_s"] < r.metric("eb_duration_s")


@pytest.mark.slow
def test_smpc_stop_never_lets_a_gap_go_below_zero(smpc_ghost_run):
    r = cosim.run(smpc_ghost_run.scenario.with_overrides({"collision.action": "stop"}))
    tr = r.trace
    assert tr.collisions.sum() >= 2 and (tr.min_gap_m[1:] >= -1e-9).all()
    assert tr.first_collision_s[3] == smpc_ghost_run.trace.first_collision_s[3]
    assert tr.v_mps[-1, 2] == 0.0 and tr.v_mps[-1, 3] == 0.0  # the first pair at rest
