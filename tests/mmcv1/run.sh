#!/usr/bin/env bash
# The mmcv 1.x integration's tests under mmcv 1.7.2's own runner, in an environment of their own.
#
#   bash tests/mmcv1/run.sh [pytest arguments]
#
# The environment (torch 2.14.1 + torchvision 0.29.1, mmcv 1.7.2 built without its compiled ops, this
# project and pytest, every version pinned in tests/mmcv1/constraints.txt) lives in .mmcv1-venv/ at the
# repository root (git ignores it; MTA_MMCV1_VENV names another folder). It is reused while it is complete,
# i.e. while its stamp holds the hash of constraints.txt, pyproject.toml and this script, and built from
# nothing otherwise. Then pytest runs tests/mmcv1 there with MTA_MMCV1_REQUIRED=1, under which a missing
# or other mmcv is an error, not a skip.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
HERE="$ROOT/tests/mmcv1"
VENV="${MTA_MMCV1_VENV:-$ROOT/.mmcv1-venv}"
PINS="$HERE/constraints.txt"
STAMP="$VENV/.mta-mmcv1-complete"
WANT="$(cat "$PINS" "$ROOT/pyproject.toml" "$HERE/run.sh" | sha256sum | cut -d' ' -f1)"

build() {
  echo "tests/mmcv1: building $VENV from nothing"
  rm -rf "$VENV"
  python3 -m venv "$VENV"
  local pip=("$VENV/bin/python" -m pip install -q -c "$PINS")
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "${pip[@]}" torch torchvision
  # mmcv 1.7.2's setup.py needs setuptools < 70 (and wheel) in the building environment itself; pip then reports
  # torch's setuptools>=77 as a conflict, which the step after the build resolves (pip check below)
  echo "tests/mmcv1: setuptools<70 for mmcv's build (pip's conflict report about torch's setuptools is expected)"
  "$VENV/bin/python" -m pip install -q "setuptools<70" "wheel==0.48.0"
  MMCV_WITH_OPS=0 "${pip[@]}" --no-build-isolation mmcv
  "$VENV/bin/python" -m pip install -q "setuptools>=77"  # what torch asks for, once mmcv is built
  "${pip[@]}" -e "$ROOT" pytest
  "$VENV/bin/python" -m pip check
  "$VENV/bin/python" -c "import mmcv, mmcv.runner, torch, torchvision, mta_plugin; print('tests/mmcv1: mmcv', \
mmcv.__version__, '| torch', torch.__version__, '| torchvision', torchvision.__version__)"
  echo "$WANT" > "$STAMP"
}

if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
  build
else
  echo "tests/mmcv1: reusing $VENV"
fi
cd "$ROOT"
export MTA_MMCV1_REQUIRED=1 OMP_NUM_THREADS=1
exec "$VENV/bin/python" -m pytest -q tests/mmcv1 "$@"
