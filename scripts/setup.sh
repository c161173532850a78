#!/usr/bin/env bash
# Sets up everything cpd_viewer needs on a fresh Debian/Ubuntu machine: the system libraries
# (libusb-1.0-0 for open3d; chromium for the browser tests with --browser), a virtualenv in
# .venv and the package with its dev extras. Safe to run again: it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

want_browser=0
[ "${1:-}" = "--browser" ] && want_browser=1

apt_pkgs=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then apt_pkgs+=(libusb-1.0-0); fi
if [ "$want_browser" = 1 ] && ! command -v chromium >/dev/null 2>&1; then apt_pkgs+=(chromium); fi
if [ ${#apt_pkgs[@]} -gt 0 ]; then
  sudo=""
  if [ "$(id -u)" -ne 0 ]; then sudo="sudo"; fi
  echo "setup: installing system packages: ${apt_pkgs[*]}"
  $sudo apt-get update -q >/dev/null
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q --no-install-recommends "${apt_pkgs[@]}" >/dev/null
fi

py=python3.11
command -v "$py" >/dev/null 2>&1 || py=python3
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($py --version)"
  "$py" -m venv .venv
fi
stamp=.venv/.cpd_viewer_installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup: installing cpd_viewer and its dependencies into .venv"
  .venv/bin/pip install -q --upgrade pip
  .venv/bin/pip install -q -e '.[dev]'
  touch "$stamp"
fi
.venv/bin/python -c "import open3d, torch, viser" || { echo "setup: the installed packages do not import" >&2; exit 1; }
