"""The metric registry: one declaration per metric, documented, extensible."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import cosim
from cosim.metrics import METRIC_GROUPS, METRICS, Metric, compute_metrics, selected
from cosim.parts.recorder import RunTrace, packet_array

DOCS = Path(__file__).resolve().parent.parent / "docs" / "model.md"


@pytest.mark.parametrize("safety", [False, True])
def test_rows_follow_the_registry(paper_linear_run, safety):
    r = paper_linear_run
    sc = r.scenario.with_overrides({"output.safety_metrics": safety})
    m = compute_metrics(r.trace, sc)
    n = sc.platoon.n_vehicles
    groups = ("core", "safety") if safety else ("core",)
    chosen = [v for v in METRICS.values() if v.group in groups]
    assert [v.name for v in selected(sc)] == [v.name for v in chosen]
    per_vehicle = [v.name for v in chosen if v.vehicle is not None]
    platoon = [v.name for v in chosen if v.platoon is not None]
    assert m.metric.tolist() == per_vehicle * n + platoon
    assert m.vehicle.tolist() == [str(i) for i in range(n) for _ in per_vehicle] + \
        ["all"] * len(platoon)


def test_the_safety_metrics_come_after_every_core_metric_and_change_no_core_row(
        paper_linear_run):
    groups = [m.group for m in METRICS.values()]
    assert set(groups) == set(METRIC_GROUPS)
    assert groups == sorted(groups, key=METRIC_GROUPS.index)
    assert {m.name for m in METRICS.values() if m.group == "safety"} == {
        "first_collision_s", "impact_speed_mps", "min_ttc_s", "ttc_exposure_s",
        "max_drac_mps2", "eb_safe_stop_s", "ended_at_s"}
    r = paper_linear_run
    assert r.scenario.output.safety_metrics  # the default
    core_only = compute_metrics(r.trace,
                                r.scenario.with_overrides({"output.safety_metrics": False}))
    full = r.metrics
    core = full[full.metric.isin([m.name for m in METRICS.values() if m.group == "core"])]
    assert core.reset_index(drop=True).equals(core_only)
    assert len(full) > len(core_only)
    assert full.set_index(["vehicle", "metric"]).value["all", "ended_at_s"] == 60.0


def test_a_metric_group_must_be_known():
    with pytest.raises(ValueError, match="group"):
        Metric("x", "", "x", None, lambda d: 0.0, "extra")


def test_every_metric_is_documented():
    text = DOCS.read_text()
    documented = set(re.findall(r"`([a-z0-9_/]+)`", text))
    expanded = set()
    for name in documented:  # `min/max_speed_mps` documents two names
        head, _, tail = name.partition("/")
        if tail:
            rest = tail.split("_", 1)[1] if "_" in tail else ""
            expanded |= {f"{head}_{rest}", f"{tail}"}
        expanded.add(name)
    missing = [k for k in METRICS if k not in expanded]
    assert not missing, f"metrics missing from docs/model.md: {missing}"


def test_a_new_metric_is_one_entry(paper_linear_run):
    """A toy metric: one Metric value added to the registry mapping, nothing else."""
    toy = Metric("mean_speed_mps", "m/s", "mean speed",
                 lambda d, i: d.trace.v_mps[:, i].mean(), lambda d: d.trace.v_mps.mean())
    r = paper_linear_run
    m = compute_metrics(r.trace, r.scenario, {**METRICS, toy.name: toy})
    rows = m[m.metric == "mean_speed_mps"].set_index("vehicle").value
    assert np.isclose(rows["3"], r.trace.v_mps[:, 3].mean())
    assert np.isclose(rows["all"], r.trace.v_mps.mean())
    assert m[m.metric != "mean_speed_mps"].reset_index(drop=True).equals(r.metrics)


# -- the collision and surrogate safety metrics on a hand-made trace --------------------------

TS = 0.1
LEN = 5.0


def _tiny_trace(first_collision_s: float) -> RunTrace:
    """Three vehicles, four ticks. Gaps and closing speeds (follower minus predecessor):
    vehicle 1: (10, 5), (6, 4), (3, 3), (2, -1); vehicle 2: (20, -5), (1, 1), (0.5, 1),
    (0.2, 2), with vehicle 2's first collision at ``first_collision_s``."""
    v = np.array([[10.0, 15.0, 10.0], [10.0, 14.0, 15.0], [10.0, 13.0, 14.0],
                  [10.0, 9.0, 11.0]])
    gaps = np.array([[10.0, 20.0], [6.0, 1.0], [3.0, 0.5], [2.0, 0.2]])
    x = np.zeros((4, 3))
    x[:, 0] = [100.0, 101.0, 102.0, 103.0]
    x[:, 1] = x[:, 0] - LEN - gaps[:, 0]
    x[:, 2] = x[:, 1] - LEN - gaps[:, 1]
    k, n = x.shape
    z, zb = np.zeros((k, n)), np.zeros((k, n), bool)
    eb = zb.copy()
    eb[[1, 3], 2] = True
    nan = np.full(n, np.nan)
    return RunTrace(
        t_s=np.arange(k) * TS, x_m=x, v_mps=v, a_mps2=z, u_mps2=z, eb=eb,
        solved=~zb, nodes=z, qp_solves=z, node_limit=zb, events_active=zb, solve_time_s=z,
        links=[], source=np.zeros((k, 0), np.int8), aoi_s=np.zeros((k, 0)),
        packets=packet_array([]), stale=np.zeros(n, np.int64),
        min_gap_m=np.array([np.inf, 2.0, 0.0]), collisions=np.array([0, 0, 1]),
        collision_time_s=np.zeros(n), first_collision_s=np.array([np.nan, np.nan,
                                                                  first_collision_s]),
        impact_speed_mps=np.array([np.nan, np.nan, 3.0]), rest_since_s=nan,
        ended_at_s=0.4, end_cause="duration", gp_fits=0, gp_failures=0, wall_time_s=0.0,
        events=0)


