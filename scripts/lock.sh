#!/usr/bin/env bash
# Refresh constraints.txt, the lock file that `make test`, `make demo`, the Dockerfile and
# scripts/check_serving_install.sh install with (`pip install -c constraints.txt ...`).
#   make lock            (or: scripts/lock.sh [PYTHON])
# It resolves every extra afresh in a throw-away venv, without the old lock (torch stays at
# the CPU build 2.13.0 that the test path pins), and writes the exact versions. Then run
# `make clean test` and commit constraints.txt only if the suite passes with it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-python3}
VENV=$(mktemp -d /tmp/sf-lock-venv.XXXX)
trap 'rm -rf "$VENV"' EXIT
"$PY" -m venv "$VENV"
"$VENV/bin/pip" install -q --upgrade pip setuptools
"$VENV/bin/pip" install -q "torch==2.13.0" ".[train,serve,dev,ray,openvino,fast,imagenet]"
{
  echo "# The exact versions the test suite passes with: a pip constraints file, used as"
  echo "#   pip install -c constraints.txt --build-constraint constraints.txt ..."
  echo "# by make test / make demo, the Dockerfile and scripts/check_serving_install.sh."
  echo "# pyproject.toml keeps ranges for users who install superfusion into their own environment."
  echo "# Refresh with 'make lock' (scripts/lock.sh), then 'make clean test' before committing."
  echo "# Written $(date -u +%Y-%m-%d) with $("$VENV/bin/python" --version) on $(uname -sm)."
  # the CPU build's local label (+cpu) is dropped: '==2.13.0' matches it and the plain release
  "$VENV/bin/pip" freeze --all --exclude-editable --exclude superfusion | sed -E 's/^(torch==[^+]*)\+.*/\1/' | LC_ALL=C sort -f
} > constraints.txt.new
mv constraints.txt.new constraints.txt
echo "constraints.txt: $(grep -vc '^#' constraints.txt) pinned packages; now run 'make clean test' and commit it if it passes"
