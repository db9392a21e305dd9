#!/usr/bin/env bash
# The multi-process tier (the tests marked `multiprocess`: several training or gloo processes each) RUNS times in a
# row while LOAD other processes each keep one core busy, as a loaded CI machine does; stops at the first failing
# run and exits non-zero. Run it before a change to multi-process code lands (`make test-multiprocess`).
#
#   bash tests/stress.sh [RUNS=5] [LOAD=1] [pytest arguments ...]
set -uo pipefail
cd "$(dirname "$0")/.."
runs="${1:-5}"
load="${2:-1}"
shift $(( $# < 2 ? $# : 2 ))
py="${PY:-.venv/bin/python}"
busy=()
stop_load() { for pid in "${busy[@]}"; do kill "$pid" 2>/dev/null; done; }
trap stop_load EXIT
for _ in $(seq "$load"); do
    "$py" -c 'while True: pass' &  # one core busy
    busy+=("$!")
done
base="$(mktemp -d "${TMPDIR:-/tmp}/xembody-stress.XXXXXX")"
echo "multi-process tier: $runs runs, $load busy process(es) beside it; logs in $base"
total=0
for i in $(seq "$runs"); do
    start=$(date +%s)
    "$py" -m pytest -q -m multiprocess -p no:cacheprovider --basetemp="$base/run-$i" "$@" > "$base/run-$i.log" 2>&1
    rc=$?
    took=$(( $(date +%s) - start ))
    total=$(( total + took ))
    echo "run $i: $(tail -n 1 "$base/run-$i.log") (exit $rc, ${took} s)"
    if [ "$rc" != 0 ]; then
        grep -E "^(FAILED|ERROR)" "$base/run-$i.log" | head -20
        echo "run $i failed: $base/run-$i.log"
        exit 1
    fi
done
echo "multi-process tier: $runs of $runs runs passed in ${total} s"