def _tiny(first_collision_s: float, **overrides) -> dict:
    sc = cosim.Scenario().with_overrides({"platoon.n_vehicles": 3, "platoon.length_m": LEN,
                                          "timing.control_period_s": TS,
                                          "output.safety_metrics": True, **overrides})
    m = compute_metrics(_tiny_trace(first_collision_s), sc)
    return m.set_index(["vehicle", "metric"]).value.to_dict()


def test_ttc_drac_and_exposure_by_hand():
    m = _tiny(0.25)
    # vehicle 1: TTC 2, 1.5, 1, inf; DRAC 25/20, 16/12, 9/6, 0
    assert m["1", "min_ttc_s"] == pytest.approx(1.0)
    assert m["1", "ttc_exposure_s"] == pytest.approx(2 * TS)  # TTC <= 1.5 s at two ticks
    assert m["1", "max_drac_mps2"] == pytest.approx(1.5)
    # vehicle 2, ticks before its collision at 0.25 s: TTC inf, 1, 0.5; DRAC 0, 0.5, 1
    assert m["2", "min_ttc_s"] == pytest.approx(0.5)
    assert m["2", "ttc_exposure_s"] == pytest.approx(2 * TS)
    assert m["2", "max_drac_mps2"] == pytest.approx(1.0)
    assert m["all", "min_ttc_s"] == pytest.approx(0.5)
    assert m["all", "ttc_exposure_s"] == pytest.approx(4 * TS)
    assert m["all", "max_drac_mps2"] == pytest.approx(1.5)
    assert all(np.isnan(m["0", k]) for k in ("min_ttc_s", "ttc_exposure_s", "max_drac_mps2",
                                             "first_collision_s", "impact_speed_mps"))
    assert m["2", "first_collision_s"] == 0.25 and m["all", "first_collision_s"] == 0.25
    assert np.isnan(m["1", "first_collision_s"]) and np.isnan(m["1", "impact_speed_mps"])
    assert m["2", "impact_speed_mps"] == 3.0 and m["all", "impact_speed_mps"] == 3.0
    assert m["all", "ended_at_s"] == 0.4


def test_safety_measures_use_only_the_ticks_before_the_first_collision():
    """Without vehicle 2's collision its last tick (gap 0.2 m closing at 2 m/s) counts too."""
    m = _tiny(np.nan)
    assert m["2", "min_ttc_s"] == pytest.approx(0.1)
    assert m["2", "max_drac_mps2"] == pytest.approx(10.0)
    assert m["2", "ttc_exposure_s"] == pytest.approx(3 * TS)
    assert np.isnan(m["2", "first_collision_s"]) and np.isnan(m["all", "first_collision_s"])
    tighter = _tiny(0.25, **{"collision.ttc_threshold_s": 0.75})
    assert tighter["2", "ttc_exposure_s"] == pytest.approx(TS)  # only TTC 0.5 <= 0.75
    assert tighter["1", "ttc_exposure_s"] == 0.0


@pytest.mark.parametrize("after, duration_s, onsets", [(True, 0.2, 2), (False, 0.1, 1)])
def test_eb_after_the_first_collision_is_counted_only_when_so_configured(after, duration_s,
                                                                         onsets):
    """Vehicle 2 is in EB at ticks 1 and 3 and collides at 0.25 s."""
    m = _tiny(0.25, **{"collision.eb_after_collision": after})
    assert m["2", "eb_duration_s"] == pytest.approx(duration_s)
    assert m["2", "eb_onsets"] == onsets
    assert m["all", "eb_duration_s"] == pytest.approx(duration_s)
    assert m["all", "eb_onsets"] == onsets
