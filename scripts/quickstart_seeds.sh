#!/usr/bin/env bash
# The README's quick start (scripted MT10 data, small models) for several training seeds, plus the
# behaviour-cloning floor on the same data and the same evaluation (50 fresh random positions per task).
# Usage: PY=.venv/bin/python bash scripts/quickstart_seeds.sh 1 2 3     (data/ from the quick start's collect line)
# Two one-thread jobs at a time on a 2-core CPU; everything under bench/quick/ (git ignores bench/).
set -euo pipefail
export OMP_NUM_THREADS=1 PY=${PY:-python}
seeds=("${@:-1 2 3}")
run_seed() {  # run_seed <seed>: the quick start's three training stages and its evaluation, then BC
  local s=$1 ck=bench/quick/s$1
  mkdir -p "$ck" && exec > "$ck/log.txt" 2>&1
  $PY extract_skills.py --tasks mt10 --seed "$s" --n-layers 2 --d-model 128 --n-heads 4 --encoder-hidden 128 \
      --extract-iters 2000 --enhance-iters 2000 --kmeans-init-step 200 --reseed-every 200 --warmup-steps 200 \
      --output-dir "$ck"
  $PY train_policy.py --tasks mt10 --seed "$s" --n-layers 2 --d-model 128 --n-heads 4 --context-len 10 \
      --prompt-len 5 --iters 3000 --warmup-steps 200 --skill-checkpoint "$ck/skills_extract.pt" --output-dir "$ck"
  $PY evaluate.py --seed "$s" --episodes-per-task 50 --skill-checkpoint "$ck/skills.pt" \
      --policy-checkpoint "$ck/policy.pt" --output-dir "$ck/go-skill"
  # the floor: an MLP state -> action, trained to convergence (10k steps of 16 x 10 states per task)
  $PY train_policy.py --policy bc --tasks mt10 --seed "$s" --context-len 10 --batch-per-task 16 --iters 10000 \
      --warmup-steps 200 --output-dir "$ck/bc-ck"
  $PY evaluate.py --seed "$s" --episodes-per-task 50 --policy-checkpoint "$ck/bc-ck/policy.pt" --output-dir "$ck/bc"
}
export -f run_seed
printf '%s\n' ${seeds[@]} | xargs -P 2 -I{} bash -c 'run_seed {}'
$PY evaluate.py --aggregate bench/quick/s*/go-skill/results.json --output-dir bench/quick/go-skill
$PY evaluate.py --aggregate bench/quick/s*/bc/results.json --output-dir bench/quick/bc
