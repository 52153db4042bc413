#!/usr/bin/env bash
# One entry point: builds the environment on first use, then runs `scim` (or the tests).
#   ./scim.sh demo     the main job on the embedded default (synthetic scene)
#   ./scim.sh test     the whole test suite
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="${SCIM_VENV:-$here/.venv}"
stamp="$venv/.scim-installed"
need_apt=()
for lib in libusb-1.0.so.0 libgomp.so.1; do
  # no grep -q: it exits at the first match, ldconfig then dies of SIGPIPE and pipefail calls the library missing
  ldconfig -p 2>/dev/null | grep "$lib" >/dev/null || need_apt+=("$lib")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "[scim.sh] installing Debian packages libusb-1.0-0 libgomp1 (open3d needs them)" >&2
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
fi
if [ ! -f "$stamp" ] || [ "$here/constraints.txt" -nt "$stamp" ] || [ "$here/setup.py" -nt "$stamp" ]; then
  echo "[scim.sh] building the environment in $venv (first use)" >&2
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip
  # torch first and pinned: a plain `torch` requirement would pull a multi-GB CUDA build.
  "$venv/bin/python" -m pip install -q torch==2.13.0
  "$venv/bin/python" -m pip install -q -c "$here/constraints.txt" -e "$here[ros,dev]"
  touch "$stamp"
fi
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
cmd="${1:-demo}"
if [ "$cmd" = "test" ]; then
  shift
  cd "$here"
  exec "$venv/bin/python" -m pytest -q "$@"
fi
exec "$venv/bin/scim" "$@"
