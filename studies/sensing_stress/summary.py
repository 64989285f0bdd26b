"""Summarise the sensing stress study: per controller and factor level, the runs, those with a
collision, the smallest gap and TTC, EB per run and the time gap held (Markdown tables).

    python studies/sensing_stress/summary.py OUT_DIR [OUT_DIR ...]            # per factor level
    python studies/sensing_stress/summary.py --cells OUT_DIR [OUT_DIR ...]    # per scenario

"median time gap" is the run's median over all followers and moving ticks (v > 5 m/s);
"largest follower's time gap" the largest of the followers' own medians (the most degraded
follower of the worst run), against the nominal 0.6 s.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

FACTORS = ["sensor.gap_noise_std_m", "sensor.dropout_prob", "sensor.period_s", "channel.per",
           "topology.r", "sensor.max_range_m"]


def load(out: Path) -> pd.DataFrame:
    m = pd.read_csv(out / "metrics.csv")
    runs = pd.read_csv(out / "runs.csv").set_index("run_id")
    a = m[m.vehicle == "all"].pivot(index="run_id", columns="metric", values="value")
    f = m[m.vehicle != "all"]
    a["vehicles_collided"] = (f[f.metric == "collisions"].assign(c=lambda d: d.value > 0)
                              .groupby("run_id").c.sum())
    # the most degraded follower: the largest of the followers' median time gaps
    a["max_follower_time_gap_s"] = f[f.metric == "median_time_gap_s"].groupby("run_id").value.max()
    cols = [c for c in runs.columns if c in FACTORS + ["controller.name"]]
    return a.join(runs[cols])


def table(d: pd.DataFrame, by: list[str]) -> str:
    g = d.groupby(by)
    t = pd.DataFrame({
        "runs": g.size(),
        "runs with a collision": g.apply(lambda x: int((x.collisions > 0).sum())),
        "min gap [m]": g.min_gap_m.min(),
        "min TTC [s]": g.min_ttc_s.min(),
        "EB per run [s]": g.eb_duration_s.mean(),
        "median time gap [s]": g.median_time_gap_s.median(),
        "largest follower's time gap [s]": g.max_follower_time_gap_s.max(),
    })
    t = t.round(2).reset_index()
    head = "| " + " | ".join(map(str, t.columns)) + " |"
    rule = "|" + "---|" * len(t.columns)
    rows = ["| " + " | ".join(map(str, r)) + " |" for r in t.itertuples(index=False)]
    return "\n".join([head, rule, *rows])


def main() -> None:
    cells = "--cells" in sys.argv[1:]
    d = pd.concat([load(Path(p)) for p in sys.argv[1:] if p != "--cells"])
    if cells:                      # one row per scenario (every factor level), trials pooled
        by = ["controller.name"] + [f for f in FACTORS if f in d and d[f].nunique() > 1]
        print(table(d, by))
        return
    print(table(d, ["controller.name"]))
    for f in FACTORS:
        if f in d and d[f].nunique() > 1:
            print()
            print(table(d, ["controller.name", f]))


if __name__ == "__main__":
    main()
