#!/usr/bin/env bash
# One shard of `uniworld eval`, as a task of a Slurm job array or of a Kubernetes Indexed Job.
#   Slurm:      SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT are set by `sbatch --array=0-(N-1)`.
#   Kubernetes: JOB_COMPLETION_INDEX is set by an Indexed Job; SHARDS = its `completions`.
# Needs SCENES (the exported scene folders) and RESULTS (a folder every task can write);
# optional UNIWORLD (the binary, default `uniworld` on PATH) and EVAL_ARGS (e.g. "--checkpoint ...").
# Writes RESULTS/shard_I.json (atomically: a task that fails leaves nothing); merge with merge.sh.
set -euo pipefail
: "${SCENES:?set SCENES to the folder of exported scenes}"
: "${RESULTS:?set RESULTS to a folder every task can write}"
I="${SLURM_ARRAY_TASK_ID:-${JOB_COMPLETION_INDEX:-}}"
N="${SLURM_ARRAY_TASK_COUNT:-${SHARDS:-}}"
if [[ -z "$I" || -z "$N" ]]; then
    echo "error: no shard index: run under a Slurm job array (SLURM_ARRAY_TASK_ID/COUNT) or an Indexed Job (JOB_COMPLETION_INDEX + SHARDS)" >&2
    exit 2
fi
mkdir -p "$RESULTS"
# shellcheck disable=SC2086 # EVAL_ARGS is a list of flags
exec "${UNIWORLD:-uniworld}" eval --scenes "$SCENES" --shard "$I/$N" --json "$RESULTS/shard_$I.json" ${EVAL_ARGS:-}
