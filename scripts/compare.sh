#!/usr/bin/env bash
# GO-Skill vs Prompt-DT, MTDT, MH-Prompt-DT, MH-MTDT and BC, laptop scale, the paper's protocol: fresh
# random positions, 50 evaluation episodes per task, ITERS iterations per method (default 2000).
# Iterations are counted the paper's way (App. B, official main_skill_dt.py): GO-Skill spends t_e = 30 % on
# skill extraction, then each remaining iteration is one policy step plus one decoder (enhancement) step
# (2000: 600 extraction + 1400 x (policy + decoder)); every flat baseline and BC takes ITERS policy steps.
# go-skill-equal-steps keeps the strict equal-gradient-step budget beside it (25 % extraction + 25 %
# enhancement + 50 % policy: 500 + 500 + 1000 at 2000).
# Usage: PY=.venv/bin/python bash scripts/compare.sh [seeds...]     (default seeds 1 2 3)
# Settings (environment):
#   DATA       dataset folder (default data/mixed: the quick start's mixed-quality MT10 data of
#              scripts/mixed_mt10.sh, collected if missing; data: the first quick start's near-expert scripted
#              data, 50 episodes per task, collected if missing; data/sac-replay: scripts/sac_replay_mt10.sh)
#   OUT        where runs go (default bench): checkpoints OUT/ck, logs OUT/logs, results OUT/results
#   QUALITIES  data splits (default near-optimal; "near-optimal sub-optimal" for both)
#   ITERS      iterations per method (default 2000)
#   METHODS    default "go-skill bc prompt-dt mtdt mh-prompt-dt mh-mtdt"; more: go-skill-equal-steps;
#              bc-floor (BC trained to convergence, FLOOR_ITERS = 10000 steps whatever ITERS), filtered-bc (the
#              same on each task's top 10 % episodes by return);
#              ablations (Tables 1, 2): no-vq no-resampling no-rg ae mh focal (Eq. 9; the default is cross-
#              entropy, the official trainer's) no-augment;
#              the official code's choices (docs/implementation.md, "Parity"): official-choices (all of them),
#              official-skill (the skill-model side), official-policy (the policy side), one at a time:
#              on top of the earlier layout PREV_SKILL below (shared embedding, gradient codebook re-seeded, no
#              input LayerNorm, PyTorch init), the swaps docs/implementation.md cites: input-ln timestep-positions,
#              separate-embedding (the first layout), shared-embedding (PREV_SKILL itself);
#              Figure 6 (one factor at a time): h5 h20 (skill horizon H), m8 m32 (codebook size M), z32 z128 (code
#              size |Z|), te10 te50 (extraction share t_e of ITERS);
#              first-policy: the policy's first defaults (focal loss, LayerNorm over the prompt too, PyTorch init);
#              (focal alone: the Table 2 ablation above)
#              kmeans-at-0: the codebook's k-means at extraction step 0 (the authors'), not after 1/6 of extraction;
#              positions-before-ln: the decoder's per-token positions added before its input LayerNorm (the
#              authors' order), not after; windows-past-end: GO-Skill's policy training windows may run past the
#              episode end, cut short there (the authors' never do, the default); enhance-continue: the
#              enhancement continues the extraction's optimiser (the authors'), not a fresh AdamW
#              prompt-dt-first-policy, mtdt-first-policy: the flat DTs with the policy's first layout (LayerNorm
#              over the prompt too, PyTorch init; the DTs' loss is the action MSE either way)
#              harmodt, mtdiff-p: the paper's two other baselines (baselines/harmodt.py, baselines/mtdiff_p.py;
#              MTDiff-P with its official K* = 20, C = 2, H = 32, batch, return condition and min-max scaling, and
#              its default 10-step DDIM planner at evaluation);
#              HarmoDT as its authors train it, one task's batch per iteration, ITERS iterations (harmodt) or
#              10 x ITERS (harmodt-x10: the sequences every other method's ITERS steps see), its warm-up and mask
#              schedule scaled to the run (official: 1e4 warm-up steps and 2000 mask updates of k_max 100 in 1e6
#              iterations; here 1 % warm-up and 100 updates of k_max 200: each mask ends 0.5-1.2 % (harmodt) or
#              1.7-2.4 % (harmodt-x10) of its entries away from its start on the quick start's data);
#              official-go-skill: the authors' own code on the same data, sizes and iterations
#              (scripts/official_parity.py; needs OFFICIAL_DIR, a local checkout of DarkDawn233/GoSkill, and
#              `pip install -r scripts/requirements-official.txt`); go-skill-top4: this code's GO-Skill with the
#              authors' prompt pool (--prompt-top-episodes 4). Both are evaluated under both prompt rules on the
#              same positions: the authors' (one prompt per task, per-task) into OUT/results/..., and one per
#              episode into OUT/results/.../s<seed>/per-episode (the parity table: BF16=0, both in fp32)
#   JOBS       one-thread jobs at a time (default 2)
#   BF16       0: every training in fp32 (--no-bf16), also on a CPU with native bf16 (default 1: bf16 autocast where
#              the CPU or GPU computes bf16 natively, else fp32); the authors' code trains in fp32 either way
#   FLOOR_ITERS  the steps of bc-floor and filtered-bc (default 10000: converged; more for their learning curves)
#   SNAPSHOT_EVERY  learning curves (docs/results.md, "Learning curves"): also write snapshots every this many
#              policy (and enhancement) iterations and evaluate each on CURVE_EPISODES (default 10) fresh
#              positions per task with scripts/learning_curve.py -> OUT/results/<q>/<m>/s<seed>/curve.json,
#              before the run's final 50-episode evaluation
#   OVERLAP    1: GO-Skill's policy starts beside its decoder's enhancement as soon as skills_extract.pt is written
#              (they are independent from then on, as in the official code's interleaved loop): two one-thread
#              processes, the same checkpoints bit for bit, the policy phase in about half the wall time; use with
#              JOBS=1 on two cores (default 0: one after the other; with JOBS=2 the cores are already busy)
# A re-run skips finished runs and the training of a run whose final checkpoints exist, and continues (--resume)
# a training an earlier invocation left unfinished from its last save (skills_last.pt: every 5000 iterations and
# at the end of extraction; policy_last.pt: every 5000 and at every snapshot): a long curve can be cut into jobs,
# stopped anywhere and started again with the same command.
set -euo pipefail
export OMP_NUM_THREADS=1 PY=${PY:-python} DATA=${DATA:-data/mixed} OUT=${OUT:-bench} ITERS=${ITERS:-2000}
seeds=("${@:-1 2 3}")
QUALITIES=${QUALITIES:-near-optimal}
METHODS=${METHODS:-go-skill bc prompt-dt mtdt mh-prompt-dt mh-mtdt}
if [ "$DATA" = data/mixed ] && [ ! -f data/mixed/reach-v3.npz ]; then  # the quick start's data
  PY=$PY bash scripts/mixed_mt10.sh
