"""Paired differences and confidence intervals over merged study metrics."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from cosim.analysis import eb_detection_delays, paired_difference, summarise, t_interval


def _metrics(rng):
    rows = []
    for trial in range(12):
        common = rng.normal(10.0, 3.0)  # the trial's shared randomness
        for r, shift in ((1, 0.0), (9, -2.0)):
            for per in (0.0, 0.5):
                v = common + shift * (per > 0) + rng.normal(0, 0.1)
                rows.append((f"{trial}-{r}-{per}", per, r, trial, "all", "eb_duration_s", v))
                rows.append((f"{trial}-{r}-{per}", per, r, trial, "3", "eb_duration_s", 1.0))
    return pd.DataFrame(rows, columns=["run_id", "channel.per", "topology.r", "trial",
                                       "vehicle", "metric", "value"])


def test_t_interval_matches_scipy():
    x = np.array([1.0, 2.0, 4.0, 7.0])
    mean, lo, hi, n = t_interval(x)
    ref = stats.t.interval(0.95, 3, loc=x.mean(), scale=stats.sem(x))
    assert n == 4 and mean == pytest.approx(3.5)
    assert (lo, hi) == pytest.approx(ref)
    assert np.isnan(t_interval([5.0])[1]) and t_interval([])[3] == 0


def test_paired_difference_removes_the_shared_trial_noise():
    m = _metrics(np.random.default_rng(0))
    d = paired_difference(m, "topology.r", 1, 9, "eb_duration_s", by=["channel.per"])
    at0 = d[d["channel.per"] == 0.0].iloc[0]
    at5 = d[d["channel.per"] == 0.5].iloc[0]
    assert at0.pairs == 12 and at5.pairs == 12
    assert at5.mean_diff == pytest.approx(-2.0, abs=0.1)
    assert at5.ci_high < 0 and at5.ci_high - at5.ci_low < 0.3  # tight: paired
    assert at0.ci_low < 0 < at0.ci_high
    # unpaired intervals would be ~30 times wider
    s = summarise(m, ["channel.per", "topology.r"], "eb_duration_s")
    assert (s.ci_high - s.ci_low).min() > 2.0
    assert at5.relative_change == pytest.approx(at5.mean_diff / at5["mean_topology.r=1"])


def test_paired_difference_names_a_missing_axis():
    m = _metrics(np.random.default_rng(1))
    with pytest.raises(KeyError, match="no axis column"):
        paired_difference(m, "channel.model", "a", "b", "eb_duration_s")
    with pytest.raises(ValueError, match="no pairs"):
        paired_difference(m, "topology.r", 1, 5, "eb_duration_s")


def _series(gap_error_m, eb, v_mps=20.0, run_id="r", vehicle=1):
    n = len(gap_error_m)
    return pd.DataFrame({"run_id": run_id, "vehicle": vehicle, "t_s": np.arange(n) * 0.1,
                         "v_mps": v_mps, "gap_error_m": gap_error_m, "eb": eb})


def test_eb_detection_delays_reads_late_early_and_missed_onsets():
    # truth crosses -0.5 m at ticks 3 and 12; EB comes 2 ticks late the first time and 1 tick
    # early the second; a third crossing (tick 20) gets no EB at all
    err = [0.0] * 30
    for i in (3, 4, 5, 12, 13, 20, 21):
        err[i] = -0.6
    eb = [0] * 30
    for i in (5, 6, 11, 12, 13):
        eb[i] = 1
    leader = _series([np.nan] * 30, [0] * 30, vehicle=0)
    d = eb_detection_delays(pd.concat([leader, _series(err, eb)]), 0.5, 0.8, window_s=0.5)
    assert d.vehicle.tolist() == [1, 1, 1]
    np.testing.assert_allclose(d.t_s, [0.3, 1.2, 2.0])
    np.testing.assert_allclose(d.delay_s.iloc[:2], [0.2, -0.1])
    assert np.isnan(d.delay_s.iloc[2])


def test_eb_detection_delays_skips_slow_vehicles_and_old_episodes():
    err = [0.0, -0.6, -0.6, 0.0, -0.6, 0.0]
    slow = eb_detection_delays(_series(err, [0] * 6, v_mps=0.5), 0.5, 0.8)
    assert slow.empty
    # EB on since tick 0 (0.4 s before the second crossing): kept with lead_s 0.5, dropped at 0.3
    eb = [1] * 6
    assert eb_detection_delays(_series(err, eb), 0.5, 0.8, lead_s=0.5).delay_s.tolist() == \
        pytest.approx([-0.1, -0.4])
    assert eb_detection_delays(_series(err, eb), 0.5, 0.8, lead_s=0.3).delay_s.tolist() == \
        pytest.approx([-0.1])
