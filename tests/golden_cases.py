"""The golden cases: reference runs stored as small tables and compared with tolerances.

A golden case is a short run of a scenario (a preset file plus overrides, 30 s, trial 3) whose
per-vehicle metrics and thinned time series (every second) are stored under ``tests/golden/``.
Across CPUs and library builds the last bits of floating-point results differ (AVX-512 and AVX2
builds of numpy and PIQP give different roundings with the very same versions), so the stored
numbers are compared with tolerances, never by hashes:

* **exact** columns (event counts, modes, packet and belief counts, EB time, which is a number of
  EB ticks) must be equal: the cases are chosen so that no vehicle grazes a threshold;
* every other column has an absolute tolerance per case, derived by
  ``tests/golden/variants.py`` from the largest deviation seen when the case runs under numerical
  variations that should not change the outcome: numpy without its AVX-512 paths and OpenBLAS on
  its Haswell kernels, PIQP's AVX2 build instead of its AVX-512 one, both together, and the other
  QP solver at the branch-and-bound's nodes (DAQP instead of PIQP or back: node solutions that
  agree to ~1e-9). The tolerance is :data:`TOLERANCE_FACTOR` times that deviation, and at least
  :data:`ABS_FLOOR`.

This module is shared by the test (``tests/test_golden.py``), the recorder
(``python tests/test_golden.py --record``) and the derivation script.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

import cosim

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = Path(__file__).resolve().parent / "golden"
PRESETS = ROOT / "studies" / "presets"
TOLERANCES = GOLDEN / "tolerances.json"
STATISTICAL = GOLDEN / "statistical.json"

DURATION_S = 30.0
TRIAL = 3
THIN_S = 1.0
"""The stored time series keeps one row per vehicle every ``THIN_S`` seconds."""

TOLERANCE_FACTOR = 10.0
"""A column's tolerance is this many times the largest deviation its variations showed."""
ABS_FLOOR = 1e-6
"""...and never below this (in the column's own unit: m, m/s, m/s^2, s, or a ratio)."""

EXACT_METRICS = frozenset({
    "eb_duration_s", "eb_onsets", "eb_safe_stop_s", "collisions", "collision_time_s",
    "first_collision_s", "packets_expected", "packets_lost", "delivery_ratio", "stale_packets",
    "aoi_mean_s", "aoi_p95_s", "aoi_max_s", "beliefs_plan", "beliefs_gp", "beliefs_hold",
    "unsolved_ticks", "node_limit_ticks", "gp_fits", "gp_fit_failures", "ended_at_s",
})
"""Metrics that are counts, modes or multiples of a clock tick: compared exactly."""

IGNORED_METRICS = frozenset({"mean_nodes", "max_nodes"})
"""Metrics of the solver's path, not of the run: how many branch-and-bound nodes a tick needed
depends on the node solver's last bits at ties (the solver tests check the optimum itself)."""

SERIES_COLUMNS = ("gap_m", "v_mps", "a_mps2", "u_mps2", "eb")
"""The columns of the thinned time series (besides ``t_s`` and ``vehicle``)."""
EXACT_SERIES = frozenset({"eb"})


@dataclass(frozen=True)
class Case:
    """One golden case: a preset (``None``: the current defaults) and dotted overrides."""

    preset: str | None
    overrides: dict = field(default_factory=dict)
    doc: str = ""

    def scenario(self, **more) -> cosim.Scenario:
        sc = (cosim.Scenario.from_toml(PRESETS / f"{self.preset}.toml") if self.preset
              else cosim.Scenario())
        return sc.with_overrides({"duration_s": DURATION_S, "trial": TRIAL, **self.overrides,
                                  **more})


CASES: dict[str, Case] = {
    "defaults_per0_r1": Case(None, {}, "the README's run: ideal communication, 1-look-ahead"),
    "defaults_per05_r1": Case(None, {"channel.per": 0.5}, "lossy, 1-look-ahead (predict mode)"),
    "defaults_per05_r9": Case(None, {"channel.per": 0.5, "topology.r": 9,
                                     "output.predictions": True},
                              "lossy, 9-look-ahead, GP forecasts recorded"),
    "defaults_ge_r3_latency": Case(None, {"channel.model": "gilbert_elliott",
                                          "channel.p_gb": 0.1, "channel.p_bg": 0.4,
                                          "topology.r": 3, "channel.latency_model": "uniform",
                                          "channel.latency_min_s": 0.0,
                                          "channel.latency_max_s": 0.05},
                                   "bursty loss with uniform latency"),
    "linear_ipg_r2": Case(None, {"controller.name": "linear", "channel.model": "ipg_markov",
                                 "topology.r": 2, "controller.linear.use_beliefs": True},
                          "the linear baseline on the C-V2X IPG chain"),
    "first_reading_per05_r9": Case("first_reading", {"channel.per": 0.5, "topology.r": 9},
                                   "the first reading's preset"),
    "linear_reading_per05_r1": Case("linear_reading", {"channel.per": 0.5},
                                    "the linear reading's preset"),
    "before_estimation_per05_r5": Case("before_estimation", {"channel.per": 0.5,
                                                             "topology.r": 5},
                                       "the perfect sensor taken as the truth (the preset)"),
    "defaults_noise05_per05_r1": Case(None, {"channel.per": 0.5,
                                             "sensor.gap_noise_std_m": 0.5},
                                      "a noisy radar: the filter at work"),
}
"""The golden cases (30 s, trial 3): the current defaults, each preset, the linear baseline."""

