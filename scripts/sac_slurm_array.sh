#!/bin/bash
# SAC-Replay at the paper's scale on a SLURM cluster: one MT50 task per array index, 2M transitions each
# (appendix A), one CPU per job. Submit from the repository root:   sbatch scripts/sac_slurm_array.sh
# --resume makes a requeued (preempted) job continue from its last incremental checkpoint; a finished task
# is skipped. Afterwards: data/<task>.npz for all 50 tasks (~360 MB each), then the stages as in docs/full_scale.md.
#SBATCH --job-name=goskill-sac
#SBATCH --array=0-49
#SBATCH --cpus-per-task=1
#SBATCH --time=48:00:00
#SBATCH --requeue
#SBATCH --output=sac-%A_%a.out
set -euo pipefail
PY=${PY:-python}
mapfile -t TASKS < <($PY -c "from goskill_env import TASK_SETS; print('\n'.join(TASK_SETS['mt50']))")
OMP_NUM_THREADS=1 $PY collect_sac.py --behavior sac --tasks "${TASKS[$SLURM_ARRAY_TASK_ID]}" \
    --total-timesteps 2000000 --data-dir data --resume
