"""Detection delay of true emergencies: how long after the *true* gap crossed the EB threshold
the followers entered EB (negative: before the truth crossed, the estimate's margin
anticipating it). Definitions: ``cosim.analysis.eb_detection_delays``.

    cosim merge OUT_DIR --timeseries          # for each output folder first
    python studies/sensing_stress/detection_delay.py OUT_DIR [OUT_DIR ...]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from cosim.analysis import eb_detection_delays, summarise_delays
from cosim.config import Scenario
from cosim.control.smpc import mld_params

COLUMNS = ["run_id", "vehicle", "t_s", "v_mps", "gap_error_m", "eb"]


def row(name: str, c: pd.DataFrame, step_s: float) -> str:
    d = summarise_delays(c, step_s)
    if not d["with_eb"]:
        return f"| {name} | {d['crossings']} | 0 | {d['missed']} | - | - | - | - |"
    return (f"| {name} | {d['crossings']} | {d['with_eb']} | {d['missed']} | "
            f"{d['median_s']:+.2f} | {d['min_s']:+.2f} / {d['max_s']:+.2f} | "
            f"{d['late']} | {d['late_by_more_than_a_tick']} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("outs", nargs="+", type=Path, help="output folders with timeseries.csv")
    prm = mld_params(Scenario())
    ap.add_argument("--eb-threshold-m", type=float, default=prm.eb_threshold_m,
                    help="the EB threshold d_under (default: the default scenario's)")
    ap.add_argument("--guard-mps", type=float, default=prm.moving_speed_mps,
                    help="the EB guard 2 |a_min| t_s (default: the default scenario's)")
    ap.add_argument("--lead-s", type=float, default=2.0)
    ap.add_argument("--window-s", type=float, default=2.0)
    ap.add_argument("--step-s", type=float, default=0.1)
    a = ap.parse_args()
    print("| output | true crossings | with EB | missed | median delay [s] | min / max [s] "
          "| late (> 0) | later than one tick |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for out in a.outs:
        ts = pd.read_csv(out / "timeseries.csv", usecols=COLUMNS)
        c = eb_detection_delays(ts, a.eb_threshold_m, a.guard_mps, a.lead_s, a.window_s)
        print(row(out.name, c, a.step_s))


if __name__ == "__main__":
    main()
