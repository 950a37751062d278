#!/usr/bin/env bash
# GO-Skill vs Prompt-DT, MTDT, MH-Prompt-DT, MH-MTDT and BC, laptop scale, the paper's protocol: fresh
# random positions, 50 evaluation episodes per task. The same number of gradient steps for every method
# (2000): GO-Skill 500 extraction + 500 enhancement + 1000 policy steps; the flat baselines and BC 2000
# policy steps.
# Usage: PY=.venv/bin/python bash scripts/compare.sh [seeds...]     (default seeds 1 2 3)
# Settings (environment):
#   DATA       dataset folder (default data: the quick start's scripted MT10 data, collected if missing;
#              data/sac-replay for the SAC-Replay data of scripts/sac_replay_mt10.sh)
#   OUT        where runs go (default bench): checkpoints OUT/ck, logs OUT/logs, results OUT/results
#   QUALITIES  data splits (default near-optimal; "near-optimal sub-optimal" for both)
#   METHODS    default "go-skill bc prompt-dt mtdt mh-prompt-dt mh-mtdt"; ablations: no-vq no-resampling
#              no-rg ae mh no-focal no-augment
#   JOBS       one-thread jobs at a time (default 2)
# A re-run skips finished runs.
set -euo pipefail
export OMP_NUM_THREADS=1 PY=${PY:-python} DATA=${DATA:-data} OUT=${OUT:-bench}
seeds=("${@:-1 2 3}")
QUALITIES=${QUALITIES:-near-optimal}
METHODS=${METHODS:-go-skill bc prompt-dt mtdt mh-prompt-dt mh-mtdt}
if [ "$DATA" = data ] && [ ! -f data/reach-v3.npz ]; then
  $PY collect_sac.py --behavior scripted --tasks mt10 --episodes-per-task 50 --num-workers 2
fi
export SKILL="--n-layers 2 --d-model 128 --n-heads 4 --encoder-hidden 128 --extract-iters 500 --enhance-iters 500 \
  --kmeans-init-step 100 --reseed-every 100 --warmup-steps 100"
export POLICY="--n-layers 2 --d-model 128 --n-heads 4 --context-len 10 --prompt-len 5 --warmup-steps 100"
job() {  # job <quality> <method> <seed>: train and evaluate one run
  local q=$1 m=$2 s=$3 ck=$OUT/ck/$1/$2/s$3 out=$OUT/results/$1/$2/s$3 xs="" xp=""
  local common="--tasks mt10 --data-dir $DATA --data-quality $q --seed $s"
  case $m in  # the ablations: Table 1 and 2 of the paper, one flag each
    no-rg) xs="--no-reached-goal" ;;           no-vq) xs="--continuous-skills" ;;
    ae) xs="--action-encoder --no-reached-goal" ;; no-resampling) xs="--no-resampling" ;;
    mh) xs="--multi-head" ;;                   no-focal) xp="--focal-gamma 0" ;;
    no-augment) xp="--no-augment" ;;
  esac
  [ -f "$out/results.json" ] && return 0  # done in an earlier invocation
  mkdir -p "$OUT/logs" && exec > "$OUT/logs/$q-$m-s$s.log" 2>&1
  case $m in
    prompt-dt|mtdt|mh-prompt-dt|mh-mtdt|bc)  # the same number of gradient steps: 500 + 500 + 1000
      $PY train_policy.py --policy "$m" $common $POLICY --iters 2000 --output-dir "$ck" &&
      $PY evaluate.py --seed "$s" --policy-checkpoint "$ck/policy.pt" --output-dir "$out" ;;
    *)
      $PY extract_skills.py $common $SKILL $xs --output-dir "$ck" &&
      $PY train_policy.py $common $POLICY $xp --iters 1000 --skill-checkpoint "$ck/skills_extract.pt" --output-dir "$ck" &&
      $PY evaluate.py --seed "$s" --skill-checkpoint "$ck/skills.pt" --policy-checkpoint "$ck/policy.pt" --output-dir "$out" ;;
  esac
}
export -f job
{ for s in ${seeds[@]}; do for q in $QUALITIES; do for m in $METHODS; do echo "$q" "$m" "$s"; done; done; done
} | xargs -P "${JOBS:-2}" -L 1 bash -c 'job "$@"' _
for d in "$OUT"/results/*/*/; do
  ls "$d"s*/results.json > /dev/null 2>&1 && $PY evaluate.py --aggregate "$d"s*/results.json --output-dir "$d"
done
$PY evaluate.py --plot "$OUT"/results/*/*/results.json --output-dir "$OUT/results"
