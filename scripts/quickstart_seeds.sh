#!/usr/bin/env bash
# The README's quick start (mixed-quality scripted MT10 data, small models, 2000 iterations counted the paper's
# way) for several training seeds, beside the behaviour-cloning floor and filtered BC on the same data, with
# the same evaluation (50 fresh random positions per task): compare.sh's go-skill, bc-floor and filtered-bc
# runs, whose settings are the quick start's, one thread per job, two jobs at a time.
# Usage: PY=.venv/bin/python bash scripts/quickstart_seeds.sh 1 2 3   (collects data/mixed if it is missing)
# Writes bench/quick/results/near-optimal/<method>/s<seed>/results.json and each method's aggregate beside
# them (mean +- std over the seeds); a re-run skips finished runs. One thread per job: the numbers are the
# README command's at one thread (OMP_NUM_THREADS=1); at two threads the same command gives other digits.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${DATA:-data/mixed} OUT=${OUT:-bench/quick} METHODS="go-skill bc-floor filtered-bc" bash scripts/compare.sh "${@:-1 2 3}"
