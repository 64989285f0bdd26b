"""Paired differences and confidence intervals over merged study metrics."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from cosim.analysis import paired_difference, summarise, t_interval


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
