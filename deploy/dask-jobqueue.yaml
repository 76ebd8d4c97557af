# dask-jobqueue settings for the avrcl service's `executor = "slurm"` or `"pbs"`.
# Copy to ~/.config/dask/jobqueue.yaml (or point DASK_CONFIG at this folder). Keys in the
# service config's [cluster] table override these. avrcl itself adds, per worker job,
# a node-local POCL_CACHE_DIR and POCL_MAX_PTHREAD_COUNT = cores (see
# avrcl.service.executors.jobqueue_kwargs), one worker process per job unless
# `processes` is set, and no nanny unless the [cluster] table says `nanny = true`.
jobqueue:
  slurm:
    name: avrcl-worker
    cores: 16               # cores per worker job; PoCL uses all of them for one block
    memory: 32GiB
    processes: 1            # one Dask worker per job: one OpenCL context per node
    walltime: "04:00:00"
    queue: null             # partition, e.g. "compute"
    account: null
    local-directory: $TMPDIR
    interface: null         # e.g. ib0 for InfiniBand
    job-extra-directives: []
    job-script-prologue:
      - "module load python/3.11 2>/dev/null || true"
  pbs:
    name: avrcl-worker
    cores: 16
    memory: 32GiB
    processes: 1
    walltime: "04:00:00"
    queue: null
    account: null
    local-directory: $TMPDIR
    resource-spec: null     # e.g. "select=1:ncpus=16:mem=32GB"
    job-extra-directives: []
    job-script-prologue:
      - "module load python/3.11 2>/dev/null || true"
