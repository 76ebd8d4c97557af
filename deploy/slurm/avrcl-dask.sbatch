#!/usr/bin/env bash
# Bring up a Dask cluster for the avrcl service on Slurm: the scheduler on the batch
# node, one Dask worker per task (one process per node, one block at a time; PoCL
# spreads each block over the task's cores). The service connects with
#   [scheduler] executor = "dask"   dask_scheduler = "<the scheduler file below>"
# Submit:  sbatch deploy/slurm/avrcl-dask.sbatch
# Settings (environment, all optional): AVRCL_VENV (default /opt/avrcl/venv),
# AVRCL_SCHEDULER_FILE (default ~/.avrcl/dask-scheduler.json, on a shared file system),
# AVRCL_POCL_CACHE_DIR (node-local; task i uses DIR-i; default ${TMPDIR:-/tmp}/avrcl-pocl-JOBID).
#SBATCH --job-name=avrcl-dask
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --mem=32G
#SBATCH --time=04:00:00
#SBATCH --output=avrcl-dask-%j.log
set -euo pipefail

export AVRCL_VENV="${AVRCL_VENV:-/opt/avrcl/venv}"
export AVRCL_SCHEDULER_FILE="${AVRCL_SCHEDULER_FILE:-$HOME/.avrcl/dask-scheduler.json}"
mkdir -p "$(dirname "$AVRCL_SCHEDULER_FILE")"
rm -f "$AVRCL_SCHEDULER_FILE"

"$AVRCL_VENV/bin/dask" scheduler --scheduler-file "$AVRCL_SCHEDULER_FILE" --no-dashboard &
scheduler_pid=$!
trap 'kill "$scheduler_pid" 2>/dev/null || true' EXIT

for _ in $(seq 1 120); do
  [ -s "$AVRCL_SCHEDULER_FILE" ] && break
  sleep 1
done
if [ ! -s "$AVRCL_SCHEDULER_FILE" ]; then
  echo "avrcl-dask: the Dask scheduler did not write $AVRCL_SCHEDULER_FILE within 120 s" >&2
  exit 1
fi
echo "avrcl-dask: scheduler up, file $AVRCL_SCHEDULER_FILE"

# One worker per task. Each gets a node-local PoCL cache of its own (a cache shared by
# many processes has crashed PoCL) and as many PoCL threads as the task has cores.
srun --ntasks="${SLURM_NTASKS:-1}" --cpus-per-task="${SLURM_CPUS_PER_TASK:-1}" --kill-on-bad-exit=0 \
  bash -c '
    export POCL_CACHE_DIR="${AVRCL_POCL_CACHE_DIR:-${TMPDIR:-/tmp}/avrcl-pocl-${SLURM_JOB_ID}}-${SLURM_PROCID}"
    export POCL_MAX_PTHREAD_COUNT="${SLURM_CPUS_PER_TASK:-1}"
    mkdir -p "$POCL_CACHE_DIR"
    exec "$AVRCL_VENV/bin/dask" worker --scheduler-file "$AVRCL_SCHEDULER_FILE" \
      --nthreads 1 --nworkers 1 --name "avrcl-${SLURM_JOB_ID}-${SLURM_PROCID}" \
      --local-directory "${TMPDIR:-/tmp}"
  '
