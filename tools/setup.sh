#!/usr/bin/env bash
# One-command setup of the cartpend workspace from PyPI wheels (run by `make setup`).
#  1. checks prerequisites (python3 >= 3.11 with venv and headers, C/C++ compiler, cmake, git)
#  2. creates .venv and installs the pinned requirements (requirements.lock, else requirements.txt)
#  3. repairs the wheels' CMake include paths (tools/fix_wheel_cmake.py)
#  4. colcon-builds ros2_ws (--symlink-install: Python edits under ros2_ws/src are live)
#  5. smoke-checks: a generated message imports and rclpy initialises
#  6. builds the caches the nodes, the demo and the presets' default controllers need (numba's compiled
#     kernels, the solved plans, the compiled MPC code: python -m cartpend_bringup.warm), then checks in a
#     fresh process that everything loads from them
# Idempotent: steps 2-6 are skipped when stamp files in .venv/.cartpend/ match the hashes of their inputs
# (step 6: every source file of ros2_ws/src, the build, and the names in the cache directory).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="$ROOT/.venv"
STAMPS="$VENV/.cartpend"
WS="$ROOT/ros2_ws"
PYTHON="${PYTHON:-python3}"
# Hard rule of the project: no process we start may send discovery traffic off this machine.
case "${ROS_AUTOMATIC_DISCOVERY_RANGE:-}" in LOCALHOST|OFF) ;; *) export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ;; esac
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( 1 + $$ % 100 ))}"

say() { printf 'setup: %s\n' "$*"; }
die() { printf 'setup: ERROR: %s\n' "$*" >&2; exit 1; }

