#!/usr/bin/env bash
# Run every study (resumable), merge the tables the figures need, and build the report.
set -euo pipefail
cd "$(dirname "$0")/.."
JOBS="${JOBS:-2}"
for s in paper_fig4_ideal paper_fig3_prediction paper_fig5_per05 paper_fig7_eb gp_mean \
         controllers bursty topology_zoo latency weights driving_cycles safety_ablation \
         safety_screen_cycles safe_stop_check eb_margin_screen safety_screen_centred; do
  cosim sweep "studies/$s/study.toml" --out "out/$s" --jobs "$JOBS"
done
for s in paper_fig4_ideal paper_fig3_prediction paper_fig5_per05 paper_fig7_eb driving_cycles; do
  cosim sweep "studies/$s/linear.toml" --out "out/${s}_linear" --jobs "$JOBS"   # the linear reading
done
cosim sweep studies/latency/per0.toml --out out/latency_per0 --jobs "$JOBS"
cosim sweep studies/eb_margin_screen/per0.toml --out out/eb_margin_screen_per0 --jobs "$JOBS"
cosim merge out/paper_fig4_ideal --timeseries
cosim merge out/paper_fig5_per05 --timeseries
cosim merge out/paper_fig3_prediction --table predictions
python studies/report.py
