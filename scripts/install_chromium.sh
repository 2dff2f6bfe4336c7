#!/usr/bin/env bash
# Install Debian's chromium for the viewer's browser test (tests/test_viewer_browser.py) when it is missing.
# Only where permitted: as root (or with password-less sudo) on a Debian/Ubuntu machine with apt-get, and not when
# OPENNERF_INSTALL_CHROMIUM=0. Never fails the caller: without chromium the browser test skips and says why.
set -uo pipefail

for name in "${CHROMIUM:-}" chromium chromium-browser google-chrome; do
  if [[ -n "$name" ]] && command -v "$name" >/dev/null 2>&1; then exit 0; fi
done
if [[ "${OPENNERF_INSTALL_CHROMIUM:-1}" == "0" ]]; then
  echo "install_chromium.sh: OPENNERF_INSTALL_CHROMIUM=0, not installing chromium (the browser test will skip)" >&2
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "install_chromium.sh: no apt-get here; install chromium yourself (the browser test will skip)" >&2
  exit 0
fi
SUDO=""
if [[ "$(id -u)" != "0" ]]; then
  if sudo -n true 2>/dev/null; then SUDO="sudo -n"; else
    echo "install_chromium.sh: not root and no password-less sudo; not installing chromium (the browser test will skip)" >&2
    exit 0
  fi
fi
LOG="$(mktemp -t install_chromium.XXXXXX.log)"
if $SUDO apt-get update -q >"$LOG" 2>&1 && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q chromium >>"$LOG" 2>&1; then
  echo "install_chromium.sh: installed $(chromium --version 2>/dev/null)" >&2
else
  echo "install_chromium.sh: apt-get install chromium failed (log: $LOG); the browser test will skip" >&2
fi
exit 0
