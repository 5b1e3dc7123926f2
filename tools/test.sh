#!/usr/bin/env bash
# The project's one test command: installs what the tests need, builds the extension, runs the
# lint and the docs build, the C++ tests (plain and under AddressSanitizer/UBSan) and the Python tests.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
JOBS=${OAAFORMER_BUILD_JOBS:-2}

if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" -m pip install torch==2.13.0   # the CPU wheel; a bare 'torch' pulls a multi-GB CUDA build
fi
# every extra: the tests of Open3D (FPFH, RANSAC, reading against Open3D) and matplotlib (--viz)
# features skip without them
"$PY" -m pip install -e ".[dev,docs,open3d,viz,train]" -Cbuild-dir=build/py
# the C++ tests configure outside pip's isolated build env: they need Eigen (cmeel-eigen) here too,
# found through this interpreter (also when $PYTHON is a venv's python that is not on PATH)
if ! "$PY" -c "import cmeel" 2>/dev/null; then
  "$PY" -m pip install "cmeel-eigen>=3.4"
fi
PYEXE=$("$PY" -c "import sys; print(sys.executable)")

echo "== lint =="
# Strict: syntax errors and undefined names. The configured rule set ([tool.ruff] in pyproject)
# and the formatters are reported, not enforced, until the tree passes them.
"$PY" -m ruff check --no-cache --select E9,F63,F7,F82 .
"$PY" -m ruff check --no-cache --exit-zero --statistics .
"$PY" -m ruff format --no-cache --check . 2>/dev/null | tail -n 1 || true

echo "== docs =="
"$PY" -m mkdocs build --strict --quiet --site-dir build/site

echo "== ctest (Release) =="
cmake -S . -B build/ctest -DOAAFORMER_BUILD_TESTS=ON -DCMAKE_BUILD_TYPE=Release -DPython_EXECUTABLE="$PYEXE" >/dev/null
cmake --build build/ctest -j "$JOBS" >/dev/null
ctest --test-dir build/ctest --output-on-failure

echo "== ctest (AddressSanitizer + UBSan) =="
cmake -S . -B build/ctest-asan -DOAAFORMER_BUILD_TESTS=ON -DOAAFORMER_SANITIZE=ON \
  -DCMAKE_BUILD_TYPE=RelWithDebInfo -DPython_EXECUTABLE="$PYEXE" >/dev/null
cmake --build build/ctest-asan -j "$JOBS" >/dev/null
ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=halt_on_error=1:print_stacktrace=1 \
  ctest --test-dir build/ctest-asan --output-on-failure

echo "== pytest =="
"$PY" -m pytest "$@"
