#!/usr/bin/env bash
# One avrcl job file preprocessed as a Slurm batch job, without the service: the
# partition and `workers` voxelizing processes on the job's node, all cores booked.
# Submit (the job file's relative paths are relative to its own folder):
#   sbatch deploy/slurm/avrcl-preprocess.sbatch /srv/avrcl/data/job.toml [more avrcl preprocess flags]
# Settings (environment, all optional): AVRCL_VENV (default /opt/avrcl/venv),
# AVRCL_WORKERS (voxelizing processes, passed as --workers; default 2),
# AVRCL_POCL_CACHE_DIR (node-local; default ${TMPDIR:-/tmp}/avrcl-pocl-JOBID, new per job).
#SBATCH --job-name=avrcl-preprocess
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=16
#SBATCH --mem=32G
#SBATCH --time=04:00:00
#SBATCH --output=avrcl-preprocess-%j.log
set -euo pipefail

if [ $# -lt 1 ]; then
  echo "usage: sbatch avrcl-preprocess.sbatch JOB.toml [avrcl preprocess flags]" >&2
  exit 2
fi
job=$1
shift
export AVRCL_VENV="${AVRCL_VENV:-/opt/avrcl/venv}"
nworkers="${AVRCL_WORKERS:-2}"
# A node-local PoCL cache for this job (filled before the workers start; they share
# it) and the booked cores shared out among the voxelizing processes.
export POCL_CACHE_DIR="${AVRCL_POCL_CACHE_DIR:-${TMPDIR:-/tmp}/avrcl-pocl-${SLURM_JOB_ID:-$$}}"
mkdir -p "$POCL_CACHE_DIR"
cpus="${SLURM_CPUS_PER_TASK:-${SLURM_CPUS_ON_NODE:-1}}"
export POCL_MAX_PTHREAD_COUNT=$(( cpus / nworkers > 0 ? cpus / nworkers : 1 ))
echo "avrcl-preprocess: job ${SLURM_JOB_ID:-?} on ${SLURMD_NODENAME:-$(hostname)}, $cpus cores, $job"
exec "$AVRCL_VENV/bin/python" -m avrcl preprocess --job "$job" --workers "$nworkers" "$@"