STATISTICAL_CASE = Case(None, {"channel.per": 0.5, "duration_s": 60.0})
"""The statistical golden: this scenario over :data:`STATISTICAL_TRIALS` trials."""
STATISTICAL_TRIALS = range(10)


# -- the tables ------------------------------------------------------------------------------

def metrics_table(result) -> pd.DataFrame:
    """The run's metrics, long format (vehicle, metric, value), solver-path metrics left out."""
    m = result.metrics
    m = m[~m.metric.isin(IGNORED_METRICS)]
    return m[["vehicle", "metric", "value"]].astype({"vehicle": str}).reset_index(drop=True)


def series_table(result) -> pd.DataFrame:
    """The run's time series every :data:`THIN_S` seconds."""
    ts = result.timeseries
    step = round(THIN_S / result.scenario.timing.control_period_s)
    ticks = np.rint(ts.t_s.to_numpy() / result.scenario.timing.control_period_s).astype(int)
    keep = ts[ticks % step == 0]
    return keep[["t_s", "vehicle", *SERIES_COLUMNS]].reset_index(drop=True)


def case_tables(name: str, **more) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Run case ``name`` and return its (metrics, series) tables."""
    result = cosim.run(CASES[name].scenario(**more))
    return metrics_table(result), series_table(result)


def write_case(folder: Path, name: str, tables: tuple[pd.DataFrame, pd.DataFrame]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    metrics, series = tables
    metrics.to_csv(folder / f"{name}.metrics.csv", index=False, float_format="%.17g")
    series.to_csv(folder / f"{name}.series.csv", index=False, float_format="%.17g")


def read_case(folder: Path, name: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    metrics = pd.read_csv(folder / f"{name}.metrics.csv", dtype={"vehicle": str})
    series = pd.read_csv(folder / f"{name}.series.csv")
    return metrics, series


# -- deviations and comparison ---------------------------------------------------------------

def _abs_dev(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| with equal NaNs (and equal infinities) as 0 and one NaN as +inf."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    with np.errstate(invalid="ignore"):
        d = np.abs(a - b)
    return np.where(same, 0.0, np.where(np.isnan(d), np.inf, d))


def deviations(got: tuple[pd.DataFrame, pd.DataFrame],
               want: tuple[pd.DataFrame, pd.DataFrame]) -> dict[str, float]:
    """The largest absolute deviation per metric (``metric:NAME``) and per series column
    (``series:COLUMN``) between two tables of the same case."""
    (gm, gs), (wm, ws) = got, want
    merged = wm.merge(gm, on=["vehicle", "metric"], how="outer", suffixes=("_want", "_got"))
    out = {}
    for name, grp in merged.groupby("metric", sort=True):
        out[f"metric:{name}"] = float(_abs_dev(grp.value_got, grp.value_want).max())
    if len(gs) != len(ws) or not np.array_equal(gs[["t_s", "vehicle"]].to_numpy(),
                                                ws[["t_s", "vehicle"]].to_numpy()):
        return {**out, **{f"series:{c}": math.inf for c in SERIES_COLUMNS}}
    for c in SERIES_COLUMNS:
        out[f"series:{c}"] = float(_abs_dev(gs[c], ws[c]).max())
    return out


def is_exact(column: str) -> bool:
    kind, name = column.split(":", 1)
    return name in (EXACT_METRICS if kind == "metric" else EXACT_SERIES)


def tolerance(column: str, largest_deviation: float) -> float:
    """The tolerance of a column whose variations deviated by at most ``largest_deviation``."""
    if is_exact(column):
        return 0.0
    return max(TOLERANCE_FACTOR * largest_deviation, ABS_FLOOR)


def violations(dev: dict[str, float], tol: dict[str, float]) -> list[str]:
    """The columns whose deviation exceeds their tolerance, as readable lines."""
    bad = []
    for column, d in sorted(dev.items()):
        t = tol.get(column, 0.0 if is_exact(column) else ABS_FLOOR)
        if not d <= t:
            bad.append(f"{column}: deviation {d:.3g} > tolerance {t:.3g}")
    return bad


def read_tolerances() -> dict:
    return json.loads(TOLERANCES.read_text())
