#!/usr/bin/env bash
# System packages avrcl's set-up and tests need, installed when missing (apt-get, as root).
#   system-deps.sh venv   only what creating the virtual environment needs (python3-venv)
#   system-deps.sh        also the tools the tests drive for real: headless Chromium
#                         (status page) and systemd-analyze (the deploy unit)
set -euo pipefail
need=()
python3 -c 'import venv, ensurepip' 2>/dev/null || need+=(python3-venv)
if [ "${1:-}" != venv ]; then
  command -v chromium >/dev/null || need+=(chromium)
  command -v systemd-analyze >/dev/null || need+=(systemd)
fi
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
  echo "missing system packages: ${need[*]} (install them with your package manager)" >&2
  exit 1
fi
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}"
