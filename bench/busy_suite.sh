#!/usr/bin/env bash
# The README's test command (after its pip step) on a busy machine: a CPU hog on each
# core (`yes > /dev/null`), N runs in a row (issue #16: 5 of 5 must pass, each in
# <= 5 minutes). Run it in the project's virtual environment, from anywhere:
#     bash bench/busy_suite.sh [N]        # default 5; logs in bench/out/busy-run-K.log
set -uo pipefail
cd "$(dirname "$0")/.."
runs="${1:-5}"
mkdir -p bench/out
hogs=()
trap 'kill "${hogs[@]}" 2>/dev/null' EXIT
for i in $(seq "$runs"); do
  for _ in $(seq "$(nproc)"); do yes > /dev/null & hogs+=($!); done
  load0=$(cut -d' ' -f1 /proc/loadavg)
  start=$(date +%s)
  ( ruff check . && lint-imports && pytest && pytest examples/plugin-template/tests \
      && mkdocs build --strict ) > "bench/out/busy-run-$i.log" 2>&1
  rc=$?
  wall=$(( $(date +%s) - start ))
  kill "${hogs[@]}" 2>/dev/null; wait "${hogs[@]}" 2>/dev/null; hogs=()
  passed=$(grep -Eo '[0-9]+ passed' "bench/out/busy-run-$i.log" | head -1)
  echo "run $i: $([ $rc -eq 0 ] && echo pass || echo FAIL) in ${wall} s (${passed:-?}; load ${load0} at start)"
done