# ---- 1. prerequisites ------------------------------------------------------------------------------
check_prereqs() {
    local missing=()
    if ! command -v "$PYTHON" >/dev/null 2>&1; then
        missing+=("python3 >= 3.11 (apt-get install python3 python3-venv python3-dev)")
    elif ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
        missing+=("python3 >= 3.11, found $("$PYTHON" -V 2>&1 || true) (the pinned numpy 2.4 and scipy 1.17 need 3.11; install a newer Python and run PYTHON=python3.X make setup, or use the docker route)")
    else
        "$PYTHON" -c 'import venv, ensurepip' 2>/dev/null \
            || missing+=("the Python venv module (apt-get install python3-venv)")
        "$PYTHON" -c 'import os, sys, sysconfig; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' 2>/dev/null \
            || missing+=("the Python headers, Python.h (apt-get install python3-dev)")
    fi
    command -v cc >/dev/null 2>&1 || command -v gcc >/dev/null 2>&1 \
        || missing+=("a C compiler, cc or gcc (apt-get install build-essential)")
    command -v c++ >/dev/null 2>&1 || command -v g++ >/dev/null 2>&1 \
        || missing+=("a C++ compiler, c++ or g++ (apt-get install g++)")
    command -v cmake >/dev/null 2>&1 || missing+=("cmake (apt-get install cmake)")
    command -v git >/dev/null 2>&1 || missing+=("git (apt-get install git)")
    if [ ${#missing[@]} -gt 0 ]; then
        local msg
        printf -v msg '%s; ' "${missing[@]}"
        die "missing prerequisite(s): ${msg%; }"
    fi
}

hash_files() { # sha256 over the names and contents of the given files
    local f
    for f in "$@"; do printf '%s\n' "$f"; cat "$f"; done | sha256sum | cut -d' ' -f1
}

src_hash() { # what a rebuild depends on; .py contents are live through --symlink-install (setup.py is not)
    local files
    files=$(cd "$WS" && find src -type f ! -name '*.pyc' ! -path '*/__pycache__/*' \( ! -name '*.py' -o -name setup.py \) | LC_ALL=C sort)
    (cd "$WS" && hash_files $files)
}

stamp_ok() { [ -f "$STAMPS/$1" ] && [ "$(cat "$STAMPS/$1")" = "$2" ]; }

check_prereqs

PYVER=$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
LOCK_PY=$(sed -n 's/^# lock-python: *//p' requirements.lock 2>/dev/null || true)
VENV_KEY="$(hash_files requirements.txt requirements.lock tools/fix_wheel_cmake.py tools/setup.sh) py$PYVER"

# ---- 2-3. venv, requirements, CMake repair ---------------------------------------------------------
if ! stamp_ok venv "$VENV_KEY" || [ ! -x "$VENV/bin/python" ]; then
    if [ -x "$VENV/bin/python" ] && [ "$("$VENV/bin/python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')" != "$PYVER" ]; then
        say "the .venv has another Python version: recreating it"; rm -rf "$VENV"
    fi
    if [ ! -x "$VENV/bin/python" ]; then
        say "creating .venv with $("$PYTHON" -V 2>&1)"
        "$PYTHON" -m venv "$VENV"
    fi
    mkdir -p "$STAMPS"
    PIPLOG="$STAMPS/pip.log"
    if [ "$LOCK_PY" = "$PYVER" ]; then
        say "installing requirements.lock (exact versions, no resolution; log: $PIPLOG)"
        pip_args=(--no-deps -r requirements.lock)
    else
        say "requirements.lock is for Python $LOCK_PY, this is $PYVER: resolving requirements.txt (log: $PIPLOG)"
        pip_args=(-r requirements.txt)
    fi
    if ! "$VENV/bin/python" -m pip install --progress-bar off "${pip_args[@]}" >"$PIPLOG" 2>&1; then
        tail -n 30 "$PIPLOG" >&2
        die "pip install failed (full log: $PIPLOG)"
    fi
    "$VENV/bin/python" "$ROOT/tools/fix_wheel_cmake.py" "$VENV"
    rm -f "$STAMPS/build" "$STAMPS/smoke"
    echo "$VENV_KEY" > "$STAMPS/venv"
fi

# ---- 4. colcon build ---------------------------------------------------------------------------------
BUILD_KEY="$(src_hash) $VENV_KEY"
if ! stamp_ok build "$BUILD_KEY" || [ ! -f "$WS/install/setup.bash" ]; then
    BUILDLOG="$WS/log/cartpend-build.log"
    mkdir -p "$WS/log"
    say "colcon build of ros2_ws (log: $BUILDLOG)"
    if ! (cd "$WS" && env PATH="$VENV/bin:$PATH" VIRTUAL_ENV="$VENV" \
            AMENT_PREFIX_PATH="$VENV" CMAKE_PREFIX_PATH="$VENV" \
            "$VENV/bin/colcon" build --symlink-install --event-handlers console_direct+ \
            --cmake-args -DBUILD_TESTING=OFF) >"$BUILDLOG" 2>&1; then
        tail -n 40 "$BUILDLOG" >&2
        die "colcon build failed (full log: $BUILDLOG)"
    fi
    rm -f "$STAMPS/smoke"
    echo "$BUILD_KEY" > "$STAMPS/build"
fi

# ---- 5. smoke check in a fresh process ----------------------------------------------------------------
if ! stamp_ok smoke "$BUILD_KEY"; then
    say "smoke check: generated message import + rclpy init"
    if ! bash -c '. "$1/env.sh" && cd / && python -c "
from cartpend_msgs.msg import ForceCommand
import rclpy
rclpy.init()
rclpy.shutdown()
print(\"setup: smoke check ok:\", ForceCommand().force)"' _ "$ROOT"; then
        die "smoke check failed: the workspace built but its messages or rclpy do not load"
    fi
    echo "$BUILD_KEY" > "$STAMPS/smoke"
fi
# ---- 6. caches: first-run work done here, not in the first `make demo` --------------------------------
CACHE_DIR="${CARTPEND_CACHE_DIR:-$HOME/.cache/cartpend}"
all_src_hash() {
    local files
    files=$(cd "$WS" && find src -type f -name '*.py' ! -path '*/__pycache__/*' | LC_ALL=C sort)
    (cd "$WS" && hash_files $files)
}
cache_listing() { (ls -1 "$CACHE_DIR" "$CACHE_DIR/nmpc_rti" 2>/dev/null || true) | sha256sum | cut -d' ' -f1; }
CACHE_KEY="$(all_src_hash) $BUILD_KEY $CACHE_DIR"
if ! stamp_ok caches "$CACHE_KEY $(cache_listing)"; then
    CACHELOG="$STAMPS/caches.log"
    say "building the caches: compiled kernels, the presets' plans, compiled MPC code (log: $CACHELOG)"
    if ! bash -c '. "$1/env.sh" && cd / && python -m cartpend_bringup.warm' _ "$ROOT" >"$CACHELOG" 2>&1; then
        tail -n 20 "$CACHELOG" >&2
        die "building the caches failed (full log: $CACHELOG)"
    fi
    say "cache check: a fresh process loads every plan, kernel and compiled code from the caches"
    if ! bash -c '. "$1/env.sh" && cd / && python -m cartpend_bringup.warm --check' _ "$ROOT" >>"$CACHELOG" 2>&1; then
        tail -n 20 "$CACHELOG" >&2
        die "cache check failed: the caches were built but do not load (full log: $CACHELOG)"
    fi
    grep '^warm: ' "$CACHELOG" | grep -v ERROR | tail -n 1 | sed 's/^/setup: /'
    echo "$CACHE_KEY $(cache_listing)" > "$STAMPS/caches"
fi
say "up to date (. ./env.sh to use it)"
