#!/usr/bin/env bash
# The project's test command (CI runs it through .ci/run): set up the venv, lint, run the whole test suite.
#
# Usage: bash scripts/test.sh [pytest args...]       (VENV=/path/to/venv for another venv)
# Exits non-zero when set-up, ruff or pytest fails, and when pytest collected no test at all.
set -uo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${VENV:-$REPO/.venv}"
cd "$REPO"

VENV="$VENV" bash scripts/setup_env.sh || { echo "test.sh: scripts/setup_env.sh failed" >&2; exit 1; }
VENV="$(cd "$VENV" && pwd)"
export PATH="$VENV/bin:$PATH"
export VIRTUAL_ENV="$VENV"
# Keep every ROS participant of the tests on this machine; each test picks its own ROS_DOMAIN_ID.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_LOCALHOST_ONLY=1

status=0
# The viewer's browser test needs Chromium: installed where apt-get is permitted (otherwise that test skips, saying why).
bash scripts/install_chromium.sh
"$VENV/bin/ruff" check . || { echo "test.sh: ruff check failed" >&2; status=1; }

# The suite's temporary files peak at a few GB (session fixtures: exported ONNX models, a demo replay's checkpoint);
# say so up front when the temporary directory's disk is short, rather than failing later with ENOSPC.
tmp_dir="${TMPDIR:-/tmp}"
free_kb=$(df -Pk "$tmp_dir" 2>/dev/null | awk 'NR==2 {print $4}')
if [[ -n "$free_kb" && "$free_kb" -lt $((4 * 1024 * 1024)) ]]; then
  echo "test.sh: warning: only $((free_kb / 1024)) MB free under $tmp_dir; the tests need about 4 GB there" >&2
fi
"$VENV/bin/python" -m pytest -q "$@"
rc=$?
if [[ $rc -eq 5 ]]; then
  echo "test.sh: pytest collected no tests (exit 5): counted as a failure" >&2
  status=1
elif [[ $rc -ne 0 ]]; then
  echo "test.sh: pytest failed (exit $rc)" >&2
  status=1
fi
exit "$status"
