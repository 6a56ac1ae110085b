#!/usr/bin/env bash
# The benchmarks in one command: set up, then run every bench/bench_*.py and
# write bench/results/*.json and the combined bench/results/README.md (tables + machine).
#   bash scripts/bench.sh            full run (~10 min on 2 cores, and ~30 min of scene families)
#   bash scripts/bench.sh --quick    fewer repeats and smaller cases (~3 min, and ~5 min)
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bash "$root/scripts/bootstrap.sh"
cd "$root"
py=.venv/bin/python
# OMPL is an optional bench dependency (bench_peers and bench_scenes skip it when missing).
if ! "$py" -c 'import ompl.geometric' >/dev/null 2>&1; then
  "$py" -m pip install --disable-pip-version-check -q ompl ||
    echo 'bench.sh: pip install ompl failed; bench_peers and bench_scenes will report the skip' >&2
fi
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$(( ($$ % 50) + 150 ))}
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export PYTHONUNBUFFERED=1
args=()
for arg in "$@"; do
  case "$arg" in
    --quick) args+=(--quick) ;;
    *) echo "usage: bash scripts/bench.sh [--quick]" >&2; exit 2 ;;
  esac
done
echo "ROS_DOMAIN_ID=$ROS_DOMAIN_ID; load average: $(cut -d' ' -f1-3 /proc/loadavg)"
status=0
started=$(date +%s)
for name in distance planning peers scenes latency cloud scaling profile motion; do
  echo
  echo "=== bench/bench_$name.py ${args[*]:-} ==="
  t0=$(date +%s)
  if ! "$py" "bench/bench_$name.py" "${args[@]}"; then
    echo "bench.sh: bench_$name.py failed" >&2
    status=1
  fi
  echo "--- bench_$name: $(( $(date +%s) - t0 )) s"
done
"$py" bench/plot_j_vs_time.py || status=1      # J x 100 against time, ours and the peers
"$py" bench/common.py --readme
echo "bench.sh: all benchmarks in $(( $(date +%s) - started )) s; results in bench/results/"
exit "$status"
