#!/usr/bin/env bash
# Run a command while busy loops keep every core loaded, then stop them (issue 28: the suite's
# outcome must not depend on the machine's load).
#   bench/under_load.sh [-n LOOPS] COMMAND...      e.g. bench/under_load.sh ./dev test
# LOOPS defaults to the number of cores. The loops end when the command ends or is interrupted.
set -euo pipefail
loops=$(nproc)
if [ "${1:-}" = "-n" ]; then loops=$2; shift 2; fi
[ $# -gt 0 ] || { echo "usage: bench/under_load.sh [-n LOOPS] COMMAND..." >&2; exit 2; }
pids=()
stop() { [ ${#pids[@]} -eq 0 ] || kill "${pids[@]}" 2>/dev/null || true; }
trap stop EXIT INT TERM
for _ in $(seq "$loops"); do python3 -c "while True: pass" & pids+=($!); done
echo "under_load: $loops busy loops (pids ${pids[*]}) while: $*" >&2
start=$(date +%s)
set +e
"$@"
rc=$?
set -e
echo "under_load: exit $rc after $(( $(date +%s) - start )) s with $loops busy loops" >&2
exit "$rc"
