"""Figures and summary tables of every study, from their merged outputs.

Usage (after the sweeps; each study's README gives its sweep command)::

    python studies/report.py [--out-root out] [--docs docs]

Reads ``<out-root>/<study>/`` (``metrics.csv``, and for the figure studies ``timeseries.csv`` /
``predictions.csv`` written by ``cosim merge --timeseries`` / ``--table predictions``), writes
PNG figures to ``<docs>/figures/`` and ``<docs>/results/summary.md`` with every table (means with
95 % t intervals over trials, paired differences within trials). Studies whose outputs are
missing are skipped and listed; with ``--keep-missing`` their sections (and numbers) are kept
from the existing ``summary.md`` / ``numbers.json`` instead, so that rerunning a few studies
does not need the outputs of all the others.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from cosim import plot
from cosim.analysis import (
    eb_detection_delays,
    paired_difference,
    summarise,
    summarise_delays,
    t_interval,
)


def _eb_test() -> tuple[float, float]:
    """The default scenario's EB threshold d_under [m] and moving guard [m/s]."""
    from cosim.config import Scenario
    from cosim.control.smpc import mld_params
    p = mld_params(Scenario())
    return p.eb_threshold_m, p.moving_speed_mps


def _read(folder: Path, name: str) -> pd.DataFrame | None:
    path = folder / name
    return pd.read_csv(path) if path.exists() else None


def _fmt(x: float, digits: int = 2) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{digits}f}"


def _ci(row, digits: int = 2) -> str:
    return f"{_fmt(row['mean'], digits)} [{_fmt(row['ci_low'], digits)}, " \
           f"{_fmt(row['ci_high'], digits)}]"


def _diff(row, digits: int = 2) -> str:
    return f"{_fmt(row['mean_diff'], digits)} [{_fmt(row['ci_low'], digits)}, " \
           f"{_fmt(row['ci_high'], digits)}]"


def _cell(v) -> str:
    if isinstance(v, float) and np.isfinite(v) and v.is_integer():
        return str(int(v))
    return "-" if isinstance(v, float) and not np.isfinite(v) else str(v)


def _table(df: pd.DataFrame) -> list[str]:
    cols = list(df.columns)
    out = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    for row in df.itertuples(index=False):
        out.append("| " + " | ".join(_cell(v) for v in row) + " |")
    return out + [""]


def _run_ts(ts: pd.DataFrame, runs: pd.DataFrame, **sel) -> pd.DataFrame:
    r = runs
    for k, v in sel.items():
        r = r[r[k] == v]
    rid = r.run_id.iloc[0]
    return ts[ts.run_id == rid].drop(columns=[c for c in ts.columns if c not in
                                               ("t_s", "vehicle", "x_m", "v_mps", "a_mps2",
                                                "u_mps2", "gap_m", "gap_error_m", "eb")])


def per_vehicle_means(m: pd.DataFrame, metric: str, by: list[str]) -> pd.DataFrame:
    d = m[(m.metric == metric) & (m.vehicle.astype(str) != "all")].copy()
    d["vehicle"] = d.vehicle.astype(int)
    out = d.pivot_table(index=by, columns="vehicle", values="value", aggfunc="mean")
    out.columns = [f"vehicle {c}" for c in out.columns]
    return out


