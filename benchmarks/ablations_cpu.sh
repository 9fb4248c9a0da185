#!/bin/bash
# CPU-scale ablation tables: every row of the paper's four tables on the CPU
# recipe (configs/small.py) at 240 training steps per row (half the demo budget), seeds 0
# and 1 for the refinement table. About 13 minutes per row with a U-Net (3.3 s per step
# in a lane), 7 with none.
# Two lanes, one per core (measured: two single-core processes train 1.12x the steps per
# second of one two-thread process on this machine).
# Resumable: rerun the same script. Finished rows are skipped: their results are committed
# under benchmarks/results/ablations_cpu/rows/ and copied into $OUT first (checkpoints are
# not committed: a row that had not finished restarts). At the end the tables and every
# row's result.json are copied back to benchmarks/results/ablations_cpu/.
cd "$(dirname "$0")/.."
STEPS=${STEPS:-240}
OUT=${OUT:-runs/ablations}
RES=benchmarks/results/ablations_cpu
A=".venv/bin/python -u -m stereodiff_jax.cli.ablations --recipe configs/small.py --out $OUT --train_steps $STEPS"
mkdir -p "$OUT/rows"
[ -d "$RES/rows" ] && cp -rn "$RES/rows/." "$OUT/rows/"
[ -f "$RES/sgbm.json" ] && cp -n "$RES/sgbm.json" "$OUT/"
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
# Every row is cached now: write the complete tables, then keep them with the row results.
$A --table refinement --seeds 0,1 && $A --table steps --seeds 0 && \
$A --table pyramid --seeds 0 && $A --table sap --seeds 0 && $A --table attention --seeds 0 && \
benchmarks/ablations_keep.sh "$OUT" "$RES"
