#!/bin/bash
# CPU-scale ablation tables (issue 8): every row of the paper's four tables on the CPU
# recipe (configs/small.py) at 240 training steps per row (half the demo budget, so all 19
# runs fit one 3-hour session on 2 cores), seeds 0 and 1 for the refinement table.
# Two lanes, one per core (measured: two single-core processes train 1.12x the steps per
# second of one two-thread process on this machine). Resumable: rerun the same script;
# finished rows are skipped, unfinished ones resume (results in runs/ablations/).
cd "$(dirname "$0")/.."
STEPS=${STEPS:-240}
OUT=${OUT:-runs/ablations}
A=".venv/bin/python -u -m stereodiff_jax.ablations --recipe configs/small.py --out $OUT --train_steps $STEPS"
mkdir -p "$OUT"
lane_a() {
  $A --table refinement --seeds 0 && $A --table steps --seeds 0 && \
  $A --table pyramid --seeds 0 && $A --table sap --seeds 0
}
lane_b() {
  # waits for lane A's SGBM reference (sgbm.json), so that only one process writes it
  while [ ! -f "$OUT/sgbm.json" ]; do sleep 10; done
  $A --table refinement --seeds 1 && $A --table attention --seeds 0 --only se,cbam,gc,nonlocal
}
taskset -c 0 bash -c "$(declare -f lane_a); A='$A'; lane_a" > "$OUT/lane_a.log" 2>&1 &
PA=$!
taskset -c 1 bash -c "$(declare -f lane_b); A='$A'; OUT='$OUT'; lane_b" > "$OUT/lane_b.log" 2>&1 &
PB=$!
wait $PA; RA=$?; wait $PB; RB=$?
[ $RA -eq 0 ] && [ $RB -eq 0 ] || { echo "a lane failed (a=$RA b=$RB); see $OUT/lane_*.log"; exit 1; }
# Every row is cached now: write the complete tables.
$A --table refinement --seeds 0,1 && $A --table steps --seeds 0 && \
$A --table pyramid --seeds 0 && $A --table sap --seeds 0 && $A --table attention --seeds 0
