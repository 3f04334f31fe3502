#!/usr/bin/env bash
# A Slurm job array over a split's exported scenes: 8 shards, one CPU node each.
#   SCENES=/data/uniworld/navtest RESULTS=/data/uniworld/results/navtest sbatch scripts/cluster/slurm_eval.sbatch
#   # when all tasks are done:
#   scripts/cluster/merge.sh /data/uniworld/results/navtest 8
#SBATCH --job-name=uniworld-eval
#SBATCH --array=0-7
#SBATCH --cpus-per-task=16
#SBATCH --mem=32G
#SBATCH --time=04:00:00
#SBATCH --output=uniworld-eval-%A_%a.log
set -euo pipefail
export RAYON_NUM_THREADS="${SLURM_CPUS_PER_TASK:-16}"
exec "$(dirname "$0")/eval_shard.sh"
