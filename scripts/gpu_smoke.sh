#!/usr/bin/env bash
# GPU smoke test: every stage on CUDA for a few iterations at the paper's model size (6 x 256,
# 8 heads, context 20, prompt 10), including an interrupted skill run resumed, a policy trained on
# the resumed skills and resumed itself, an evaluation and a fine-tuning run. Each stage prints its
# device line ("device: <GPU name>, bf16 autocast"), its s/iteration and its peak GPU memory.
# Expected: exit 0 in under 5 minutes on one GPU; "device: ..." names the GPU on every stage.
# Usage: PY=python bash scripts/gpu_smoke.sh [workdir]     (default workdir: a new temporary folder)
set -euo pipefail
PY=${PY:-python}
REPO=$(cd "$(dirname "$0")/.." && pwd)
W=${1:-$(mktemp -d "${TMPDIR:-/tmp}/goskill-gpu.XXXXXX")}
mkdir -p "$W" && cd "$W"
echo "== workdir $W"
$PY -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print('CUDA:', torch.cuda.get_device_name(0))"
T0=$(date +%s)
step() { echo "== [$(( $(date +%s) - T0 )) s] $*"; }

step "data: scripted reach, push, drawer-close (8 episodes each)"
$PY "$REPO/collect_sac.py" --behavior scripted --tasks reach,push --episodes-per-task 8 --num-workers 2
$PY "$REPO/collect_sac.py" --behavior scripted --tasks drawer-close --episodes-per-task 8
step "SAC on CUDA: 1500 steps with updates, stopped at 1000 and resumed"
SAC="--tasks reach --cuda --total-timesteps 1500 --learning-starts 500 --checkpoint-every 500 --eval-every 1500 \
  --eval-episodes 1 --data-dir sac"
$PY "$REPO/collect_sac.py" $SAC --stop-after 1000 || true  # exits non-zero on purpose (--stop-after)
$PY "$REPO/collect_sac.py" $SAC --resume

SKILL="--tasks reach,push --batch-per-task 16 --kmeans-init-step 20 --reseed-every 20 --warmup-steps 20 --save-every 20"
step "skills (6 x 256): 40 extraction iterations, then resumed to 60 + 30 enhancement"
$PY "$REPO/extract_skills.py" $SKILL --extract-iters 40 --enhance-iters 0 --output-dir ck
$PY "$REPO/extract_skills.py" $SKILL --extract-iters 60 --enhance-iters 30 --output-dir ck --resume
POLICY="--tasks reach,push --skill-checkpoint ck/skills_extract.pt --warmup-steps 20 --save-every 20 --output-dir ck"
step "policy (6 x 256, context 20, prompt 10) on the resumed skills: 40 iterations, resumed to 60"
$PY "$REPO/train_policy.py" $POLICY --iters 40
$PY "$REPO/train_policy.py" $POLICY --iters 60 --resume
step "baselines: prompt-dt and bc, 30 iterations each"
$PY "$REPO/train_policy.py" --tasks reach,push --policy prompt-dt --iters 30 --warmup-steps 10 --output-dir ck/pdt
$PY "$REPO/train_policy.py" --tasks reach,push --policy bc --iters 30 --warmup-steps 10 --output-dir ck/bc
step "evaluation on CUDA: 2 random-goal episodes per task"
$PY "$REPO/evaluate.py" --episodes-per-task 2 --envs-per-task 2 --output-dir res
$PY "$REPO/evaluate.py" --episodes-per-task 2 --envs-per-task 2 --policy-checkpoint ck/pdt/policy.pt --output-dir res_pdt
step "fine-tuning on drawer-close: 20 iterations"
$PY "$REPO/finetune_ml45.py" --tasks drawer-close --skill-checkpoint ck/skills.pt --policy-checkpoint ck/policy.pt \
  --iters 20 --eval-every 20 --episodes-per-task 2 --envs-per-task 2 --allow-pretrain-overlap --output-dir ft
step "done: every stage ran on CUDA"
