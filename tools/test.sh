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
# the C++ tests configure outside pip's isolated build env: they need Eigen (cmeel-eigen) here too
if ! "$PY" -c "import cmeel" 2>/dev/null; then
  "$PY" -m pip install "cmeel-eigen>=3.4"
fi

echo "== lint =="
# ruff's rules and formatter as configured in pyproject.toml, clang-format (.clang-format) over
# csrc/ except the vendored csrc/third_party/; the dev extra pins both tools.
"$PY" -m ruff check --no-cache .
"$PY" -m ruff format --no-cache --check .
find csrc -path csrc/third_party -prune -o -type f \( -name '*.h' -o -name '*.hpp' -o -name '*.cpp' -o -name '*.cc' \) \
  -print0 | sort -z | xargs -0 "$PY" -c 'import clang_format; clang_format.clang_format()' --dry-run -Werror

echo "== docs =="
"$PY" -m mkdocs build --strict --quiet --site-dir build/site

# CMake finds Eigen through this interpreter's cmeel (PYTHON may be a venv that is not on PATH)
PY_EXE=$("$PY" -c "import sys; print(sys.executable)")

echo "== ctest (Release) =="
cmake -S . -B build/ctest -DOAAFORMER_BUILD_TESTS=ON -DCMAKE_BUILD_TYPE=Release -DPython_EXECUTABLE="$PY_EXE" >/dev/null
cmake --build build/ctest -j "$JOBS" >/dev/null
ctest --test-dir build/ctest --output-on-failure

echo "== ctest (AddressSanitizer + UBSan) =="
cmake -S . -B build/ctest-asan -DOAAFORMER_BUILD_TESTS=ON -DOAAFORMER_SANITIZE=ON \
  -DCMAKE_BUILD_TYPE=RelWithDebInfo -DPython_EXECUTABLE="$PY_EXE" >/dev/null
cmake --build build/ctest-asan -j "$JOBS" >/dev/null
ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=halt_on_error=1:print_stacktrace=1 \
  ctest --test-dir build/ctest-asan --output-on-failure

echo "== pytest =="
"$PY" -m pytest "$@"
