#!/usr/bin/env bash
# MTDiff-P's two samplers on the same trained planner and the same positions: the checkpoint as trained (its
# --eval-denoise-steps, DDIM-10 by default) against the authors' full 200-step DDPM chain (a copy of the checkpoint
# with eval_denoise_steps = 0), each evaluated by evaluate.py on EPISODES fresh positions per task with the same
# --seed (so the same positions), one thread each, one after the other; prints success, return and wall time.
# The chain costs 20x DDIM-10's forward passes per env step: on one CPU core at the quick start's sizes the
# 200-step evaluation of 100 positions is hours, a background job.
#   PY=.venv/bin/python bash scripts/mtdiff_sampler.sh <policy.pt> [out-dir]     (EPISODES=10, SEED=1)
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
PY=${PY:-python} CK=$1 OUT=${2:-bench/mtdiff-sampler} EPISODES=${EPISODES:-10} SEED=${SEED:-1}
mkdir -p "$OUT"
"$PY" - "$CK" "$OUT/policy_ddpm.pt" << 'EOF'
import sys
import torch
from goskill_utils import save_atomic
ck = torch.load(sys.argv[1], map_location="cpu", weights_only=False)
if ck.get("policy") != "mtdiff-p":
    sys.exit(f"{sys.argv[1]}: field 'policy': expected 'mtdiff-p', found {ck.get('policy')!r}")
ck["model_args"]["eval_denoise_steps"] = 0  # the full DDPM chain of n_diffusion_steps
save_atomic(ck, sys.argv[2])
EOF
for s in trained ddpm; do
  ck=$CK; [ $s = ddpm ] && ck=$OUT/policy_ddpm.pt
  [ -f "$OUT/$s/results.json" ] && continue
  start=$SECONDS
  "$PY" evaluate.py --seed "$SEED" --policy-checkpoint "$ck" --episodes-per-task "$EPISODES" --output-dir "$OUT/$s" \
    > "$OUT/$s.log" 2>&1
  echo "wall $((SECONDS - start)) s" > "$OUT/$s.time"
done
for s in trained ddpm; do
  "$PY" -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], 'success', round(r['mean_success_rate'], 3),
'return', round(r['mean_return'], 1), open(sys.argv[3]).read().strip())" "$OUT/$s/results.json" "$s" "$OUT/$s.time"
done
