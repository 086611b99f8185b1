#!/usr/bin/env bash
# All tests: installs what is missing, then runs ctest (release, ASan + UBSan, ThreadSanitizer on the
# concurrency test, a minute of fuzzing the model-file loader) and pytest.
set -uo pipefail
R2DIFF_PRESETS="release sanitize tsan fuzz" source "$(dirname "$0")/bootstrap.sh" || exit 1
cd "$R2DIFF_ROOT"

status=0
for preset in release sanitize tsan fuzz; do
  echo "== ctest ($preset)"
  ctest --preset "$preset" -j2 || status=1
done

echo "== pytest"
python -m pytest "$@"
rc=$?
if ((rc == 5)); then
  echo "pytest collected no tests: the Python suite is missing" >&2
  status=1
elif ((rc != 0)); then
  status=1
fi
exit $status
