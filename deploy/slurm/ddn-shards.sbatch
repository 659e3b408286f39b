#!/usr/bin/env bash
# Slurm job array: one `ddn` stage (collect or eval) split into N shards, one array task each,
# all writing into one run folder on a shared file system; a dependent job merges them.
#
#   sbatch --array=0-7 deploy/slurm/ddn-shards.sbatch eval --agent ddn \
#       --checkpoint runs/paper/policy/ddn --grounding runs/paper/grounding \
#       --episodes 500 --seeds 3 --out runs/paper/eval/ddn
#
# Each task runs the command with `--shard TASK/COUNT` (shard I of N takes the episodes or
# trajectories whose index is I modulo N), writes OUT/shards/shard-I-of-N, and the last step
# (`ddn merge OUT`, submitted with afterok on the whole array by task 0) writes the records
# and the table that one unsharded run writes, byte for byte. A failed or pre-empted task
# resumes where it stopped when resubmitted (`sbatch --array=I ...`).
#SBATCH --job-name=ddn-shards
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=02:00:00
#SBATCH --output=ddn-shards-%A_%a.log
set -euo pipefail

DDN="${DDN:-ddn}"
if [ "$#" -lt 1 ]; then
    echo "usage: sbatch --array=0-(N-1) $0 collect|eval ARGS... --out DIR" >&2
    exit 2
fi
: "${SLURM_ARRAY_TASK_ID:?submit with sbatch --array=0-(N-1)}"
: "${SLURM_ARRAY_TASK_COUNT:?submit with sbatch --array=0-(N-1)}"

# The run folder: the value after --out.
out=""
prev=""
for a in "$@"; do
    if [ "$prev" = "--out" ]; then out="$a"; fi
    prev="$a"
done
if [ -z "$out" ]; then
    echo "$0: the command needs --out DIR" >&2
    exit 2
fi

export RAYON_NUM_THREADS="${SLURM_CPUS_PER_TASK:-2}"
"$DDN" "$@" --shard "${SLURM_ARRAY_TASK_ID}/${SLURM_ARRAY_TASK_COUNT}"

# Task 0 submits the merge once, to run after every task of the array has succeeded.
if [ "${SLURM_ARRAY_TASK_ID}" = "0" ]; then
    sbatch --dependency="afterok:${SLURM_ARRAY_JOB_ID}" --job-name=ddn-merge \
        --output="ddn-merge-%j.log" --wrap "$DDN merge $out"
fi
