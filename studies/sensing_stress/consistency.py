"""NEES / NIS consistency of the followers' predecessor filters over closed-loop runs.

At every control tick of every follower, the filter's estimate of its predecessor (position,
speed, acceleration) is compared with the truth: the normalised estimation error squared
(NEES, chi-square with 3 degrees of freedom if the filter is consistent) and the share inside
the two-sided 95 % interval; every reading's normalised innovation squared (NIS, 2 degrees of
freedom) likewise. Prints one row per scenario (Markdown).

    python studies/sensing_stress/consistency.py [--duration 60]
"""

from __future__ import annotations

import argparse

import numpy as np

from cosim.config import Scenario
from cosim.engine import Simulation
from cosim.estimation.kalman import chi2_interval, nees

CASES = {
    "defaults, PER 0": {},
    "defaults, PER 0.5": {"channel.per": 0.5},
    "gap noise 0.5 m, PER 0.5": {"channel.per": 0.5, "sensor.gap_noise_std_m": 0.5},
    "period 1 s, PER 0.5": {"channel.per": 0.5, "sensor.period_s": 1.0},
    "dropout 0.5, PER 1.0": {"channel.per": 1.0, "sensor.dropout_prob": 0.5},
    "exact gap, range 60 m, PER 1.0": {"channel.per": 1.0, "sensor.gap_noise_std_m": 0.0,
                                       "sensor.max_range_m": 60.0, "trial": 1},
}


def measure(overrides: dict, duration_s: float) -> dict:
    sim = Simulation(Scenario().with_overrides({"duration_s": duration_s, **overrides}))
    plant = sim.platoon.plant
    records: list[float] = []
    for veh in sim.platoon.vehicles:
        fusion = veh.estimator.fusion
        if fusion is None or fusion.track is None:
            continue

        def wrapped(beliefs, latest, now_us, _f=fusion, _orig=fusion.beliefs):
            out = _orig(beliefs, latest, now_us)
            if _f.track.started:
                truth = plant.state[_f.pred].copy()
                records.append(nees(_f.track.estimate(now_us), truth))
            return out

        fusion.beliefs = wrapped
    sim.run()
    nis = [v for veh in sim.platoon.vehicles
           if veh.estimator.fusion is not None and veh.estimator.fusion.track is not None
           for (t, kind), v in veh.estimator.fusion.track.nis.items() if kind == "reading"]
    lo3, hi3 = chi2_interval(3)
    lo2, hi2 = chi2_interval(2)
    e, n = np.array(records), np.array(nis)
    return {"ticks": len(e), "nees_mean": e.mean(), "nees_in95": np.mean((e >= lo3) & (e <= hi3)),
            "nees_above": np.mean(e > hi3), "readings": len(n), "nis_mean": n.mean(),
            "nis_in95": np.mean((n >= lo2) & (n <= hi2))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    print("| case | ticks | mean NEES (3) | NEES in 95 % | above | mean NIS (2) | NIS in 95 % |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, ov in CASES.items():
        r = measure(ov, args.duration)
        print(f"| {name} | {r['ticks']} | {r['nees_mean']:.2f} | {r['nees_in95']:.1%} | "
              f"{r['nees_above']:.1%} | {r['nis_mean']:.2f} | {r['nis_in95']:.1%} |", flush=True)


if __name__ == "__main__":
    main()
