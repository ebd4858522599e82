#!/usr/bin/env bash
# Every GPU figure the benchmarks README owes, in one run on one GPU within a wall-time budget
# (BENCH_BUDGET, default 540 s: the run gets 600 s including the wheel install). The most
# important steps come first; each has its own timeout, capped by the time left, and every JSON
# is rewritten after each row (BENCH_AUTOSAVE=1), so a step cut short keeps what it measured.
#
#   bash benchmarks/run_gpu.sh          # GPU sizes; results/*-gpu.json, copied to $OUT/results
#   bash benchmarks/run_gpu.sh 1        # part 1 (re-estimation, CLI, EMS, roofline)
#   bash benchmarks/run_gpu.sh 2        # part 2 (MJX robot pushes with images)
#   bash benchmarks/run_gpu.sh 3        # part 3 (free-pusher pushes with images, filter, sweep, UKF)
#   bash benchmarks/run_gpu.sh cross    # cross_modal.py, CM-GP robust-mean and calibrated on the same
#                                       # scenes, household then paper30, seeds 0-4 (CM_MODELS,
#                                       # CM_SETS, CM_SEEDS, CM_CACHE); results/cross_modal_<model>_<set>-gpu.json
#   bash benchmarks/run_gpu.sh quick    # tiny sizes (a smoke test of this script, e.g. on a CPU);
#                                       # results to $BENCH_RESULTS (default /tmp/vtcm-bench-quick)
# PYTHON selects the interpreter (default: python). Part 2's robot step reads ROBOT_SIZES
# (default 30,1000: on an H100 each size compiles for about 130 s, so 1 does not fit beside them)
# and CPU_REF (default 30), so a later call can finish the sizes one missed.
set -uo pipefail
cd "$(dirname "$0")"
export PYTHONUNBUFFERED=1 BENCH_AUTOSAVE=1 MUJOCO_GL=${MUJOCO_GL:-disable}
MODE=${1:-full}
PY=${PYTHON:-python}
BUDGET=${BENCH_BUDGET:-540}
if [ "$MODE" = quick ]; then
  export BENCH_RESULTS=${BENCH_RESULTS:-/tmp/vtcm-bench-quick}
fi
RES=${BENCH_RESULTS:-$PWD/results}
export BENCH_RESULTS=$RES
LOGS=$RES/logs
mkdir -p "$LOGS"
STAMP=$(mktemp)  # files newer than this were written by this run
start=$SECONDS

