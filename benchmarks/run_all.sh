#!/usr/bin/env bash
# Run every benchmark script at the sizes of benchmarks/README.md; results land in
# benchmarks/results/*.json. Usage: bash benchmarks/run_all.sh [quick]
#   quick: small sizes (a smoke test, e.g. the first call on a GPU machine)
set -uo pipefail
cd "$(dirname "$0")"
export PYTHONUNBUFFERED=1
run() { echo "=== $*"; timeout "${BENCH_TIMEOUT:-900}" python "$@" || echo "!!! failed ($?): $*"; }
if [ "${1:-}" = quick ]; then
  run bench_shape.py --sizes 1,64
  run bench_render.py --sizes 1,10
  run bench_filter.py --sizes 1,10 --ref-interactions 1
  run bench_cmgp.py
  run bench_sim.py --sizes 1,30
else
  run bench_shape.py --sizes 1,64,1024
  run bench_render.py --sizes 1,100,1000
  run bench_filter.py --sizes 1,100,1000 --ref-interactions 2
  run bench_cmgp.py
  run bench_sim.py --sizes 1,30,1000
  run bench_push.py
fi