elif [ "$DATA" = data ] && [ ! -f data/reach-v3.npz ]; then  # the first quick start's near-expert scripted data
  $PY collect_sac.py --behavior scripted --tasks mt10 --episodes-per-task 50 --num-workers 2
fi
export SKILL="--n-layers 2 --d-model 128 --n-heads 4 --encoder-hidden 128 --warmup-steps 100"
# the skill model's earlier layout (the shared embedding, no input LayerNorm, the gradient codebook re-seeded every
# 100 steps, PyTorch init): the single swaps below were measured on top of it, and keep it
export PREV_SKILL="--codebook grad --reseed-every 100 --init torch --no-decoder-input-ln"
export POLICY="--n-layers 2 --d-model 128 --n-heads 4 --context-len 10 --prompt-len 5 --warmup-steps 100"
export OFFICIAL_SKILL="--codebook ema --reseed-every 0 --decoder-embedding shared --decoder-input-ln \
  --decoder-positions timestep --init gpt2"
export OFFICIAL_POLICY="--policy-loss ce --no-prompt-layernorm --init gpt2"  # = the policy's current defaults
SNAP=""; [ -n "${SNAPSHOT_EVERY:-}" ] && SNAP="--snapshot-every $SNAPSHOT_EVERY"
export SNAP CURVE_EPISODES=${CURVE_EPISODES:-10}
resume_flag() { [ -f "$1" ] && echo --resume || true; }  # an unfinished training of an earlier invocation
export -f resume_flag
[ "${OVERLAP:-0}" = 1 ] && [ "${JOBS:-2}" != 1 ] && echo "warning: OVERLAP=1 runs two processes per GO-Skill job: use JOBS=1 on two cores"
export FIRST_POLICY="--policy-loss focal --prompt-layernorm --init torch"  # the policy's defaults before
export FIRST_DT="--prompt-layernorm --init torch"  # the same for the flat DTs
job() {  # job <quality> <method> <seed>: train and evaluate one run
  local q=$1 m=$2 s=$3 ck=$OUT/ck/$1/$2/s$3 out=$OUT/results/$1/$2/s$3 xs="" xp="" km=""
  local common="--tasks mt10 --data-dir $DATA --data-quality $q --seed $s $([ "${BF16:-1}" = 0 ] && echo --no-bf16)"
  local ex=$((ITERS * 3 / 10)) both=$((ITERS - ITERS * 3 / 10))  # the paper's t_e = 30 %
  case $m in  # the ablations (Tables 1 and 2 of the paper) and the parity swaps, one flag each
    no-rg) xs="--no-reached-goal" ;;           no-vq) xs="--continuous-skills" ;;
    ae) xs="--action-encoder --no-reached-goal" ;; no-resampling) xs="--no-resampling" ;;
    mh) xs="--multi-head" ;;
    focal) xp="--policy-loss focal" ;;
    first-policy) xp=$FIRST_POLICY ;;
    kmeans-at-0) km=0 ;;  # the authors': the codebook set by k-means of the untrained encoder's goals at step 0
    positions-before-ln) xs="--positions-before-ln" ;;  # the authors' order: positions, then the input LayerNorm
    windows-past-end) xp="--windows-past-end" ;;  # GO-Skill's policy windows may run past the episode end
    enhance-continue) xs="--enhance-optimizer continue" ;;  # the authors': the enhancement keeps extraction's AdamW
    go-skill-top4) xp="--prompt-top-episodes 4" ;;  # the authors' prompt pool: the parity table's rows
    prompt-dt-first-policy|mtdt-first-policy) xp=$FIRST_DT ;;  # the flat DTs: no skill loss to swap
    no-augment) xp="--no-augment" ;;
    official-choices) xs=$OFFICIAL_SKILL xp=$OFFICIAL_POLICY ;;
    official-skill) xs=$OFFICIAL_SKILL ;;      official-policy) xp=$OFFICIAL_POLICY ;;
    shared-embedding) xs="$PREV_SKILL --decoder-embedding shared" ;;  # = PREV_SKILL
    separate-embedding) xs="$PREV_SKILL --decoder-embedding separate" ;;  # the first layout
    input-ln) xs="$PREV_SKILL --decoder-input-ln" ;;
    timestep-positions) xs="$PREV_SKILL --decoder-positions timestep" ;;
    go-skill-equal-steps) ex=$((ITERS / 4)) both=$((ITERS / 4)) ;;
    # Figure 6, one factor at a time (the default is H 10, M 16, |Z| 64, t_e 30 %): scripts/hparam_sweep.sh
    h5) xs="--horizon 5" ;;                     h20) xs="--horizon 20" ;;
    m8) xs="--n-skills 8" ;;                    m32) xs="--n-skills 32" ;;
    z32) xs="--skill-dim 32" ;;                 z128) xs="--skill-dim 128" ;;
    te10) ex=$((ITERS / 10)) both=$((ITERS - ITERS / 10)) ;;
    te50) ex=$((ITERS / 2)) both=$((ITERS - ITERS / 2)) ;;
  esac
  local policy_iters=$both
  [ "$m" = go-skill-equal-steps ] && policy_iters=$((ITERS / 2))
  [ -f "$out/results.json" ] && return 0  # done in an earlier invocation
  mkdir -p "$OUT/logs" && exec >> "$OUT/logs/$q-$m-s$s.log" 2>&1
  curve() {  # with SNAPSHOT_EVERY: every snapshot on fresh positions (resumes: evaluates only missing points)
    [ -z "$SNAP" ] && return 0
    $PY scripts/learning_curve.py --run-dir "$ck" --method "$m" --seed "$s" --episodes-per-task "$CURVE_EPISODES" &&
      mkdir -p "$out" && cp "$ck/curve.json" "$out/curve.json"
  }
  case $m in
    official-go-skill)  # the same sizes, t_e = 30 % and the interleaved phase, in the authors' code
      $PY scripts/official_parity.py --official-dir "${OFFICIAL_DIR:?set OFFICIAL_DIR to a checkout of DarkDawn233/GoSkill}" \
        --data-dir "$DATA" --tasks mt10 --data-quality "$q" --seed "$s" --n-layers 2 --d-model 128 --n-heads 4 \
        --context-len 10 --prompt-len 5 --warmup-steps 100 --extract-iters "$ex" --policy-iters "$both" \
        --eval-prompt both --output-dir "$out" ;;
    bc-floor|filtered-bc)  # converged, whatever ITERS: FLOOR_ITERS (10000) steps of 16 x 10 states per task;
      # filtered BC on each task's top 10 % episodes by return (the standard floor on mixed-quality data)
      { [ -f "$ck/policy.pt" ] || $PY train_policy.py --policy bc $common --context-len 10 --batch-per-task 16 \
        --iters "${FLOOR_ITERS:-10000}" --warmup-steps 200 $([ "$m" = filtered-bc ] && echo --top-fraction 0.1) $SNAP \
        $(resume_flag "$ck/policy_last.pt") --output-dir "$ck"; } &&
      curve && $PY evaluate.py --seed "$s" --policy-checkpoint "$ck/policy.pt" --output-dir "$out" ;;
    harmodt|harmodt-x10)  # one task per iteration; warm-up and mask schedule scaled to the run (see METHODS)
      local hi=$ITERS; [ "$m" = harmodt-x10 ] && hi=$((ITERS * 10))
      { [ -f "$ck/policy.pt" ] || $PY baselines/harmodt.py $common $POLICY --iters "$hi" \
        --warmup-steps $((hi >= 100 ? hi / 100 : 1)) --mask-interval $((hi >= 100 ? hi / 100 : 1)) \
        --mask-changes-max 200 $SNAP $(resume_flag "$ck/policy_last.pt") --output-dir "$ck"; } &&
      curve && $PY evaluate.py --seed "$s" --policy-checkpoint "$ck/policy.pt" --output-dir "$out" ;;
    mtdiff-p)  # ITERS denoiser steps at the laptop sizes; the rest the stage's (official) defaults: C = 2 states,
      # K* = 20 prompt steps, 32 windows per task per batch, no warm-up; DDIM-10 at deployment
      { [ -f "$ck/policy.pt" ] || $PY baselines/mtdiff_p.py $common $POLICY --context-len 2 --prompt-len 20 \
        --warmup-steps 0 --iters "$ITERS" $SNAP $(resume_flag "$ck/policy_last.pt") --output-dir "$ck"; } &&
      curve && $PY evaluate.py --seed "$s" --policy-checkpoint "$ck/policy.pt" --output-dir "$out" ;;
    prompt-dt|mtdt|mh-prompt-dt|mh-mtdt|bc|prompt-dt-first-policy|mtdt-first-policy)  # ITERS policy steps
      { [ -f "$ck/policy.pt" ] || $PY train_policy.py --policy "${m%-first-policy}" $common $POLICY $xp \
        --iters "$ITERS" $SNAP \
        $(resume_flag "$ck/policy_last.pt") --output-dir "$ck"; } &&
      curve && $PY evaluate.py --seed "$s" --policy-checkpoint "$ck/policy.pt" --output-dir "$out" ;;
    *)  # k-means after 1/6 of extraction (100 of 600 at 2000 iterations; kmeans-at-0: at step 0)
      local extract="$PY extract_skills.py $common $SKILL $xs --extract-iters $ex --enhance-iters $both \
        --kmeans-init-step ${km:-$((ex / 6))} $SNAP $(resume_flag "$ck/skills_last.pt") --output-dir $ck"
      if [ ! -f "$ck/skills.pt" ] && [ ! -f "$ck/skills_last.pt" ]; then  # a fresh start: nothing of an older
        rm -f "$ck"/skills_extract.pt "$ck"/skills_enhance_*.pt "$ck"/policy*.pt "$ck"/curve.json  # run is used
      fi
      if [ -f "$ck/skills.pt" ]; then :
      elif [ "${OVERLAP:-0}" = 1 ]; then  # the policy needs only the frozen encoder + codebook: start it beside
        $extract & XPID=$!  # the enhancement as soon as skills_extract.pt is written (an extraction failure after
        trap '[ -z "$XPID" ] || kill $XPID 2> /dev/null' EXIT  # that point shows when the policy has finished)
        while [ ! -f "$ck/skills_extract.pt" ] && kill -0 $XPID 2> /dev/null; do sleep 5; done
        [ -f "$ck/skills_extract.pt" ] || { wait $XPID; XPID=""; return 1; }
      else
        $extract || return 1
      fi
      { [ -f "$ck/policy.pt" ] || $PY train_policy.py $common $POLICY $xp --iters "$policy_iters" $SNAP \
        $(resume_flag "$ck/policy_last.pt") --skill-checkpoint "$ck/skills_extract.pt" --output-dir "$ck"; } || return 1
      if [ -n "${XPID:-}" ]; then wait $XPID || { XPID=""; return 1; }; XPID=""; fi
      local ev=($PY evaluate.py --seed "$s" --skill-checkpoint "$ck/skills.pt" --policy-checkpoint "$ck/policy.pt")
      if [ "$m" = go-skill-top4 ]; then  # both prompt rules, the authors' last (its results.json means "done")
        curve && "${ev[@]}" --eval-prompt per-episode --output-dir "$out/per-episode" &&
          "${ev[@]}" --eval-prompt per-task --output-dir "$out"
      else curve && "${ev[@]}" --output-dir "$out"; fi ;;
  esac
}
export -f job
{ for s in ${seeds[@]}; do for q in $QUALITIES; do for m in $METHODS; do echo "$q" "$m" "$s"; done; done; done
} | xargs -P "${JOBS:-2}" -L 1 bash -c 'job "$@"' _
for d in "$OUT"/results/*/*/; do
  ls "$d"s*/results.json > /dev/null 2>&1 && $PY scripts/report.py --aggregate "$d"s*/results.json --output-dir "$d"
done
$PY scripts/report.py --plot "$OUT"/results/*/*/results.json --output-dir "$OUT/results"
