"""Summaries of merged study results: means with confidence intervals and paired differences.

Runs that differ only in one setting and share their trial index see the same random numbers
(the loss streams are keyed by seed, trial and link, never by the swept setting), so the
natural comparison of two settings is *paired*: the difference within each trial, then its
mean and a t confidence interval over the trials. That is much tighter than comparing two
independent means.

All functions but ``eb_detection_delays`` take the long ``metrics.csv`` of ``cosim merge``
(columns ``run_id``, the axis columns, ``trial``, ``vehicle``, ``metric``, ``value``);
``eb_detection_delays`` takes its ``timeseries.csv``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import stats

__all__ = ["metric_table", "summarise", "paired_difference", "t_interval", "eb_detection_delays",
           "summarise_delays"]


def t_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float, int]:
    """Mean and two-sided t confidence interval of ``values``: ``(mean, low, high, n)``."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return (np.nan, np.nan, np.nan, 0)
    mean = float(x.mean())
    if n == 1:
        return (mean, np.nan, np.nan, 1)
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / np.sqrt(n))
    return (mean, mean - half, mean + half, n)


def metric_table(metrics: pd.DataFrame, metric: str, vehicle: str = "all") -> pd.DataFrame:
    """One metric as a wide table: one row per run (axis columns, trial, value)."""
    m = metrics[(metrics.metric == metric) & (metrics.vehicle.astype(str) == str(vehicle))]
    return m.drop(columns=["metric", "vehicle"]).reset_index(drop=True)


def summarise(metrics: pd.DataFrame, by: Sequence[str], metric: str, vehicle: str = "all",
              level: float = 0.95) -> pd.DataFrame:
    """Mean, CI and count of ``metric`` for each combination of the ``by`` columns."""
    t = metric_table(metrics, metric, vehicle)
    rows = []
    for key, g in t.groupby(list(by), sort=True):
        key = key if isinstance(key, tuple) else (key,)
        mean, lo, hi, n = t_interval(g.value, level)
        rows.append((*key, mean, lo, hi, n, float((g.value > 0).mean())))
    return pd.DataFrame(rows, columns=[*by, "mean", "ci_low", "ci_high", "n",
                                       "share_positive"])


def paired_difference(metrics: pd.DataFrame, axis: str, a, b, metric: str,
                      vehicle: str = "all", by: Sequence[str] = (), level: float = 0.95,
                      zipped: Sequence[str] = ()) -> pd.DataFrame:
    """Paired difference ``metric(axis = b) - metric(axis = a)`` within each trial.

    Runs are paired on every other axis column and the trial, except the ``zipped`` columns
    (axes that vary together with ``axis`` in a ``[[zip]]`` group). Returns, for each combination
    of ``by``: the mean difference with its t confidence interval, the number of pairs, the
    means of both sides and the relative change of the means ``(mean_b - mean_a) / mean_a``.
    """
    t = metric_table(metrics, metric, vehicle)
    if axis not in t.columns:
        raise KeyError(f"no axis column {axis!r}; columns: {', '.join(t.columns)}")
    keys = [c for c in t.columns if c not in ("run_id", "value", axis, *zipped)]
    t = t.drop(columns=list(zipped))
    left = t[t[axis] == a].set_index(keys)["value"]
    right = t[t[axis] == b].set_index(keys)["value"]
    both = pd.concat({"a": left, "b": right}, axis=1, join="inner").reset_index()
    if both.empty:
        raise ValueError(f"no pairs for {axis} = {a!r} vs {b!r}")
    both["diff"] = both["b"] - both["a"]
    groups = both.groupby(list(by), sort=True) if by else [((), both)]
    rows = []
    for key, g in groups:
        key = key if isinstance(key, tuple) else (key,)
        mean, lo, hi, n = t_interval(g["diff"], level)
        ma, mb = float(g["a"].mean()), float(g["b"].mean())
        rel = (mb - ma) / ma if ma else np.nan
        rows.append((*key, mean, lo, hi, n, ma, mb, rel))
    return pd.DataFrame(rows, columns=[*by, "mean_diff", "ci_low", "ci_high", "pairs",
                                       f"mean_{axis}={a}", f"mean_{axis}={b}",
                                       "relative_change"])


def eb_detection_delays(timeseries: pd.DataFrame, eb_threshold_m: float, guard_mps: float,
                        lead_s: float = 2.0, window_s: float = 2.0) -> pd.DataFrame:
    """How long after the *true* gap crossed the EB threshold each follower entered EB.

    A true crossing is a tick where the true gap error (``gap_error_m``) plus
    ``eb_threshold_m`` falls to or below 0 after a tick above it, with the follower faster than
    ``guard_mps``: the instant a controller that knew the true gap would enter EB. Its delay is
    read from the controller's EB status (``eb``):

    * EB already on at the crossing: the start of that EB episode minus the crossing (<= 0: the
      estimate's margin anticipated it), when the episode began at most ``lead_s`` earlier;
      crossings inside an older episode are not onsets and are left out;
    * EB off: the first EB onset within ``window_s`` after the crossing (> 0), or NaN (a miss:
      no EB came within the window).

    Returns one row per crossing: ``run_id``, ``vehicle``, ``t_s``, ``delay_s``.
    """
    rows = []
    ts = timeseries[timeseries.vehicle > 0]
    for (rid, veh), g in ts.groupby(["run_id", "vehicle"], sort=True):
        g = g.sort_values("t_s")
        t = g.t_s.to_numpy(dtype=float)
        true = ((g.gap_error_m.to_numpy(dtype=float) + eb_threshold_m <= 0.0)
                & (g.v_mps.to_numpy(dtype=float) > guard_mps))
        eb = g.eb.to_numpy().astype(bool)
        onsets = np.flatnonzero(true & ~np.r_[False, true[:-1]])
        starts = np.flatnonzero(eb & ~np.r_[False, eb[:-1]])
        for i in onsets:
            if eb[i]:
                s = starts[starts <= i][-1]
                if t[i] - t[s] > lead_s + 1e-9:
                    continue
                delay = t[s] - t[i]
            else:
                later = starts[(starts > i) & (t[starts] <= t[i] + window_s + 1e-9)]
                delay = t[later[0]] - t[i] if later.size else np.nan
            rows.append((rid, int(veh), float(t[i]), float(delay)))
    return pd.DataFrame(rows, columns=["run_id", "vehicle", "t_s", "delay_s"])


def summarise_delays(crossings: pd.DataFrame, step_s: float) -> dict:
    """Counts and quantiles of :func:`eb_detection_delays`' rows: ``crossings``, ``with_eb``,
    ``missed``, ``median_s``, ``min_s``, ``max_s`` (NaN without any EB onset), ``late`` (delay
    > 0) and ``late_by_more_than_a_tick`` (delay > ``step_s``)."""
    d = crossings.delay_s.dropna()
    eps = 1e-9
    return {"crossings": len(crossings), "with_eb": len(d),
            "missed": int(crossings.delay_s.isna().sum()),
            "median_s": float(d.median()) if len(d) else np.nan,
            "min_s": float(d.min()) if len(d) else np.nan,
            "max_s": float(d.max()) if len(d) else np.nan,
            "late": int((d > eps).sum()), "late_by_more_than_a_tick": int((d > step_s + eps).sum())}