def outcome_table(m: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    """EB (mean, CI), share of runs with a collision, mean min gap, RMS gap error."""
    eb = summarise(m, by, "eb_duration_s")
    col = summarise(m, by, "collisions")
    gap = summarise(m, by, "min_gap_m")
    rms = summarise(m, by, "rms_gap_error_m")
    out = eb[by].copy()
    out["EB total [s] (95% CI)"] = [_ci(r, 1) for _, r in eb.iterrows()]
    out["runs with a collision"] = [f"{s:.0%}" for s in col.share_positive]
    out["min gap [m] (mean)"] = [_fmt(v) for v in gap["mean"]]
    out["RMS gap error [m]"] = [_fmt(v) for v in rms["mean"]]
    if (m.metric == "eb_safe_stop_s").any():  # the part of EB the safe-stopping check entered
        chk = summarise(m, by, "eb_safe_stop_s")
        out["EB by the check [s]"] = [_fmt(v, 1) for v in chk["mean"]]
    out["runs"] = eb["n"].astype(int)
    return out


ABLATION_FACTORS = {
    "sensor.model": ("sensor", {"none": "off", "range": "on"}),
    "gp.mean": ("GP mean", {"centred": "centred", "linear": "linear"}),
    "controller.smpc.terminal_safety": ("terminal", {False: "off", True: "on"}),
    "controller.smpc.hop_decay": ("hop decay", {1.0: "1", 0.5: "0.5"}),
    "controller.smpc.gap_constraint": ("gap", {"nominal": "nominal", "chance": "chance"}),
    "leader.input_min_mps2": ("leader u_min", {0.0: "-4", -3.8: "-3.8"}),
}
"""The ablation's factors: column -> (label, level -> text); the first level is the low one."""


def _metric_wide(m: pd.DataFrame, metrics: list[str]) -> pd.DataFrame:
    """One row per run: its axis columns and the platoon values of ``metrics``."""
    d = m[(m.vehicle.astype(str) == "all") & m.metric.isin(metrics)]
    keys = [c for c in d.columns if c not in ("vehicle", "metric", "value")]
    return d.pivot_table(index=keys, columns="metric", values="value").reset_index()


def ablation_section(m: pd.DataFrame, numbers: dict) -> list[str]:
    """The safety ablation: every formulation's outcome, and each factor's main effect."""
    factors = list(ABLATION_FACTORS)
    w = _metric_wide(m, ["eb_duration_s", "collisions", "min_gap_m", "impact_speed_mps",
                         "min_ttc_s", "max_drac_mps2"])
    corr = "prediction.clip_speed_at_zero"
    w["formulation"] = w[factors + [corr]].astype(str).agg("|".join, axis=1)
    lines = ["## Safety ablation (`studies/safety_ablation`)", "",
             "Each formulation on PER {0, 0.2, 0.5, 0.6} x r {1, 2, 9} x 3 trials (36 runs), "
             "collisions physical (the pair stops in contact), EB counted before a vehicle's "
             "first collision. Row `legacy` is the first reading (no correction).", ""]
    rows = []
    for _, g in w.groupby("formulation", sort=False):
        first = g.iloc[0]
        row = {ABLATION_FACTORS[f][0]: ABLATION_FACTORS[f][1].get(first[f], first[f])
               for f in factors}
        row["corrections"] = "on" if first[corr] else "legacy"
        row["EB [s]"] = round(float(g.eb_duration_s.mean()), 2)
        for per in sorted(g["channel.per"].unique()):
            row[f"EB PER {per:g}"] = round(float(g[g["channel.per"] == per].eb_duration_s
                                                 .mean()), 2)
        row["runs with a collision"] = int((g.collisions > 0).sum())
        row["collisions"] = int(g.collisions.sum())
        row["min gap [m]"] = round(float(g.min_gap_m.min()), 2)
        imp = g.impact_speed_mps[np.isfinite(g.impact_speed_mps)]
        row["max impact [m/s]"] = round(float(imp.max()), 2) if len(imp) else "-"
        row["min TTC [s]"] = round(float(g.min_ttc_s.min()), 2)
        row["max DRAC [m/s2]"] = round(float(g.max_drac_mps2.max()), 2)
        rows.append(row)
    table = pd.DataFrame(rows)
    lines += _table(table)
    # main effects over the fraction (corrections on), paired within (PER, r, trial)
    f = w[w[corr] == True].copy()  # noqa: E712
    cell = ["channel.per", "topology.r", "trial"]
    eff_rows = []
    for fac in factors:
        lo, hi = list(ABLATION_FACTORS[fac][1])
        for metric in ("eb_duration_s", "collisions", "min_gap_m"):
            g = f.groupby(cell + [fac])[metric].mean().unstack(fac)
            diff = (g[hi] - g[lo]).to_numpy()
            mean, low, high, n = t_interval(diff)
            eff_rows.append({"factor": ABLATION_FACTORS[fac][0],
                             "high - low": f"{ABLATION_FACTORS[fac][1][hi]} - "
                                           f"{ABLATION_FACTORS[fac][1][lo]}",
                             "metric": metric, "effect (95% CI)":
                             f"{_fmt(mean)} [{_fmt(low)}, {_fmt(high)}]", "pairs": n})
            numbers[f"ablation.effect.{fac}.{metric}"] = float(mean)
    lines += ["Main effects over the 2^(6-2) fraction (each factor's high minus low level, "
              "averaged over the other factors' levels, paired within PER x r x trial; "
              "resolution IV: main effects are clear of two-factor interactions):", ""]
    lines += _table(pd.DataFrame(eff_rows))
    for _, r in table.iterrows():
        key = "|".join(str(r[ABLATION_FACTORS[k][0]]) for k in factors)
        numbers[f"ablation.{r['corrections']}.{key}.collisions"] = float(r["collisions"])
        numbers[f"ablation.{r['corrections']}.{key}.eb"] = float(r["EB [s]"])
    return lines


CANDIDATES = (
    ("centred (default)", "paper_fig7_eb", "driving_cycles"),
    ("linear", "paper_fig7_eb_linear", "driving_cycles_linear"),
)
"""design decision 9's candidates: label, Fig. 7 grid study, driving-cycles study (folders)."""


def _platoon(m: pd.DataFrame, metric: str) -> pd.DataFrame:
    return m[(m.metric == metric) & (m.vehicle.astype(str) == "all")]


def candidates_section(root: Path, numbers: dict) -> list[str]:
    """Design decision 9's rule for defaults applied to the two candidates: (1) collisions on
    the whole Fig. 7 grid and the driving cycles, (2) the paper's four claims."""
    rows, claims, cyc = [], [], []
    found = 0
    for label, grid, cycles in CANDIDATES:
        m = _read(root / grid, "metrics.csv")
        mc = _read(root / cycles, "metrics.csv")
        if m is None:
            continue
        found += 1
        key = label.split()[0]
        col = _platoon(m, "collisions")
        gap = _platoon(m, "min_gap_m").value
        ttc = _platoon(m, "min_ttc_s").value
        row = {"candidate": label, "grid runs": m.run_id.nunique(),
               "grid runs with a collision": int((col.value > 0).sum()),
               "smallest gap [m]": _fmt(gap.min()), "smallest TTC [s]": _fmt(ttc.min())}
        if mc is not None:
            cc = _platoon(mc, "collisions")
            row.update({"cycle runs": mc.run_id.nunique(),
                        "cycle runs with a collision": int((cc.value > 0).sum()),
                        "cycles: smallest gap [m]": _fmt(_platoon(mc, "min_gap_m").value.min())})
            if "leader.trace_csv" in mc:
                mc = mc.assign(**{"leader.trace_csv": mc["leader.trace_csv"].map(
                    lambda v: Path(str(v)).name)})
            eb = summarise(mc, ["leader.trace_csv", "topology.r"], "eb_duration_s")
            for _, r in eb.iterrows():
                cyc.append({"candidate": label, "cycle": r["leader.trace_csv"],
                            "r": int(r["topology.r"]), "runs": int(r.n),
                            "EB total [s] (95% CI)": _ci(r, 1)})
        else:
            row.update({"cycle runs": 0, "cycle runs with a collision": "-",
                        "cycles: smallest gap [m]": "-"})
        rows.append(row)
        numbers[f"rule.{key}.grid_runs"] = int(row["grid runs"])
        numbers[f"rule.{key}.grid_collision_runs"] = int(row["grid runs with a collision"])
        if mc is not None:
            numbers[f"rule.{key}.cycle_runs"] = int(row["cycle runs"])
            numbers[f"rule.{key}.cycle_collision_runs"] = int(row["cycle runs with a collision"])
        # the paper's claims
        eb0 = summarise(m[m["channel.per"] == 0.0], ["topology.r"], "eb_duration_s")
        d = paired_difference(m, "topology.r", 1, 9, "eb_duration_s", by=["channel.per"])
        d = d.set_index("channel.per")
        c = {"candidate": label,
             "(1) ideal: largest mean EB over r at PER 0 [s]": _fmt(eb0["mean"].max(), 2)}
        for per, name in ((0.5, "(2) PER 0.5"), (0.6, "(3) PER 0.6 (paper ~ -30 %)"),
                          (0.1, "(4) PER 0.1"), (0.2, "(4) PER 0.2")):
            if per in d.index:
                r = d.loc[per]
                rel = f" ({r.relative_change:+.0%})" if np.isfinite(r.relative_change) else ""
                c[f"{name}: EB r1, r9; r9 - r1 [s]"] = (
                    f"{r['mean_topology.r=1']:.2f}, {r['mean_topology.r=9']:.2f}; "
                    + _diff(r, 2) + rel)
                numbers[f"rule.{key}.per{per:g}.diff"] = float(r.mean_diff)
                numbers[f"rule.{key}.per{per:g}.rel"] = float(r.relative_change)
        numbers[f"rule.{key}.per0.max_mean_eb"] = float(eb0["mean"].max())
        claims.append(c)
    if not found:
        return []
    out = ["## Design decision 9's rule for defaults: the two candidates", "",
           "Centred = the defaults (GP mean zero on centred data, nominal gap rows); linear = "
           "the linear reading (`gp.mean = \"linear\"`, `controller.smpc.gap_constraint = "
           "\"chance\"`, everything else as by default: `studies/*/linear.toml`). Same seeds "
           "and trials, so the loss draws are shared.", "",
           "Criterion (1), no collision on the whole grid and the driving cycles:", ""]
    out += _table(pd.DataFrame(rows))
    out += ["Criterion (2), the paper's claims (paired 9- minus 1-look-ahead, 95 % CI, "
            "relative change of the means):", ""]
    out += _table(pd.DataFrame(claims))
    if cyc:
        out += ["Driving cycles (PER 0.5) per candidate:", ""] + _table(pd.DataFrame(cyc))
    return out


# the heading that opens a study's section in summary.md ("## Study `name`" if not listed)
SECTION_HEADINGS = {
    "paper_fig4_ideal": "## Paper Fig. 4:",
    "paper_fig5_per05": "## Paper Figs. 5-6:",
    "paper_fig7_eb": "## Paper Fig. 7:",
    "paper_fig3_prediction": "## Paper Fig. 3:",
    "safety_ablation": "## Safety ablation",
    "candidates": "## Design decision 9's rule",
    "estimation_perfect": "## The estimator with a perfect sensor",
    "detection_delay": "## Detection delay",
}


def _heading(study: str) -> str:
    return SECTION_HEADINGS.get(study, f"## Study `{study}`")


def _sections(lines: list[str]) -> list[tuple[str, list[str]]]:
    """Markdown lines split at the ``## `` headings: (heading, lines); the preamble's
    heading is ''."""
    out: list[tuple[str, list[str]]] = [("", [])]
    for line in lines:
        if line.startswith("## "):
            out.append((line, []))
        out[-1][1].append(line)
    return out


def keep_missing(new: list[str], old: list[str], missing: list[str],
                 order: list[str] | None = None) -> tuple[list[str], list[str]]:
    """The new summary with the old summary's sections of the missing studies put back, and
    the studies still missing. The sections follow ``order`` (study names, the report's own
    order); without it a kept section goes after the one it followed in the old summary."""
    new_s = _sections(new)
    have = {h for h, _ in new_s}
    kept_studies, still = [], []
    old_s = [(h, ls) for h, ls in _sections(old) if h and h != "## Not available"]
    wanted = {}
    for study in missing:
        hit = [h for h, _ in old_s if h.startswith(_heading(study)) and h not in have]
        if hit:
            wanted[hit[0]] = study
            kept_studies.append(study)
        else:
            still.append(study)
    merged = list(new_s)
    prev = ""
    for h, ls in old_s:
        if h in wanted:
            at = next((i + 1 for i, (hh, _) in enumerate(merged) if hh == prev), len(merged))
            merged.insert(at, (h, ls))
        prev = h
    if order:
        def rank(section):
            h = section[0]
            return next((i for i, st in enumerate(order) if h.startswith(_heading(st))),
                        len(order))
        merged = merged[:1] + sorted(merged[1:], key=rank)
    out = [line for _, ls in merged for line in ls]
    if kept_studies:
        note = ("Sections kept from the previous summary (their outputs were not under the "
                "report's --out-root this time): " + ", ".join(kept_studies) + ".")
        out[4:4] = [note, ""]
    return out, still


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out-root", default="out")
    p.add_argument("--docs", default="docs")
    p.add_argument("--keep-missing", action="store_true",
                   help="keep the existing summary's sections (and numbers) of studies whose "
                        "outputs are missing")
    args = p.parse_args(argv)
    root, docs = Path(args.out_root), Path(args.docs)
    figs = docs / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    (docs / "results").mkdir(parents=True, exist_ok=True)
    lines = ["# Study results (generated by `python studies/report.py`)", "",
             "Means over trials with 95 % t intervals; paired differences are taken within "
             "trials (same seed and trial: the same loss draws on the links both settings "
             "share). EB = emergency-braking duration summed over the followers.", ""]
    numbers: dict[str, float] = {}
    missing = []

    # -- Fig. 4 ---------------------------------------------------------------------------
    f = root / "paper_fig4_ideal"
    ts, m = _read(f, "timeseries.csv"), _read(f, "metrics.csv")
    if ts is not None and m is not None:
        first = sorted(m.run_id.unique())[0]  # one deterministic run (PER 0)
        m, ts = m[m.run_id == first], ts[ts.run_id == first]
        plot.save(plot.platoon_figure(ts, "Ideal communication, 1-look-ahead (paper Fig. 4)"),
                  figs / "fig4_ideal.png")
        pv = m[m.vehicle.astype(str) != "all"].pivot_table(index="vehicle", columns="metric",
                                                           values="value")
        keep = ["eb_duration_s", "min_gap_m", "collisions", "median_time_gap_s",
                "rms_gap_error_m", "max_abs_jerk_mps3"]
        lines += ["## Paper Fig. 4: ideal communication, 1-look-ahead", "",
                  "![fig4](../figures/fig4_ideal.png)", ""]
        lines += _table(pv[keep].round(3).reset_index())
        tot = m[m.vehicle.astype(str) == "all"].set_index("metric").value
        for k in ("eb_duration_s", "collisions", "min_gap_m", "median_time_gap_s",
                  "rms_time_gap_error_s"):
            numbers[f"fig4.{k}"] = float(tot[k])
    else:
        missing.append("paper_fig4_ideal")

    # -- Figs. 5-6 --------------------------------------------------------------------------
    f = root / "paper_fig5_per05"
    ts, m, runs = _read(f, "timeseries.csv"), _read(f, "metrics.csv"), _read(f, "runs.csv")
    if m is not None:
        if ts is not None and runs is not None:
            one = _run_ts(ts, runs, **{"topology.r": 1, "trial": 0})
            nine = _run_ts(ts, runs, **{"topology.r": 9, "trial": 0})
            plot.save(plot.platoon_figure(one, "PER 0.5, 1-look-ahead (trial 0)"),
                      figs / "fig5a_per05_r1.png")
            plot.save(plot.platoon_figure(nine, "PER 0.5, 9-look-ahead (trial 0)"),
                      figs / "fig5b_per05_r9.png")
            plot.save(plot.eb_zoom_figure({"1-look-ahead": one, "9-look-ahead": nine}),
                      figs / "fig6_eb_zoom.png")
        lines += ["## Paper Figs. 5-6: PER 0.5, 1- vs 9-look-ahead", "",
                  "![fig5a](../figures/fig5a_per05_r1.png)",
                  "![fig5b](../figures/fig5b_per05_r9.png)",
                  "![fig6](../figures/fig6_eb_zoom.png)", ""]
        lines += _table(outcome_table(m, ["topology.r"]))
        ev = per_vehicle_means(m, "eb_duration_s", ["topology.r"]).round(2)
        lines += ["Mean EB duration per vehicle [s]:", ""] + _table(ev.reset_index())
        d = paired_difference(m, "topology.r", 1, 9, "eb_duration_s")
        d9 = paired_difference(m, "topology.r", 1, 9, "eb_duration_s", vehicle="9")
        last = m[(m.metric == "eb_duration_s") & (m.vehicle.astype(str) == "9")]
        zero9 = last[last["topology.r"] == 9].value.eq(0).mean()
        zero1 = last[last["topology.r"] == 1].value.eq(0).mean()
        if ts is not None:
            win = ts[(ts.t_s >= 17.0) & (ts.t_s < 28.0) & (ts.vehicle > 0)]
            eb_win = (win.groupby(["topology.r", "trial", "vehicle"]).eb.sum() * 0.1)
            per_v = eb_win.groupby(["topology.r", "vehicle"]).mean().unstack("vehicle").round(2)
            per_v.columns = [f"vehicle {c}" for c in per_v.columns]
            last_w = eb_win.xs(9, level="vehicle")
            lines += ["Mean EB per vehicle inside the paper's Fig. 6 window [17 s, 28 s) [s]:",
                      ""] + _table(per_v.reset_index())
            share = {r: float((last_w.xs(r, level="topology.r") == 0).mean())
                     for r in (1, 9)}
            lines += [f"Trials in which the last vehicle has no EB inside [17 s, 28 s): "
                      f"{share[1]:.0%} (r = 1), {share[9]:.0%} (r = 9).", ""]
            numbers.update({"fig5.win_last_zero_r1": share[1],
                            "fig5.win_last_zero_r9": share[9]})
        lines += [f"Paired difference of the total EB, 9- minus 1-look-ahead: "
                  f"{_diff(d.iloc[0])} s over {int(d.pairs.iloc[0])} trials "
                  f"(relative {d.relative_change.iloc[0]:+.0%}); last vehicle: "
                  f"{_diff(d9.iloc[0])} s. Trials in which the last vehicle never brakes in "
                  f"EB: {zero1:.0%} (r = 1), {zero9:.0%} (r = 9).", ""]
        numbers.update({"fig5.diff_total": float(d.mean_diff.iloc[0]),
                        "fig5.diff_total_lo": float(d.ci_low.iloc[0]),
                        "fig5.diff_total_hi": float(d.ci_high.iloc[0]),
                        "fig5.rel_total": float(d.relative_change.iloc[0]),
                        "fig5.diff_last": float(d9.mean_diff.iloc[0]),
                        "fig5.diff_last_lo": float(d9.ci_low.iloc[0]),
                        "fig5.diff_last_hi": float(d9.ci_high.iloc[0]),
                        "fig5.last_zero_r1": float(zero1), "fig5.last_zero_r9": float(zero9)})
    else:
        missing.append("paper_fig5_per05")

    # -- Fig. 7 -----------------------------------------------------------------------------
    f = root / "paper_fig7_eb"
    m = _read(f, "metrics.csv")
    if m is not None:
        plot.save(plot.eb_vs_per_figure(m), figs / "fig7_eb_vs_per.png")
        s = summarise(m, ["channel.per", "topology.r"], "eb_duration_s")
        wide = s.pivot(index="channel.per", columns="topology.r", values="mean").round(1)
        n_runs = m.run_id.nunique()
        lines += ["## Paper Fig. 7: total EB duration vs PER and r", "",
                  f"{n_runs} of the study's 1,260 runs (PER 0..0.6 x r 1..9 x 20 trials)"
                  + (f": trials {sorted(m.trial.unique())[0]}-{sorted(m.trial.unique())[-1]}."
                     if n_runs < 1260 else "."), "",
                  "![fig7](../figures/fig7_eb_vs_per.png)", "",
                  "Mean total EB [s] (rows: PER, columns: r):", ""]
        lines += _table(wide.reset_index())
        d = paired_difference(m, "topology.r", 1, 9, "eb_duration_s", by=["channel.per"])
        out = d[["channel.per"]].copy()
        out["EB r=1 [s]"] = d["mean_topology.r=1"].round(1)
        out["EB r=9 [s]"] = d["mean_topology.r=9"].round(1)
        out["paired r9 - r1 [s] (95% CI)"] = [_diff(r, 1) for _, r in d.iterrows()]
        out["relative"] = [f"{v:+.0%}" if np.isfinite(v) else "-" for v in d.relative_change]
        lines += ["Paired 9- vs 1-look-ahead:", ""] + _table(out)
        lines += ["Share of runs with a collision (rows: PER, columns: r):", ""]
        c = summarise(m, ["channel.per", "topology.r"], "collisions")
        lines += _table(c.pivot(index="channel.per", columns="topology.r",
                                values="share_positive").round(2).reset_index())
        row = d[d["channel.per"] == 0.6]
        if len(row):
            r = row.iloc[0]
            numbers.update({"fig7.rel_06": float(r.relative_change),
                            "fig7.diff_06": float(r.mean_diff), "fig7.lo_06": float(r.ci_low),
                            "fig7.hi_06": float(r.ci_high),
                            "fig7.eb_r1_06": float(r["mean_topology.r=1"]),
                            "fig7.eb_r9_06": float(r["mean_topology.r=9"])})
        numbers["fig7.runs"] = int(m.run_id.nunique())
        tot = m[m.vehicle.astype(str) == "all"]
        health = []
        for k in ("unsolved_ticks", "node_limit_ticks", "gp_fit_failures"):
            v = tot[tot.metric == k].value
            numbers[f"fig7.{k}"] = float(v.sum())
            health.append(f"{k} {v.sum():g} in total, in {int((v > 0).sum())} of {len(v)} runs")
        lines += ["Solver and fit health over the study: " + "; ".join(health) + ".", ""]
        runs = _read(f, "runs.csv")
        if runs is not None and "wall_time_s" in runs:
            w = runs.wall_time_s
            numbers.update({"fig7.run_wall_median_s": float(w.median()),
                            "fig7.run_wall_p95_s": float(w.quantile(0.95)),
                            "fig7.run_wall_sum_s": float(w.sum())})
            lines += [f"Per-run wall time: median {w.median():.2f} s, p95 "
                      f"{w.quantile(0.95):.2f} s, sum {w.sum() / 60:.1f} min (one worker each).",
                      ""]
    else:
        missing.append("paper_fig7_eb")

    # -- the estimator with a perfect sensor vs the readings taken as the truth --------------
    mk = _read(root / "paper_fig7_eb_perfect", "metrics.csv")
    mr = _read(root / "paper_fig7_eb_before_estimation", "metrics.csv")
    if mk is not None and mr is not None:
        m = pd.concat([mk.assign(estimation="kalman"), mr.assign(estimation="raw")],
                      ignore_index=True)
        lines += ["## The estimator with a perfect sensor (Fig. 7 grid)", "",
                  f"`paper_fig7_eb_perfect` ({mk.run_id.nunique()} runs: the defaults with "
                  "`sensor.model = perfect`) against `paper_fig7_eb_before_estimation` "
                  f"({mr.run_id.nunique()} runs: the same with `estimation.model = raw`), "
                  "paired on PER, r and trial.", ""]
        rows = []
        for metric, digits in (("eb_duration_s", 2), ("min_gap_m", 2), ("collisions", 2)):
            d = paired_difference(m, "estimation", "raw", "kalman", metric, by=["channel.per"])
            for _, r in d.iterrows():
                rows.append({"PER": r["channel.per"], "metric": metric,
                             "raw": round(r["mean_estimation=raw"], digits),
                             "kalman": round(r["mean_estimation=kalman"], digits),
                             "kalman - raw (95% CI)": _diff(r, digits),
                             "pairs": int(r.pairs)})
                numbers[f"estimation_perfect.per{r['channel.per']:g}.{metric}.diff"] = float(
                    r.mean_diff)
                numbers[f"estimation_perfect.per{r['channel.per']:g}.{metric}.hi"] = float(
                    r.ci_high)
        t = pd.DataFrame(rows).sort_values(["metric", "PER"], kind="stable")
        lines += _table(t) + [""]
    else:
        missing.append("estimation_perfect")

    # -- detection delay of true emergencies (Figs. 5-6 runs) ------------------------------
    rows, (threshold_m, guard_mps) = [], _eb_test()
    for name in ("paper_fig5_per05", "paper_fig5_per05_before_estimation"):
        ts = _read(root / name, "timeseries.csv")
        if ts is None:
            continue
        for r, g in ts.groupby("topology.r"):
            c = eb_detection_delays(g, threshold_m, guard_mps)
            d = summarise_delays(c, step_s=0.1)
            found = d["with_eb"] > 0
            rows.append({"study": name, "r": r, "true crossings": d["crossings"],
                         "with EB": d["with_eb"], "missed": d["missed"],
                         "median delay [s]": round(d["median_s"], 2) if found else "-",
                         "max delay [s]": round(d["max_s"], 2) if found else "-",
                         "late (> 0)": d["late"],
                         "late by more than a tick": d["late_by_more_than_a_tick"]})
            key = f"detection_delay.{name}.r{r}"
            numbers[f"{key}.crossings"] = d["crossings"]
            numbers[f"{key}.missed"] = d["missed"]
            if found:
                numbers[f"{key}.median_s"] = d["median_s"]
                numbers[f"{key}.max_s"] = d["max_s"]
    if rows:
        lines += ["## Detection delay of true emergencies (Figs. 5-6 runs)", "",
                  f"A true crossing: the true gap error falls to -{threshold_m:g} m (the EB "
                  "threshold) with the follower moving; the delay is its EB onset minus that "
                  "instant (<= 0: EB began before, by the estimate's margin; "
                  "`cosim.analysis.eb_detection_delays`, window 2 s).", ""]
        lines += _table(pd.DataFrame(rows)) + [""]
    else:
        missing.append("detection_delay")

    # -- Fig. 3 -----------------------------------------------------------------------------
    f = root / "paper_fig3_prediction"
    pred, runs = _read(f, "predictions.csv"), _read(f, "runs.csv")
    if pred is not None and runs is not None:
        lines += ["## Paper Fig. 3: GP vs shared-MPC speed prediction, 9-look-ahead", ""]
        for per in sorted(runs["channel.per"].unique()):
            rid = runs[runs["channel.per"] == per].run_id.iloc[0]
            p = pred[pred.run_id == rid]
            name = f"fig3_prediction_per{per:g}.png"
            plot.save(plot.prediction_error_figure(p), figs / name)
            e = plot.prediction_errors(p)
            e["mean_abs_error_mps"] = e.mean_abs_error_mps.round(3)
            e["p95_abs_error_mps"] = e.p95_abs_error_mps.round(3)
            lines += [f"PER {per:g}:", "", f"![fig3](../figures/{name})", ""]
            wide = e.pivot(index="step", columns="method",
                           values=["mean_abs_error_mps", "p95_abs_error_mps"])
            wide.columns = [f"{'mean' if a.startswith('mean') else 'p95'} |error| {b} [m/s]"
                            for a, b in wide.columns]
            gp = e[e.method == "gp"].set_index("step")
            wide["GP 95 % band coverage"] = gp.coverage_95.round(3)
            lines += _table(wide.reset_index())
            numbers[f"fig3.per{per:g}.gp.coverage_step1"] = float(gp.coverage_95.iloc[0])
            numbers[f"fig3.per{per:g}.gp.coverage_last"] = float(gp.coverage_95.iloc[-1])
            for meth in ("gp", "plan"):
                sel = e[e.method == meth]
                numbers[f"fig3.per{per:g}.{meth}.mean_step1"] = float(
                    sel.mean_abs_error_mps.iloc[0])
                numbers[f"fig3.per{per:g}.{meth}.mean_last"] = float(
                    sel.mean_abs_error_mps.iloc[-1])
                numbers[f"fig3.per{per:g}.{meth}.p95_last"] = float(
                    sel.p95_abs_error_mps.iloc[-1])
    else:
        missing.append("paper_fig3_prediction")

    # -- safety ablation ---------------------------------------------------------------------
    m = _read(root / "safety_ablation", "metrics.csv")
    if m is not None:
        lines += ablation_section(m, numbers)
    else:
        missing.append("safety_ablation")

    # -- design decision 9's candidates ------------------------------------------------------------
    cand = candidates_section(root, numbers)
    lines += cand
    if not cand:
        missing.append("candidates")

    # -- what-if studies --------------------------------------------------------------------
    whatif = {
        "latency": (["channel.latency_s", "channel.per", "topology.r"], "channel.latency_s",
                    "channel.per"),
        "bursty": (["channel.model", "topology.r"], None, None),
        "topology_zoo": (["topology.name", "channel.per"], None, None),
        "controllers": (["controller.name", "controller.linear.use_beliefs", "channel.per",
                         "topology.r"], None, None),
        "weights": (["controller.smpc.c_gap", "controller.smpc.c_speed", "channel.per",
                     "topology.r"], None, None),
        "gp_mean": (["gp.mean", "channel.per", "topology.r"], "channel.per", "gp.mean"),
        "driving_cycles": (["leader.trace_csv", "topology.r"], None, None),
        "driving_cycles_linear": (["leader.trace_csv", "topology.r"], None, None),
        "paper_fig5_per05_linear": (["topology.r"], None, None),
        "latency_per0": (["gp.enabled", "topology.r", "channel.latency_s"], None, None),
        "safety_screen_centred": (["channel.per", "topology.r"], None, None),
        "safe_stop_check": (["controller.smpc.safe_stop", "channel.per", "topology.r"], None,
                            None),
        "eb_margin_screen": (["controller.smpc.eb_predict_margin_m", "topology.r"], None, None),
        "eb_margin_screen_per0": (["controller.smpc.eb_predict_margin_m", "topology.r"], None,
                                  None),
    }
    for name, (by, x, group) in whatif.items():
        m = _read(root / name, "metrics.csv")
        if m is None:
            missing.append(name)
            continue
        if "leader.trace_csv" in m:  # resolved to a path on the machine that ran it
            m["leader.trace_csv"] = m["leader.trace_csv"].map(lambda v: Path(str(v)).name)
        lines += [f"## Study `{name}`", ""]
        if x is not None:  # one figure per look-ahead depth
            for r in sorted(m["topology.r"].unique()):
                fn = f"{name}_eb_r{r}.png"
                plot.save(plot.metric_vs_axis_figure(m[m["topology.r"] == r], x, group,
                                                     "eb_duration_s",
                                                     ylabel=f"total EB [s], r = {r}"),
                          figs / fn)
                lines += [f"![{fn}](../figures/{fn})", ""]
        lines += _table(outcome_table(m, by))
        if name == "controllers":
            for per in sorted(m["channel.per"].unique()):
                for r in sorted(m["topology.r"].unique()):
                    sub = m[(m["channel.per"] == per) & (m["topology.r"] == r) &
                            (m["controller.linear.use_beliefs"] == False)]  # noqa: E712
                    d = paired_difference(sub, "controller.name", "linear", "smpc",
                                          "eb_duration_s",
                                          zipped=["controller.linear.use_beliefs"])
                    lines.append(f"- PER {per:g}, r = {r}: SMPC minus linear (holding), total "
                                 f"EB: {_diff(d.iloc[0], 1)} s")
            lines.append("")
        if name == "bursty":
            for r in sorted(m["topology.r"].unique()):
                sub = m[m["topology.r"] == r]
                for other in ("gilbert_elliott", "ipg_markov"):
                    d = paired_difference(sub, "channel.model", "bernoulli", other,
                                          "eb_duration_s", zipped=["channel.per"])
                    lines.append(f"- r = {r}: {other} minus i.i.d., total EB: "
                                 f"{_diff(d.iloc[0], 1)} s")
            lines.append("")
        if name == "safe_stop_check":
            for per in sorted(m["channel.per"].unique()):
                for r in sorted(m["topology.r"].unique()):
                    sub = m[(m["channel.per"] == per) & (m["topology.r"] == r)]
                    parts = []
                    for metric in ("eb_duration_s", "collisions", "min_gap_m"):
                        d = paired_difference(sub, "controller.smpc.safe_stop", False, True,
                                              metric)
                        parts.append(f"{metric} {_diff(d.iloc[0])}")
                        numbers[f"safe_stop_check.per{per:g}.r{r}.{metric}.diff"] = float(
                            d.mean_diff.iloc[0])
                    lines.append(f"- PER {per:g}, r = {r}: check on minus off: "
                                 + "; ".join(parts))
            lines.append("")
        if name == "gp_mean":
            for per in sorted(m["channel.per"].unique()):
                for r in sorted(m["topology.r"].unique()):
                    sub = m[(m["channel.per"] == per) & (m["topology.r"] == r)]
                    d = paired_difference(sub, "gp.mean", "centred", "linear", "eb_duration_s")
                    lines.append(f"- PER {per:g}, r = {r}: linear minus centred mean, total EB:"
                                 f" {_diff(d.iloc[0], 1)} s")
            lines.append("")

    summary, numbers_path = docs / "results" / "summary.md", docs / "results" / "numbers.json"
    if args.keep_missing and summary.exists():
        order = ["paper_fig4_ideal", "paper_fig5_per05", "paper_fig7_eb",
                 "estimation_perfect", "detection_delay", "paper_fig3_prediction",
                 "safety_ablation", "candidates", *whatif]
        lines, missing = keep_missing(lines, summary.read_text().split("\n"), missing, order)
        if numbers_path.exists():
            numbers = {**json.loads(numbers_path.read_text()), **numbers}
    if missing:
        lines += ["## Not available", "", "No merged outputs for: " + ", ".join(missing), ""]
    summary.write_text("\n".join(lines))
    numbers_path.write_text(json.dumps(numbers, indent=2, sort_keys=True) + "\n")
    print(f"wrote {summary} and {len(list(figs.glob('*.png')))} "
          f"figures; missing: {', '.join(missing) or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
