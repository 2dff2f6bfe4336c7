#!/usr/bin/env bash
# Build the ament_cmake package opennerf_interfaces (srv/Query.srv) INTO the venv, so that the venv's python with the
# ROS 2 wheels (rclpy, sensor_msgs, ...) can `import opennerf_interfaces.srv` - no ROS install, no colcon.
#
# Layout mirrors the ros-* wheels (e.g. ros-std-srvs): libraries in $VENV/lib (the wheels' ros_wheels_bootstrapper
# puts $VENV/lib on LD_LIBRARY_PATH; our libraries also carry a relative RUNPATH), the python package in the venv's
# site-packages, share/opennerf_interfaces and the ament index in $VENV/share.
#
# Usage: bash scripts/build_interfaces.sh        (VENV=/path/to/venv to use another venv; FORCE=1 to rebuild)
# Writes only inside the repo and the venv (build tree: $VENV/build/opennerf_interfaces). Quiet unless it fails.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${VENV:-$REPO/.venv}"
if [[ ! -x "$VENV/bin/python" ]]; then
  echo "build_interfaces.sh: no python at $VENV/bin/python (expected a venv; run scripts/setup_env.sh first)" >&2
  exit 2
fi
VENV="$(cd "$VENV" && pwd)"
PY="$VENV/bin/python"
SRC="$REPO/opennerf_interfaces"
BUILD="$VENV/build/opennerf_interfaces"
LOG="$BUILD/build.log"
SITE="$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
STAMP="$VENV/share/opennerf_interfaces/opennerf_build.sha256"

# Content hash of everything that shapes the result (a fresh clone has new mtimes but the same content).
sources_hash() {
  (cd "$REPO" && cat opennerf_interfaces/CMakeLists.txt opennerf_interfaces/package.xml opennerf_interfaces/srv/*.srv \
    scripts/build_interfaces.sh requirements/interfaces.txt && echo "$VENV $REPO") | sha256sum | cut -d' ' -f1
}

is_up_to_date() {
  [[ "${FORCE:-0}" != 1 && -f "$STAMP" && "$(cat "$STAMP")" == "$(sources_hash)" \
    && -f "$SITE/opennerf_interfaces/srv/_query.py" \
    && -f "$VENV/lib/libopennerf_interfaces__rosidl_typesupport_c.so" ]]
}

# The wheels' exported CMake files name the include paths of the machine that built them
# (/opt/python/cp311-cp311/...). Point them at this venv's python and site-packages. Idempotent: once rewritten,
# nothing matches any more.
fix_wheel_cmake_paths() {
  "$PY" - "$VENV" <<'PYEOF'
import os
import re
import sys
import sysconfig
from pathlib import Path

venv = Path(sys.argv[1])
include = sysconfig.get_paths()["include"]
purelib = sysconfig.get_paths()["purelib"]
if not Path(include, "Python.h").is_file():
    sys.exit(f"build_interfaces.sh: {include}/Python.h is missing (expected the python headers of {sys.executable})")
patterns = [
    (re.compile(r"/opt/python/cp3\d+-cp3\d+/include/python3\.\d+"), include),
    (re.compile(r"/opt/python/cp3\d+-cp3\d+/lib/python3\.\d+/site-packages"), purelib),
]
for path in list(venv.glob("share/*/cmake/*.cmake")) + list(venv.glob("lib/cmake/**/*.cmake")):
    text = path.read_text()
    if "/opt/python/" not in text:
        continue
    new = text
    for pattern, replacement in patterns:
        new = pattern.sub(replacement, new)
    if "/opt/python/" in new:
        print(f"build_interfaces.sh: warning: {path} still names /opt/python/ after rewriting", file=sys.stderr)
    tmp = path.with_suffix(".cmake.tmp")
    tmp.write_text(new)
    os.chmod(tmp, path.stat().st_mode)
    os.replace(tmp, path)
PYEOF
}

ensure_build_tools() {
  if ! "$PY" -c 'import catkin_pkg, ament_package' 2>/dev/null || [[ ! -d "$VENV/share/ament_cmake/cmake" ]] \
    || [[ ! -d "$VENV/share/rosidl_default_generators/cmake" ]]; then
    "$PY" -m pip install -q -r "$REPO/requirements/interfaces.txt" >"$BUILD/pip.log" 2>&1 || {
      cat "$BUILD/pip.log" >&2
      echo "build_interfaces.sh: pip install -r requirements/interfaces.txt failed" >&2
      exit 1
    }
  fi
}

build() {
  export AMENT_PREFIX_PATH="$VENV"
  export CMAKE_PREFIX_PATH="$VENV"
  export PATH="$VENV/bin:$PATH"
  export LD_LIBRARY_PATH="$VENV/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  # A build tree configured from another checkout cannot be reused (CMake refuses a different source dir).
  if [[ -f "$BUILD/CMakeCache.txt" ]] && ! grep -qxF "CMAKE_HOME_DIRECTORY:INTERNAL=$SRC" "$BUILD/CMakeCache.txt"; then
    find "$BUILD" -mindepth 1 -maxdepth 1 ! -name build.log ! -name pip.log ! -name .lock -exec rm -rf {} +
  fi
  # '$ORIGIN' finds the sibling libraries in $VENV/lib; '$ORIGIN/../../..' is $VENV/lib seen from
  # site-packages/opennerf_interfaces/ (the python extension modules).
  cmake -S "$SRC" -B "$BUILD" \
    -DCMAKE_BUILD_TYPE=Release \
    -DCMAKE_INSTALL_PREFIX="$VENV" \
    -DCMAKE_INSTALL_RPATH='$ORIGIN;$ORIGIN/../../..' \
    -DPython3_EXECUTABLE="$PY" \
    -DPython3_FIND_VIRTUALENV=ONLY \
    -DBUILD_TESTING=OFF || return 1
  cmake --build "$BUILD" -j "${JOBS:-2}" || return 1
  cmake --install "$BUILD" || return 1
  # Load the C typesupport the way rclpy does, from outside the repo so that only the installed package is seen.
  (cd "$VENV" && "$PY" -c 'from rclpy.type_support import check_for_type_support
from opennerf_interfaces.srv import Query
check_for_type_support(Query)')
}

mkdir -p "$BUILD"
# One build at a time per venv (several shells may run the test script at once).
exec 9>"$BUILD/.lock"
flock 9
if is_up_to_date; then
  exit 0
fi
ensure_build_tools
fix_wheel_cmake_paths
if ! build >"$LOG" 2>&1; then
  tail -n 60 "$LOG" >&2
  echo "build_interfaces.sh: building opennerf_interfaces into $VENV failed (full log: $LOG)" >&2
  exit 1
fi
sources_hash >"$STAMP"