collect() {  # copy this run's results and logs to $OUT (what comes back from the device)
  [ -n "${OUT:-}" ] || return 0
  mkdir -p "$OUT/results/logs"
  find "$RES" -maxdepth 1 -type f -newer "$STAMP" -exec cp -f {} "$OUT/results/" \;
  cp -f "$LOGS"/*.txt "$OUT/results/logs/" 2>/dev/null || true
}

step() {  # step CAP_S NAME SCRIPT ARGS...
  local cap=$1 name=$2
  shift 2
  local left=$((BUDGET - (SECONDS - start)))
  if [ "$left" -lt 20 ]; then
    echo "!!! $name skipped: ${left} s left" | tee -a "$LOGS/summary.txt"
    return
  fi
  local t=$((cap < left ? cap : left))
  echo "=== [$((SECONDS - start)) s] $name (timeout ${t} s): $*"
  timeout --kill-after=10 "$t" "$PY" "$@" > "$LOGS/$name.txt" 2>&1
  local rc=$?
  tail -n 40 "$LOGS/$name.txt"
  echo "$name: rc=$rc, $((SECONDS - start)) s elapsed" | tee -a "$LOGS/summary.txt"
  collect
}

{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || true
  "$PY" -c "import jax; print(jax.devices(), jax.__version__)"; } > "$LOGS/device.txt" 2>&1
cat "$LOGS/device.txt"

if [ "$MODE" = quick ]; then
  step 120 reestimate bench_reestimate.py --sizes 1,2 --unique 2 --steps 10 \
    --ref-interactions 1 --repeats 1
  step 90 roofline roofline.py --quick
  step 60 filter bench_filter.py --sizes 1,2 --steps 10 --ref-interactions 1 --repeats 1
  step 60 shape bench_shape.py --sizes 2 --pool 2 --ref-clouds 1 --repeats 1
  step 60 sweep sweep.py --batch 1,2 --sigma 10,20 --points 256,512 --base 2,20,512 \
    --steps 3 --repeats 1
  step 60 ukf bench_ukf.py --sizes 1,2 --steps 5 --ref-steps 1 --repeats 1
  step 120 sim bench_sim.py --quick --repeats 1
  step 240 sim_robot bench_sim.py --robot --quick --repeats 1 --cpu-ref 2
elif [ "$MODE" = cross ]; then
  # each set's scenes are prepared once (the first model) and cached for the second; what
  # comes back (at most 8 files): the JSONs (tables: cross_modal.py's table()) and one log
  BACK=${OUT:-}
  OUT=
  for set in ${CM_SETS:-household paper30}; do
    for model in ${CM_MODELS:-robust-mean calibrated}; do
      step 480 "cross_${model}_${set}" cross_modal.py --cm-gp "$model" --sets "$set" \
        --seeds "${CM_SEEDS:-0,1,2,3,4}" --cache "${CM_CACHE:-$RES/cross_cache}" --out "$RES/cross_tmp"
      f="$RES/cross_modal_${model}_${set}-gpu.json"
      [ -f "$RES/cross_tmp/cross_modal.json" ] && mv -f "$RES/cross_tmp/cross_modal.json" "$f"
      [ -n "$BACK" ] && [ -f "$f" ] && cp -f "$f" "$BACK/"
      [ -n "$BACK" ] && cat "$LOGS"/*.txt > "$BACK/cross_logs.txt"
    done
  done
else
  # part 1 (or full): the end-to-end re-estimation figures first
  if [ "$MODE" = full ] || [ "$MODE" = 1 ]; then
    # 1. batch re-estimation at 1,000/100/1 + the NumPy filter on 1 interaction (host CPU)
    step 250 reestimate bench_reestimate.py --sizes 1000,100,1 --chunk 256 --ref-interactions 1 \
      --repeats 2
    # 2. `vtcm estimate` as fresh processes on 1,000 logs, cold and warm compile cache
    step 160 estimate_cli bench_estimate_cli.py --logs 1000 --chunk 256
    # 3. EMS shape fit at 1,024 clouds, SciPy EMS on 2 of them
    step 90 shape bench_shape.py --sizes 1024 --ref-clouds 2 --repeats 2
    # 4. roofline: measured bandwidth / scatter limits and each kernel's fraction
    step 110 roofline roofline.py
  fi
  if [ "$MODE" = full ] || [ "$MODE" = 2 ]; then
    # 5. MJX robot pushes with device images at 30/1000, the CPU MuJoCo robot on 30 beside
    step 500 sim_robot bench_sim.py --robot --sizes "${ROBOT_SIZES:-30,1000}" --repeats 1 \
      --cpu-ref "${CPU_REF:-30}"
  fi
  if [ "$MODE" = full ] || [ "$MODE" = 3 ]; then
    # 6. MJX free-pusher pushes with device images at 1/30/1000
    step 200 sim bench_sim.py --sizes 1,30,1000 --repeats 1
    # 7. dual filter 1/100/1000 + the NumPy filter on 1 interaction
    step 80 filter bench_filter.py --sizes 1,100,1000 --ref-interactions 1
    # 8. sweep over B, C, N (filter + render)
    step 130 sweep sweep.py --gpu-sizes
    # 9. UKF pose filter vs filterpy
    step 50 ukf bench_ukf.py --sizes 1,100,1000 --ref-steps 2
  fi
fi
echo "=== done in $((SECONDS - start)) s; results in $RES"
collect
rm -f "$STAMP"
