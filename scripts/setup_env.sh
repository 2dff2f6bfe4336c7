#!/usr/bin/env bash
# Create or refresh the project's venv: python3.11 venv, pinned requirements (requirements/*.txt), the editable
# install of ros2_opennerf (console scripts `opennerf`, `opennerf_node`), and opennerf_interfaces built into it.
#
# Usage: bash scripts/setup_env.sh     (VENV=/path/to/venv for another venv, PYTHON=python3.11 the interpreter)
# Idempotent and quiet unless something fails; pip runs only when the requirements or setup files changed.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${VENV:-$REPO/.venv}"
PYTHON="${PYTHON:-python3.11}"

fail() {
  echo "setup_env.sh: $*" >&2
  exit 1
}

mkdir -p "$VENV"
VENV="$(cd "$VENV" && pwd)"
# One set-up at a time per venv: several shells may run scripts/test.sh at once.
exec 8>"$VENV/.setup.lock"
flock 8

if [[ ! -x "$VENV/bin/python" ]]; then
  command -v "$PYTHON" >/dev/null || fail "no $PYTHON on PATH (expected Python 3.11; set PYTHON=...)"
  "$PYTHON" -m venv "$VENV" || fail "'$PYTHON -m venv $VENV' failed"
fi
PY="$VENV/bin/python"
"$PY" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' \
  || fail "$PY is Python $("$PY" -c 'import platform; print(platform.python_version())'), expected 3.11"

STAMP="$VENV/.opennerf_requirements.sha256"
LOG="$VENV/setup.log"
# Everything pip's result depends on; content, not mtimes (a fresh clone has new mtimes).
requirements_hash() {
  (cd "$REPO" && cat requirements/*.txt setup.py setup.cfg package.xml && echo "$VENV") | sha256sum | cut -d' ' -f1
}

if [[ ! -f "$STAMP" || "$(cat "$STAMP")" != "$(requirements_hash)" ]]; then
  req_args=()
  nodeps_args=()
  for req in "$REPO"/requirements/*.txt; do
    # *-nodeps.txt: packages whose declared dependencies must not be installed (see the file for why).
    if [[ "$req" == *-nodeps.txt ]]; then nodeps_args+=(-r "$req"); else req_args+=(-r "$req"); fi
  done
  {
    # The local pip config finds torch's CPU wheel on disk; --only-binary keeps pip from building anything from sdist.
    "$PY" -m pip install -q --only-binary torch "${req_args[@]}" \
      && { [[ ${#nodeps_args[@]} -eq 0 ]] || "$PY" -m pip install -q --no-deps "${nodeps_args[@]}"; } \
      && "$PY" -m pip install -q --no-deps --no-build-isolation -e "$REPO"
  } >"$LOG" 2>&1 || {
    grep -v '^WARNING: Location' "$LOG" | tail -n 40 >&2
    fail "pip install failed (full log: $LOG)"
  }
  # A CUDA torch would pull gigabytes of nvidia wheels and is never wanted here.
  cuda="$("$PY" -c 'import torch; print(torch.version.cuda or "")')"
  [[ -z "$cuda" ]] || fail "torch in $VENV is a CUDA build (CUDA $cuda); expected the CPU wheel"
  for script in opennerf opennerf_node; do
    [[ -x "$VENV/bin/$script" ]] || fail "console script $VENV/bin/$script missing after 'pip install -e .'"
  done
  requirements_hash >"$STAMP"
fi

VENV="$VENV" bash "$REPO/scripts/build_interfaces.sh"
