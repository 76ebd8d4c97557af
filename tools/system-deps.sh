#!/usr/bin/env bash
# System packages avrcl's set-up and tests need, installed when missing (apt-get, as root).
#   system-deps.sh venv   what creating the virtual environment and running kernels need:
#                         python3-venv, and Debian's PoCL (pocl-opencl-icd, LLVM 15), which
#                         builds kernels on CPUs the PyPI wheel's LLVM 14 does not know
#                         (AMD Zen 5 among them) and ran the lighting kernel 1.4x faster
#   system-deps.sh        also the tools the tests drive for real: headless Chromium
#                         (status page) and systemd-analyze (the deploy unit); and, wanted
#                         only, MRtrix3 (mrtrix3: tckmap, the peer benchmarks/bench_peers.py
#                         measures against; without it that benchmark leaves tckmap out),
#                         Debian's Slurm (slurm-wlm: slurmctld, slurmd, slurm-client, munge),
#                         which tests/test_slurm.py starts as a one-host cluster for the
#                         service's `executor = "slurm"` (without it those tests skip), and
#                         PostgreSQL (postgresql: initdb, pg_ctl; the tests start a server to
#                         share a job database between services; without it they are skipped);
#                         iproute2 (`ip netns`, the simulated hosts of tests/test_netns.py)
#                         and util-linux's unshare (needed); and, wanted, bindfs (a FUSE
#                         mount the store is written through there; without it that test is
#                         skipped). No NFS server: nfs-kernel-server installs but needs the
#                         kernel's nfsd, which containers and some VMs lack (docs/service.md,
#                         "Store on a shared file system")
# Without root or apt, a missing optional package is only reported: the PyPI wheel's
# PoCL may still work, and `avrcl devices` says plainly when it does not.
set -euo pipefail
need=()   # set-up fails without these
want=()   # installed where we can, reported where we cannot
python3 -c 'import venv, ensurepip' 2>/dev/null || need+=(python3-venv)
# Debian's ICD file; its presence is what the OpenCL loader reads.
[ -e /etc/OpenCL/vendors/pocl.icd ] || want+=(pocl-opencl-icd)
if [ "${1:-}" != venv ]; then
  command -v chromium >/dev/null || need+=(chromium)
  command -v systemd-analyze >/dev/null || need+=(systemd)
  command -v tckmap >/dev/null || want+=(mrtrix3)
  for tool in slurmctld:slurmctld slurmd:slurmd sbatch:slurm-client munged:munge; do
    command -v "${tool%%:*}" >/dev/null || want+=("${tool#*:}")
  done
  # Debian puts the server's programs off PATH, in /usr/lib/postgresql/N/bin
  { command -v pg_ctl || ls /usr/lib/postgresql/*/bin/pg_ctl; } >/dev/null 2>&1 || want+=(postgresql)
  command -v ip >/dev/null || need+=(iproute2)
  command -v unshare >/dev/null || need+=(util-linux)
  command -v bindfs >/dev/null || want+=(bindfs)
fi
[ ${#need[@]} -eq 0 ] && [ ${#want[@]} -eq 0 ] && exit 0
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
  for p in "${want[@]}"; do
    case $p in
      pocl-opencl-icd)
        echo "note: $p not installed (needs root and apt-get); avrcl falls back to the PoCL" \
             "from PyPI, which cannot build kernels on some newer CPUs. See README, 'OpenCL devices'." >&2 ;;
      mrtrix3)
        echo "note: $p not installed (needs root and apt-get); benchmarks/bench_peers.py" \
             "leaves tckmap out." >&2 ;;
      slurmctld|slurmd|slurm-client|munge)
        echo "note: $p not installed (needs root and apt-get); tests/test_slurm.py and" \
             "benchmarks/bench_slurm.py skip the real Slurm cluster." >&2 ;;
      postgresql)
        echo "note: $p not installed (needs root and apt-get); the tests of the job database" \
             "on PostgreSQL are skipped." >&2 ;;
      bindfs)
        echo "note: $p not installed (needs root and apt-get); tests/test_netns.py skips" \
             "the store written through a FUSE mount." >&2 ;;
    esac
  done
  if [ ${#need[@]} -gt 0 ]; then
    echo "missing system packages: ${need[*]} (install them with your package manager)" >&2
    exit 1
  fi
  exit 0
fi
apt-get update -qq
install() { DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@"; }
[ ${#need[@]} -eq 0 ] || install "${need[@]}"
# One at a time: a wanted package this release lacks must not stop the others.
for p in "${want[@]}"; do
  install "$p" || echo "note: could not install $p (wanted, not needed); going on without it" >&2
done
