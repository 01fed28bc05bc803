#!/usr/bin/env bash
# Set up tmpl on a fresh Debian/Ubuntu machine: the Mesa EGL libraries pyrender needs headless
# (installed with apt-get only where missing), then a virtual environment in .venv with tmpl, its
# test dependencies and the optional extras whose tests CI runs (sim: pybullet for `tmpl servo`;
# cluster: Ray for `--executor ray`).  Safe to run again: it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

need=()
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libgles2; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
    echo "setup: installing Debian packages: ${need[*]}"
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv

pip_install() {  # quiet pip, its failures kept; drops the local-index location warnings
    local log rc=0
    log=$(mktemp)
    .venv/bin/python -m pip install -q --disable-pip-version-check "$@" >"$log" 2>&1 || rc=$?
    grep -v "^WARNING: Location" "$log" || true
    rm -f "$log"
    return "$rc"
}
pip_install --upgrade pip
pip_install -e '.[test,sim,cluster]'  # the optional extras too, so that their tests run
.venv/bin/python -c "import tmpl, cv2; assert hasattr(cv2, 'linemod'), 'cv2 without contrib: uninstall opencv-python*'" 
echo "setup: ready (.venv)"
