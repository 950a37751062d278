#!/usr/bin/env bash
# Is a change behaviour-neutral? Runs the same tiny pipeline (scripted data; a SAC run stopped and resumed; skill
# extraction and enhancement; the GO-Skill policy; an evaluation; fine-tuning on a held-out task) in a checkout
# of REV and in this tree, one thread each, and compares what they wrote: every dataset array and metadata field
# (except run times and the output folder), every checkpoint's weights, every JSON file (except times, paths and
# the random skill-set id) and every printed table. Exits 1 on any difference. About 3-4 min on this project's
# 2-core CPU (3 min 25 s measured beside a training job).
#   PY=.venv/bin/python bash scripts/same_behaviour.sh <rev>          (e.g. main, HEAD~3, a commit)
set -euo pipefail
cd "$(dirname "$0")/.."
REV=${1:?give the revision to compare this tree with}
PY=${PY:-$(command -v python)}
PY="$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")"  # absolute, the venv's link kept (the pipeline cds)
TMP=$(mktemp -d)
trap 'git worktree remove --force "$TMP/old-tree" >/dev/null 2>&1 || true; rm -rf "$TMP"' EXIT
git worktree add --quiet --detach "$TMP/old-tree" "$REV"
export OMP_NUM_THREADS=1
pipeline() {  # pipeline <tree> <out>
  local O=$2 TINY="--n-layers 1 --d-model 32 --n-heads 2" SAC="--behavior sac --tasks reach --total-timesteps 1500 \
    --learning-starts 500 --checkpoint-every 500 --eval-every 500 --eval-episodes 1"
  mkdir -p "$O" && cd "$1"
  "$PY" collect_sac.py --behavior scripted --tasks reach,push --episodes-per-task 4 --random-episodes 1 \
    --data-dir "$O/data" > "$O/collect.out" 2>&1
  "$PY" collect_sac.py $SAC --stop-after 1000 --data-dir "$O/sac" > "$O/sac1.out" 2>&1 || true  # stops on purpose
  "$PY" collect_sac.py $SAC --resume --data-dir "$O/sac" > "$O/sac2.out" 2>&1
  "$PY" extract_skills.py --tasks reach,push --data-dir "$O/data" $TINY --encoder-hidden 32 --extract-iters 30 \
    --enhance-iters 20 --kmeans-init-step 10 --reseed-every 5 --warmup-steps 5 --output-dir "$O/ck" > "$O/extract.out" 2>&1
  "$PY" train_policy.py --tasks reach,push --data-dir "$O/data" $TINY --context-len 5 --prompt-len 2 --iters 20 \
    --warmup-steps 5 --skill-checkpoint "$O/ck/skills_extract.pt" --output-dir "$O/ck" > "$O/policy.out" 2>&1
  "$PY" evaluate.py --skill-checkpoint "$O/ck/skills.pt" --policy-checkpoint "$O/ck/policy.pt" --tasks reach-v3 \
    --episodes-per-task 2 --envs-per-task 2 --output-dir "$O/ev" > "$O/eval.out" 2>&1
  "$PY" collect_sac.py --behavior scripted --tasks pick-place --episodes-per-task 4 --random-episodes 1 \
    --data-dir "$O/held" > "$O/collect_held.out" 2>&1
  "$PY" finetune_ml45.py --skill-checkpoint "$O/ck/skills.pt" --policy-checkpoint "$O/ck/policy.pt" --tasks pick-place \
    --data-dir "$O/held" --expert-fraction 0.5 --iters 10 --warmup-steps 2 --eval-every 5 --episodes-per-task 1 \
    --envs-per-task 1 --output-dir "$O/ft" > "$O/finetune.out" 2>&1
  cd - > /dev/null
}
pipeline "$TMP/old-tree" "$TMP/old"
pipeline "$PWD" "$TMP/new"
"$PY" - "$TMP/old" "$TMP/new" <<'PYEOF'
import glob, json, os, re, sys

import numpy as np
import torch

a, b = sys.argv[1], sys.argv[2]
VOLATILE = re.compile(r"second|time|skill_set_id|path|dir$|checkpoint|packages")  # JSON keys that may differ
TIMING = re.compile(r"\d\s*(s|it/s|steps/s)\b|s/iteration|ETA|steps/s|__\d+")  # printed lines with run times
# the device report's wording (not behaviour): `device: ...`, `[task] SAC device: ...`, the bf16 note, the CUDA fallback
DEVICE = re.compile(r"^(\[[^\]]*\] )?(SAC )?device: |^note: \w+ has no native bf16|warning: --cuda is on but no usable")


def strip(d):
    if isinstance(d, dict):
        return {k: strip(v) for k, v in d.items() if not VOLATILE.search(k)}
    return [strip(v) for v in d] if isinstance(d, list) else d


def lines(path, root):
    text = open(path).read().replace(root, "<out>").splitlines()
    text = [re.sub(r"^(skill model: .*), device \w+$", r"\1", x) for x in text]  # the device, said once now
    return [x for x in text if not TIMING.search(x) and not DEVICE.search(x)]


diffs = []
for pa in sorted(glob.glob(f"{a}/**/*", recursive=True)):
    rel = os.path.relpath(pa, a)
    pb = os.path.join(b, rel)
    if os.path.isdir(pa) or rel.split("/")[0] == "runs" or "/runs/" in rel or rel.endswith(".png"):
        continue
    if not os.path.exists(pb):
        diffs.append(f"{rel}: only in the old tree's outputs")
    elif pa.endswith(".npz"):
        x, y = np.load(pa), np.load(pb)
        for k in x.files:
            same = (strip(json.loads(str(x[k]))) == strip(json.loads(str(y[k])))) if k == "metadata" else np.array_equal(x[k], y[k])
            if not same:
                diffs.append(f"{rel}: field '{k}' differs")
    elif pa.endswith(".pt"):
        x, y = torch.load(pa, weights_only=True), torch.load(pb, weights_only=True)
        w = x.get("model") or {}
        if set(w) != set(y.get("model") or {}) or any(not torch.equal(w[n], y["model"][n]) for n in w):
            diffs.append(f"{rel}: weights differ")
    elif pa.endswith(".json") and strip(json.load(open(pa))) != strip(json.load(open(pb))):
        diffs.append(f"{rel}: content differs")
    elif pa.endswith((".out", ".md")) and lines(pa, a) != lines(pb, b):
        diffs.append(f"{rel}: printed output differs")
print("\n".join(diffs) or f"same behaviour: every output of the tiny pipeline matches ({a} vs {b})")
sys.exit(1 if diffs else 0)
PYEOF
