#!/usr/bin/env bash
# Transfer to ML45's five held-out tasks at laptop scale (paper Sec. 3.4, Figure 8): pre-train on the
# 45 ML45 training tasks (scripted data, the quick start's sizes), then fine-tune on the held-out tasks
# for 3000 iterations, beside a from-scratch run of the same sizes. Outputs under bench/transfer/.
# Usage: PY=.venv/bin/python bash scripts/transfer.sh
set -euo pipefail
PY=${PY:-python}
D=bench/transfer
$PY collect_sac.py --behavior scripted --tasks ml45-train --episodes-per-task 20 --num-workers 2 --data-dir $D/data
$PY collect_sac.py --behavior scripted --tasks ml45-test --episodes-per-task 50 --num-workers 2 --data-dir $D/data
$PY extract_skills.py --tasks ml45-train --data-dir $D/data --output-dir $D/ck --n-layers 2 --d-model 128 --n-heads 4 \
    --encoder-hidden 128 --extract-iters 1500 --enhance-iters 1500 --kmeans-init-step 200 --reseed-every 200 \
    --warmup-steps 200 --batch-per-task 4
$PY train_policy.py --tasks ml45-train --data-dir $D/data --output-dir $D/ck --skill-checkpoint $D/ck/skills_extract.pt \
    --n-layers 2 --d-model 128 --n-heads 4 --context-len 10 --prompt-len 5 --warmup-steps 200 --batch-per-task 2 \
    --iters 2000
FT="--data-dir $D/data --skill-checkpoint $D/ck/skills.pt --policy-checkpoint $D/ck/policy.pt --iters 3000 --eval-every 1000"
$PY finetune_ml45.py $FT --output-dir $D/ft_pre
$PY finetune_ml45.py $FT --output-dir $D/ft_scratch --from-scratch
