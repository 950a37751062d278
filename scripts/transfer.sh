#!/usr/bin/env bash
# Transfer to ML45's five held-out tasks at laptop scale (paper Sec. 3.4, Figure 8), one resumable job per run:
# pre-train GO-Skill on the 45 ML45 training tasks (mixed-quality scripted data of the quick start's kind,
# Near-Optimal and Sub-Optimal splits), fine-tune on the held-out tasks for 3000 iterations with an evaluation at
# 0, 500, ..., 3000 (50 fresh positions per task), beside the from-scratch control of the same sizes; 3 seeds.
# A finished run (its final checkpoint or curve.json exists) is skipped, so the sweep can be completed over
# several sessions. Then scripts/report.py --transfer draws the mean +- std curves.
#   PY=.venv/bin/python bash scripts/transfer.sh [seeds...]        (default seeds 1 2 3)
# Settings (environment):
#   OUT        default bench/transfer: data OUT/data, checkpoints OUT/ck/<quality>/s<seed>, fine-tuning runs
#              OUT/runs/<pretrained-on-quality | from-scratch>/s<seed>, logs OUT/logs
#   QUALITIES  pre-training splits (default "near-optimal sub-optimal")
#   EPISODES   episodes per training task (default 100: the first quarter random, then the quick start's noise
#              decay from std 14 to 0.2); the held-out tasks get the same recipe, fine-tuned on their last 20 %
#   ITERS      pre-training iterations counted the paper's way (default 2000: 600 extraction + 1400 policy and
#              decoder), the quick start's model sizes; FT_ITERS fine-tuning iterations (default 3000)
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
PY=${PY:-python} OUT=${OUT:-bench/transfer} EPISODES=${EPISODES:-100} ITERS=${ITERS:-2000} FT_ITERS=${FT_ITERS:-3000}
QUALITIES=${QUALITIES:-near-optimal sub-optimal}
seeds=("${@:-1 2 3}")
mkdir -p "$OUT/logs"
DATA="--behavior scripted --episodes-per-task $EPISODES --random-episodes $((EPISODES / 4)) --noise-schedule quadratic \
  --noise-start 14 --noise-end 0.2 --num-workers 2 --data-dir $OUT/data"
$PY collect_sac.py $DATA --tasks ml45-train > "$OUT/logs/collect-train.log" 2>&1  # skips complete files
$PY collect_sac.py $DATA --tasks ml45-test > "$OUT/logs/collect-test.log" 2>&1
ex=$((ITERS * 3 / 10)) both=$((ITERS - ITERS * 3 / 10))
SIZES="--n-layers 2 --d-model 128 --n-heads 4"
FT="--data-dir $OUT/data --iters $FT_ITERS --eval-every 500"
for s in ${seeds[@]}; do
  for q in $QUALITIES; do
    ck=$OUT/ck/$q/s$s run=$OUT/runs/pretrained-$q/s$s log=$OUT/logs/$q-s$s.log
    [ -f "$ck/skills.pt" ] || $PY extract_skills.py --tasks ml45-train --data-dir "$OUT/data" --data-quality "$q" \
      --seed "$s" $SIZES --encoder-hidden 128 --extract-iters $ex --enhance-iters $both --kmeans-init-step $((ex / 6)) \
      --warmup-steps 100 --batch-per-task 4 --output-dir "$ck" >> "$log" 2>&1
    [ -f "$ck/policy.pt" ] || $PY train_policy.py --tasks ml45-train --data-dir "$OUT/data" --data-quality "$q" \
      --seed "$s" $SIZES --context-len 10 --prompt-len 5 --warmup-steps 100 --batch-per-task 2 --iters $both \
      --skill-checkpoint "$ck/skills_extract.pt" --output-dir "$ck" >> "$log" 2>&1
    [ -f "$run/curve.json" ] || $PY finetune_ml45.py $FT --seed "$s" --skill-checkpoint "$ck/skills.pt" \
      --policy-checkpoint "$ck/policy.pt" --output-dir "$run" >> "$log" 2>&1
  done
  # the control: the same sizes, no pre-training (its sizes are read from a pre-trained pair of the same seed)
  run=$OUT/runs/from-scratch/s$s q=${QUALITIES%% *}
  [ -f "$run/curve.json" ] || $PY finetune_ml45.py $FT --seed "$s" --skill-checkpoint "$OUT/ck/$q/s$s/skills.pt" \
    --policy-checkpoint "$OUT/ck/$q/s$s/policy.pt" --from-scratch --output-dir "$run" >> "$OUT/logs/from-scratch-s$s.log" 2>&1
done
$PY scripts/report.py --transfer "$OUT"/runs/*/s*/curve.json --output-dir "$OUT"
