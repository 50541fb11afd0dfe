#!/usr/bin/env bash
# One-step setup for a fresh Debian/Ubuntu machine with Python 3.11:
#   1. the system libraries open3d and offscreen rendering need, where missing (apt-get, as root or via sudo);
#   2. a virtual environment at .venv in the project root with recon and its dependencies;
#   3. then, by the first argument:
#        demo  - reconstruct a bundled sample (the main job) and say where the mesh and report went
#        test  - run the test suite
#        (none) - set up only
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3

apt_install() {
    local missing=()
    for pkg in "$@"; do
        dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    command -v apt-get >/dev/null 2>&1 || { echo "setup: please install system packages: ${missing[*]}" >&2; return 0; }
    local sudo=""
    [ "$(id -u)" -ne 0 ] && sudo="sudo"
    echo "setup: installing system packages: ${missing[*]}" >&2
    $sudo apt-get update -qq >/dev/null
    # Ubuntu and Debian name a few of these differently; try the whole set, then one by one.
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null 2>&1 || {
        for pkg in "${missing[@]}"; do
            DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "$pkg" >/dev/null 2>&1 \
                || echo "setup: could not install $pkg (continuing)" >&2
        done
    }
}

if command -v dpkg >/dev/null 2>&1; then
    # open3d: libGL, libEGL, libusb, OpenMP; pyvista/VTK offscreen: OSMesa and X libs.
    apt_install libgl1 libegl1 libusb-1.0-0 libgomp1 libglib2.0-0 libxrender1 libxext6 libx11-6 libosmesa6
    "$PY" -c "import venv, ensurepip" >/dev/null 2>&1 || apt_install python3-venv
fi

if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
if ! .venv/bin/python -c "import recon, open3d, numba, skimage, pyvista, hypothesis, xdist" >/dev/null 2>&1 \
   || [ pyproject.toml -nt .venv/.recon-installed ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".[test]"
    touch .venv/.recon-installed
fi

export PYVISTA_OFF_SCREEN=true
# Byte-compile recon's own sources (the editable install leaves that to the first import, which
# skips writing it where PYTHONDONTWRITEBYTECODE is set, as in many containers: ~0.15 s of every
# command then goes to compiling ~50 modules again).
.venv/bin/python -m compileall -q -j 0 recon cli >/dev/null
# Compile numba's kernels once now (about 4 minutes on a 2-core machine, longer when it is busy) so that no run, test or batch worker waits for it;
# a no-op when the cache already holds them for these sources.
.venv/bin/python -c "import sys, recon.warmup as w; sys.exit(0 if w.is_warm() else 1)" \
    || { echo "setup: compiling recon's kernels once (about 4 minutes on 2 cores)" >&2; .venv/bin/python -m recon.warmup --quiet; }
case "${1:-}" in
    demo)
        .venv/bin/python samples/make_samples.py --quiet
        mkdir -p out
        .venv/bin/recon reconstruct samples/torus_scan.ply -o out/torus_scan.ply
        echo "mesh: $ROOT/out/torus_scan.ply   report: $ROOT/out/torus_scan.report.json"
        ;;
    test)
        shift
        # files spread over two pytest-xdist workers where there are two cores or more (on this 2-core box:
        # 13.6 min against 19.2 in one process), a file on one worker, the longest first
        # (tests/conftest.py); RECON_TEST_WORKERS=0 runs it in this process, N on N workers
        if [ "$(nproc)" -ge 2 ]; then workers=2; else workers=0; fi
        .venv/bin/python -m pytest -q -n "${RECON_TEST_WORKERS:-$workers}" --dist loadfile --no-loadscope-reorder "$@"
        ;;
    "") echo "setup: done (.venv ready)";;
    *) echo "usage: scripts/setup.sh [demo|test [pytest args]]" >&2; exit 2;;
esac
