#!/usr/bin/env bash
# The laptop SAC-Replay dataset (docs/results.md, "SAC-Replay at laptop scale"): one SAC run per MT10 task from
# scratch, random goals per episode, 100k environment steps (200 episodes) per task, every transition
# kept in collection order; two worker processes, one thread each.
#
# Resumable: after an interruption run the same command again (tasks already complete are skipped,
# the others continue from their last checkpoint, bit-exactly). STOP_AFTER=N leaves after N steps of
# each running task, as a time-limited job would be stopped.
#   PY=.venv/bin/python bash scripts/sac_replay_mt10.sh          # ~80 min on 2 cores (README)
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PY:-python}"
DATA="${DATA:-data/sac-replay}"
"$PY" collect_sac.py --behavior sac --tasks mt10 --total-timesteps 100000 --num-workers 2 \
    --eval-every 25000 --eval-episodes 10 --checkpoint-every 25000 --resume --data-dir "$DATA" \
    ${STOP_AFTER:+--stop-after "$STOP_AFTER"}
