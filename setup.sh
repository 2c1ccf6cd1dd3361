#!/usr/bin/env bash
# One-step set-up: system libraries Open3D/pyrealsense2 need headless, then .venv with pinned packages.
# Idempotent: a second run with unchanged requirements does nothing (a stamp file records the hash).
set -euo pipefail
cd "$(dirname "$0")"

APT_PACKAGES="libusb-1.0-0 libgl1 libegl1 libx11-6 libudev1 libidn2-0 libgomp1 chromium"
missing=""
for p in $APT_PACKAGES; do
  dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"
done
if [ -n "$missing" ]; then
  echo "setup: installing system packages:$missing"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  # another apt process (unattended upgrades, a second set-up) may hold the dpkg lock: wait for it
  APT="$SUDO apt-get -o DPkg::Lock::Timeout=600 -o Acquire::Retries=3"
  $APT update -qq
  DEBIAN_FRONTEND=noninteractive $APT install -y -qq --no-install-recommends $missing >/dev/null
fi

PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null 2>&1 || PY=python3
stamp=".venv/.requirements.sha256"
want="$(cat requirements.txt constraints.txt pyproject.toml | sha256sum | cut -d' ' -f1)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q pip==26.3.1 >/dev/null  # pinned like the rest
.venv/bin/python -m pip install -q -r requirements.txt -c constraints.txt
# the toolkit itself, editable: `gapart` on PATH in .venv/bin, every package importable, no sys.path edits
PYTHONWARNINGS=ignore .venv/bin/python -m pip install -q --no-build-isolation --no-deps -e .
echo "$want" > "$stamp"
echo "setup: .venv ready"
