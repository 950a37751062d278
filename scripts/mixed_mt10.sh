#!/usr/bin/env bash
# The laptop dataset of the paper's kind from the scripted experts (docs/data.md, "Mixed-quality scripted
# MT10"): per MT10 task 300 episodes that go, in collection order, from near-random to expert, like a SAC
# replay. The first 75 use uniform random actions; then the scripted expert's Gaussian action noise falls
# quadratically from std 14 (clipped at the action bound, a nearly random +-1 policy) to 0.2 (near-expert).
# Measured here (seed 1): Near-Optimal success 0.452, Sub-Optimal 0.167, >= 38 successes in every task's
# last 60 episodes, mean return rising quarter after quarter on every task (fifth after fifth on 9 of 10).
# Two worker processes, one thread each (~11 min beside three other jobs, ~4.5-5 min of CPU per worker);
# then scripts/data_quality.py measures the data and writes $DATA/data_quality.{json,md};
# collect_sac.py draws $DATA/data_overview.png.
#   PY=.venv/bin/python bash scripts/mixed_mt10.sh          # DATA=data/mixed by default
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PY:-python}"
DATA="${DATA:-data/mixed}"
SECONDS=0
"$PY" collect_sac.py --behavior scripted --tasks mt10 --episodes-per-task 300 --random-episodes 75 \
    --noise-schedule quadratic --noise-start 14 --noise-end 0.2 --num-workers 2 --data-dir "$DATA"
echo "collection + summary: ${SECONDS} s; on disk: $(du -sh "$DATA" | cut -f1)"
"$PY" scripts/data_quality.py --data-dir "$DATA" --tasks mt10
