#!/usr/bin/env bash
# All tests: installs what is missing, then runs ctest (release, ASan + UBSan, ThreadSanitizer on the
# concurrency test, a minute of fuzzing the model-file loader) and pytest.
#
# pytest needs only the Python environment (the bindings are built by its install), so it runs beside the C++
# builds and ctest of the sanitizer presets: on two cores the two halves overlap instead of queueing.
set -uo pipefail
R2DIFF_PRESETS="release" source "$(dirname "$0")/bootstrap.sh" || exit 1
cd "$R2DIFF_ROOT"

pytest_log=$R2DIFF_ROOT/build/pytest.log
mkdir -p build
echo "== pytest (beside the C++ presets; its output follows them)"
python -m pytest "$@" >"$pytest_log" 2>&1 &
pytest_pid=$!

status=0
echo "== ctest (release)"
ctest --preset release -j2 || status=1
for preset in sanitize tsan fuzz; do
  (R2DIFF_PRESETS=$preset source scripts/bootstrap.sh) || { status=1; continue; }
  echo "== ctest ($preset)"
  ctest --preset "$preset" -j2 || status=1
done

wait "$pytest_pid"
rc=$?
echo "== pytest"
cat "$pytest_log"
if ((rc == 5)); then
  echo "pytest collected no tests: the Python suite is missing" >&2
  status=1
elif ((rc != 0)); then
  status=1
fi
exit $status
