"""Cross-check of the linear baseline against SUMO's Plexe PLOEG (``carFollowModel="CC"``).

The paper's 60 s, 10-vehicle scenario with ideal predecessor communication, run by cosim and by
SUMO with our leader's trajectory imposed. Tolerances come from the measurement recorded in
``docs/crosscheck_sumo.md`` (SUMO 1.28, step 0.1 s):

* SUMO vs the numpy replica of Plexe's PLOEG + first-order lag (``ploeg_reference``, radar
  information, "folm" plant): measured RMS dv 1.6e-6 m/s (4.2e-6 at a 0.01 s step), max |dv|
  1.0e-5 (3.3e-5) m/s, max |dgap| 1.3e-5 (3.8e-5) m; the residue is the 6-significant-digit
  printing of ``ccsa``. Bound: 1e-4 m/s RMS, 1e-3 m/s and 1e-3 m max. This is the test that
  the SUMO keys and settings are applied as intended (a wrong gain, headway, lag or bound
  shows up at the 1e-2 level or more).
* SUMO vs the same PLOEG on cosim's exact plant with radar information: the lag model and
  ballistic steps only. Measured RMS dv <= 0.066 m/s, |d min gap| 0.047 m. Bound: 0.1 m/s and
  0.1 m per vehicle.
* cosim vs SUMO: dominated by cosim's information timing (the follower's v_p is the previous
  tick's packet value, 0.1 s old, while Plexe reads the radar), a lag that accumulates along the
  string. Measured RMS dv 0.178 m/s (vehicle 1) to 1.173 m/s (vehicle 9), about
  0.06 + 0.125 i m/s; bound 1.25 x that line, 0.075 + 0.156 i m/s. Min gaps: measured
  |d min gap| <= 1.09 m; bound 1.3 m.

Lossy communication (``run_sumo_ploeg(..., packets=...)``): with every packet delivered the run
is the ideal one bit for bit; with losses a follower's ``ccpsa`` is stale exactly on the steps
after a lost beacon (``feed_schedule``, tested without SUMO too), and SUMO matches the replica
fed the same way. Collisions: ``stop`` / ``end`` / ``warn`` at SUMO-step resolution against
cosim's counts. Tests that run SUMO are slow and skip without libsumo; the feed schedule's
tests are fast and need no SUMO.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import cosim
from cosim.crosscheck import plexe
from cosim.crosscheck import sumo as xs

REPO = Path(__file__).resolve().parent.parent
HAVE_LIBSUMO = importlib.util.find_spec("libsumo") is not None


def needs_sumo(test):
    """Slow, and skipped cleanly without libsumo."""
    return pytest.mark.slow(pytest.mark.skipif(not HAVE_LIBSUMO,
                                               reason="needs libsumo (pip install "
                                               "'cosim[sumo]')")(test))


@pytest.fixture(scope="module")
def runs():
    try:
        plexe._netconvert()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    import cosim

    sc = xs.baseline_scenario()
    result = cosim.run(sc)
    ours = result.timeseries
    sumo = xs.run_sumo_ploeg(sc, ours=ours, settings=xs.SumoSettings(step_s=0.1))
    return sc, result, ours, sumo


@needs_sumo
def test_tables_have_our_columns_and_ticks(runs):
    _, _, ours, sumo = runs
    assert list(sumo.columns) == list(xs.COLUMNS)
    assert len(sumo) == len(ours)
    np.testing.assert_allclose(sumo.t_s.to_numpy(), ours.t_s.to_numpy(), atol=1e-9)
    assert sumo.attrs["sumo_version"].startswith("SUMO")


@needs_sumo
def test_leader_is_imposed(runs):
    _, _, ours, sumo = runs
    lo, ls = ours[ours.vehicle == 0], sumo[sumo.vehicle == 0]
    np.testing.assert_allclose(ls.v_mps.to_numpy(), lo.v_mps.to_numpy(), atol=1e-9)
    # ballistic (trapezoid) positions: measured 3.3e-3 m at 0.1 s
    assert sumo.attrs["leader_max_abs_dx_m"] < 0.01


@needs_sumo
def test_no_collision(runs):
    _, result, _, sumo = runs
    assert result.metric("collisions") == 0.0
    assert result.metric("min_gap_m") > 0.0
    assert sumo.attrs["collisions"] == 0
    assert min(sumo.attrs["min_gap_step_m"].values()) > 0.0


@needs_sumo
def test_sumo_matches_the_plexe_replica(runs):
    sc, _, ours, sumo = runs
    ref = xs.ploeg_reference(sc, ours, information="radar", plant="folm", step_s=0.1)
    cmp = xs.compare(ref, sumo)
    assert cmp["all"]["rms_dv_mps"] < 1e-4
    assert cmp["all"]["max_abs_dv_mps"] < 1e-3
    assert cmp["all"]["max_abs_dgap_m"] < 1e-3


@needs_sumo
def test_sumo_matches_the_plexe_replica_at_10_ms(runs):
    sc, _, ours, _ = runs
    sumo = xs.run_sumo_ploeg(sc, ours=ours, settings=xs.SumoSettings(step_s=0.01))
    ref = xs.ploeg_reference(sc, ours, information="radar", plant="folm", step_s=0.01)
    cmp = xs.compare(ref, sumo)
    assert cmp["all"]["rms_dv_mps"] < 1e-4
    assert cmp["all"]["max_abs_dgap_m"] < 1e-3
    assert sumo.attrs["collisions"] == 0
    assert min(sumo.attrs["min_gap_step_m"].values()) > 0.0


@needs_sumo
def test_replica_reproduces_cosim(runs):
    # Documents the report's explanation: cosim = PLOEG on the previous tick's packet, dead-
    # reckoned with its acceleration. If the baseline's information changes, update the
    # replica and the report.
    sc, _, ours, _ = runs
    ref = xs.ploeg_reference(sc, ours, information="packet_extrapolated", plant="exact")
    assert xs.compare(ours, ref)["all"]["max_abs_dv_mps"] < 1e-9


@needs_sumo
def test_lag_model_difference_is_small(runs):
    sc, _, ours, sumo = runs
    ref = xs.ploeg_reference(sc, ours, information="radar", plant="exact")
    cmp = xs.compare(ref, sumo)
    for i in range(1, sc.platoon.n_vehicles):
        assert cmp[i]["rms_dv_mps"] < 0.1, (i, cmp[i])
        assert abs(cmp[i]["dmin_gap_m"]) < 0.1, (i, cmp[i])


@needs_sumo
def test_cosim_agrees_with_sumo_within_the_measured_bounds(runs):
    sc, _, ours, sumo = runs
    cmp = xs.compare(ours, sumo)
    for i in range(1, sc.platoon.n_vehicles):
        # measured: RMS dv 0.013 (vehicle 1) .. 0.081 m/s (vehicle 9), min gaps 5-6 cm apart
        assert cmp[i]["rms_dv_mps"] < 0.02 + 0.01 * i, (i, cmp[i])
        assert cmp[i]["max_abs_dv_mps"] < 0.3, (i, cmp[i])
        assert abs(cmp[i]["dmin_gap_m"]) < 0.1, (i, cmp[i])
    assert cmp["all"]["min_gap_sumo_m"] > 0.0 and cmp["all"]["min_gap_ours_m"] > 0.0


@needs_sumo
def test_compare_of_identical_tables_is_zero(runs):
    _, _, ours, _ = runs
    cmp = xs.compare(ours, ours)
    assert cmp["all"]["max_abs_dv_mps"] == 0.0
    assert cmp["all"]["dmin_gap_m"] == 0.0
    assert 0 not in cmp  # the leader has no gap


@needs_sumo
def test_rejects_scenarios_plexe_cannot_represent():
    from cosim.config import ConfigError

    with pytest.raises(ConfigError):
        xs.run_sumo_ploeg(xs.baseline_scenario({"platoon.standstill_m": 3.0}))
    with pytest.raises(ConfigError):
        xs.run_sumo_ploeg(xs.baseline_scenario({"channel.per": 0.1}))


# -- lossy communication: the feed schedule (no SUMO needed) ---------------------------------


def _packets(seqs, *, sender=0, receiver=1, period_s=0.1, lost=(), latency_s=None):
    """A packet table of one link: beacon s sent at s * period_s, ``lost`` seqs dropped,
    ``latency_s`` a {seq: latency} map (0 otherwise)."""
    latency_s = latency_s or {}
    rows = []
    for s in seqs:
        t = s * period_s
        lat = np.nan if s in lost else latency_s.get(s, 0.0)
        rows.append((t, sender, receiver, s, int(np.isfinite(lat)), lat, t + lat))
    return pd.DataFrame(rows, columns=["t_send_s", "sender", "receiver", "seq", "delivered",
                                       "latency_s", "t_recv_s"])


def test_feed_schedule_zero_latency_uses_each_beacon_at_the_next_tick():
    lost = {2, 3, 7}
    src = xs.feed_schedule(_packets(range(10), lost=lost), 2, 11, 0.1)
    assert src.shape == (11, 2) and (src[:, 0] == -1).all()
    held = -1
    for n in range(11):
        if n >= 1 and (n - 1) not in lost:
            held = n - 1  # beacon n - 1 left after tick n - 1: visible to tick n
        assert src[n, 1] == held, n
    assert src[0, 1] == -1 and src[3, 1] == 1 and src[4, 1] == 1 and src[5, 1] == 4


def test_feed_schedule_at_a_finer_sumo_step():
    # 0.01 s steps: beacon s is the output of step 10 s, usable from step 10 s + 1 on
    src = xs.feed_schedule(_packets(range(3), lost={1}), 2, 31, 0.01)
    expected = np.full(31, -1)
    expected[1:] = 0
    expected[21:] = 20
    np.testing.assert_array_equal(src[:, 1], expected)


def test_feed_schedule_latency_and_stale_arrivals():
    # seq 1 arrives 0.15 s late (t = 0.25 -> from step 3); seq 3 arrives at 0.65 s, after
    # seq 4 (0.4 s): the older one is ignored, as cosim ignores stale packets
    src = xs.feed_schedule(_packets(range(8), latency_s={1: 0.15, 3: 0.35}), 2, 9, 0.1)
    np.testing.assert_array_equal(src[:, 1], [-1, 0, 0, 2, 2, 4, 5, 6, 7])


def test_feed_schedule_rejects_tables_it_cannot_use():
    with pytest.raises(ValueError, match="link 1 -> 2"):
        xs.feed_schedule(_packets(range(3)), 3, 4, 0.1)
    with pytest.raises(ValueError, match="missing columns"):
        xs.feed_schedule(_packets(range(3)).drop(columns=["t_recv_s"]), 2, 4, 0.1)


@pytest.fixture(scope="module")
def short_linear():
    sc = xs.baseline_scenario({"duration_s": 25.0})
    return sc, cosim.run(sc)


def test_replica_with_every_packet_delivered_is_the_ideal_replica(short_linear):
    sc, r = short_linear
    assert r.packets.delivered.all()
    ideal = xs.ploeg_reference(sc, r.timeseries)
    fed = xs.ploeg_reference(sc, r.timeseries, packets=r.packets)
    pd.testing.assert_frame_equal(ideal, fed, check_exact=True)


def test_replica_without_packets_has_no_feed_forward(short_linear):
    # every beacon lost: u_p stays the initial packet's 0, so the followers differ from the
    # ideal replica as soon as the leader's input does
    sc, r = short_linear
    none = r.packets.assign(delivered=0, latency_s=np.nan, t_recv_s=np.nan)
    ideal = xs.ploeg_reference(sc, r.timeseries)
    blind = xs.ploeg_reference(sc, r.timeseries, packets=none)
    assert xs.compare(ideal, blind)["all"]["max_abs_dv_mps"] > 0.1
    with pytest.raises(ValueError, match="folm"):
        xs.ploeg_reference(sc, r.timeseries, plant="exact", packets=r.packets)


# -- lossy communication in SUMO -----------------------------------------------------------


@needs_sumo
def test_sumo_with_every_packet_delivered_is_the_ideal_run_bit_for_bit(runs):
    sc, result, ours, sumo = runs
    assert result.packets.delivered.all()
    fed = xs.run_sumo_ploeg(sc, ours=ours, packets=result.packets)
    pd.testing.assert_frame_equal(sumo, fed, check_exact=True)
    assert fed.attrs["feed"] == "packets" and sumo.attrs["feed"] == "ideal"
    assert set(fed.attrs["stale_steps"].values()) == {0}
    np.testing.assert_array_equal(fed.attrs["feed_step"], sumo.attrs["feed_step"])
    assert fed.attrs["min_gap_step_m"] == sumo.attrs["min_gap_step_m"]


@needs_sumo
def test_an_outage_on_one_link_changes_only_the_vehicles_behind_it_after_it(runs):
    sc, result, ours, sumo = runs
    pk = result.packets.copy()
    out = (pk.sender == 3) & (pk.receiver == 4) & pk.seq.between(100, 149)
    pk.loc[out, ["delivered", "latency_s", "t_recv_s"]] = (0, np.nan, np.nan)
    fed = xs.run_sumo_ploeg(sc, ours=ours, packets=pk)
    src = fed.attrs["feed_step"]
    n = np.arange(len(src))
    stale = (n >= 101) & (n <= 150)  # beacons 100..149 would have been used at 101..150
    np.testing.assert_array_equal(src[:, 4], np.where(stale, 99, n - 1))
    assert fed.attrs["stale_steps"] == {i: 50 if i == 4 else 0 for i in range(1, 10)}
    for i in range(1, 10):
        a, b = (d[d.vehicle == i].reset_index(drop=True) for d in (sumo, fed))
        if i < 4:  # ahead of the outage: unchanged, bit for bit
            pd.testing.assert_frame_equal(a, b, check_exact=True)
        else:  # the first stale ccpsa acts in the step 101 -> 102 (u of tick 101)
            pd.testing.assert_frame_equal(a.iloc[:101], b.iloc[:101], check_exact=True)
            cols = ["x_m", "v_mps", "a_mps2", "gap_m"]
            pd.testing.assert_frame_equal(a.loc[[101], cols], b.loc[[101], cols],
                                          check_exact=True)
            assert np.abs(a.v_mps.to_numpy() - b.v_mps.to_numpy()).max() > 1e-3, i
    ref = xs.ploeg_reference(sc, ours, packets=pk)
    cmp = xs.compare(ref, fed)["all"]
    assert cmp["rms_dv_mps"] < 1e-4 and cmp["max_abs_dgap_m"] < 1e-3


@pytest.fixture(scope="module")
def lossy_linear():
    sc = xs.baseline_scenario({"channel.per": 0.5, "sensor.model": "range"})
    return sc, cosim.run(sc)


@needs_sumo
def test_sumo_with_losses_matches_the_replica_fed_the_same_way(lossy_linear):
    sc, r = lossy_linear
    df = xs.run_sumo_ploeg(sc, ours=r.timeseries, packets=r.packets)
    ref = xs.ploeg_reference(sc, r.timeseries, packets=r.packets)
    cmp = xs.compare(ref, df)["all"]
    # measured: RMS dv 1.0e-6 m/s, max |dgap| 7.4e-6 m (the ccsa printing, as without losses)
    assert cmp["rms_dv_mps"] < 1e-4 and cmp["max_abs_dv_mps"] < 1e-3
    assert cmp["max_abs_dgap_m"] < 1e-3
    pk = r.packets
    src = df.attrs["feed_step"]
    for i in range(1, sc.platoon.n_vehicles):
        link = pk[(pk.sender == i - 1) & (pk.receiver == i)].sort_values("seq")
        delivered = link.delivered.to_numpy().astype(bool)
        # state n uses beacon n - 1 exactly when it was delivered, else an older one
        fresh = src[1:, i] == np.arange(len(src) - 1)
        np.testing.assert_array_equal(fresh, delivered)
        assert df.attrs["stale_steps"][i] == int((~delivered).sum())
    assert 0.3 < np.mean(list(df.attrs["stale_steps"].values())) / 600 < 0.7
    # the ideal run differs (the losses matter)
    ideal_ref = xs.ploeg_reference(sc.with_overrides({"channel.per": 0.0}), r.timeseries)
    assert xs.compare(ideal_ref, df)["all"]["max_abs_dv_mps"] > 0.01


@pytest.fixture(scope="module")
def blind_linear():
    """PER 1 with the range sensor: the linear baseline is plain ACC and the platoon piles up
    at the paper's hard stop (in cosim and in SUMO: every follower hits the one ahead). The
    leader brakes at the followers' limit (-4 m/s^2, the scenario these timings were measured
    on; with the default -3.8, SUMO's first contact of vehicle 2 comes 1.2 s after cosim's,
    not analysed yet)."""
    sc = xs.baseline_scenario({"channel.per": 1.0, "sensor.model": "perfect",
                               "collision.action": "ghost", "leader.input_min_mps2": 0.0,
                               "output.safety_metrics": True})
    ghost = cosim.run(sc)
    return sc, ghost


@needs_sumo
def test_at_per_1_the_feed_forward_never_updates(blind_linear):
    sc, r = blind_linear
    df = xs.run_sumo_ploeg(sc, ours=r.timeseries, packets=r.packets, collision_action="warn")
    assert (df.attrs["feed_step"] == -1).all()
    assert df.attrs["stale_steps"] == {i: 600 for i in range(1, 10)}
    ref = xs.ploeg_reference(sc, r.timeseries, packets=r.packets)
    assert xs.compare(ref, df)["all"]["rms_dv_mps"] < 1e-4
    # warn (cosim's ghost): the vehicles drive through each other; onsets counted per rear
    # vehicle, as cosim counts them (measured: one each, SUMO 0.1 s after cosim at most)
    assert df.attrs["collision_action"] == "warn"
    assert df.attrs["collisions_by_vehicle"] == {i: 1 for i in range(1, 10)}
    assert df.attrs["sumo_collisions_by_vehicle"] == df.attrs["collisions_by_vehicle"]
    assert df.attrs["collisions"] == 18  # SUMO's per-step count: both vehicles of a pair
    assert min(df.attrs["min_gap_step_m"].values()) < -10.0
    for i in range(1, 10):
        dt = df.attrs["first_collision_s"][i] - r.metric("first_collision_s", vehicle=i)
        assert 0.0 <= dt <= 0.1 + 1e-9, (i, dt)


@needs_sumo
def test_stop_puts_each_pair_at_rest_in_contact(blind_linear):
    sc, ghost = blind_linear
    stop = sc.with_overrides({"collision.action": "stop"})
    ours_stop = cosim.run(stop)
    # the leader is hit in the stop run: SUMO gets the undisturbed leader of the ghost run
    assert np.isfinite(ours_stop.trace.rest_since_s[0])
    df = xs.run_sumo_ploeg(stop, ours=ghost.timeseries, packets=ghost.packets)
    a = df.attrs
    assert a["collision_action"] == "stop"
    assert a["collisions_by_vehicle"] == {i: 1 for i in range(1, 10)}
    assert a["sumo_collisions_by_vehicle"] == a["collisions_by_vehicle"]
    assert ours_stop.metric("collisions") == 9.0
    assert min(a["min_gap_step_m"].values()) > -1e-9  # resolved contacts: gap 0, no overlap
    assert max(a["penetration_m"].values()) > 0.0     # the overlap SUMO reached in the step
    for i in range(1, 10):
        t_hit = a["first_collision_s"][i]
        # measured: 0.01-0.11 s after cosim's instant of contact (SUMO's step is 0.1 s, and
        # the pile-up behind vehicle 1 inherits its step-resolution stop)
        assert abs(t_hit - ours_stop.metric("first_collision_s", vehicle=i)) < 0.15, i
        after = df[(df.vehicle == i) & (df.t_s >= t_hit - 1e-9)]
        assert (after.v_mps == 0.0).all()
        assert np.abs(after.gap_m).max() < 1e-9  # in contact for the rest of the run
    lead = df[df.vehicle == 0]
    assert (lead[lead.t_s >= a["first_collision_s"][1] - 1e-9].v_mps == 0.0).all()


@needs_sumo
def test_end_stops_the_run_after_the_first_contact(blind_linear):
    sc, ghost = blind_linear
    end = sc.with_overrides({"collision.action": "end"})
    ours_end = cosim.run(end)
    df = xs.run_sumo_ploeg(end, ours=ghost.timeseries, packets=ghost.packets)
    a = df.attrs
    assert a["collisions_by_vehicle"] == {1: 1, **{i: 0 for i in range(2, 10)}}
    t_end = a["ended_at_s"]
    assert 0.0 <= t_end - ours_end.trace.ended_at_s <= 0.1 + 1e-9
    assert df.t_s.max() < t_end  # only the ticks before the step of contact
    assert len(df) == 10 * int(round(t_end / 0.1))
    with pytest.raises(ValueError, match="collision_action"):
        xs.run_sumo_ploeg(end, ours=ghost.timeseries, packets=ghost.packets,
                          collision_action="teleport")


# -- the comparison script ---------------------------------------------------------------------


@needs_sumo
def test_compare_script_runs_and_resumes(tmp_path):
    out = tmp_path / "cmp.md"
    cmd = [sys.executable, str(REPO / "studies" / "sumo_lossy" / "compare.py"),
           "--per", "0.5", "--trials", "2", "--duration", "5", "--jobs", "2",
           "--out", str(out), "--set", "sensor.model=range",
           "--set", "collision.action=stop"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr
    text = out.read_text()
    for label in ("| paper | 0.5 | 1 | SMPC | 2 |", "| paper | 0.5 | 1 | linear (cosim) | 2 |",
                  "| paper | 0.5 | 1 | SUMO PLOEG | 2 |", "SMPC - SUMO PLOEG"):
        assert label in text, text
    cached = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert len(cached) == 6 and sum(c.startswith("sumo-") for c in cached) == 2
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert again.returncode == 0, again.stderr
    assert "0 task(s) to run, 6 run(s) cached" in again.stderr
    assert out.read_text() == text
