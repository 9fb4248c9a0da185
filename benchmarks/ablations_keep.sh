#!/bin/bash
# Copies an ablation run's tables, SGBM reference and each row's result.json (not its
# checkpoints) into a results folder: benchmarks/ablations_keep.sh runs/ablations benchmarks/results/ablations_cpu
set -e
OUT=$1; RES=$2
mkdir -p "$RES/rows"
cp "$OUT"/table_*.json "$OUT"/table_*.md "$OUT"/table_*.png "$OUT/sgbm.json" "$RES/" 2>/dev/null || true
for d in "$OUT"/rows/*/; do
  id=$(basename "$d")
  [ -f "$d/result.json" ] && mkdir -p "$RES/rows/$id" && cp "$d/result.json" "$RES/rows/$id/"
done
echo "kept $(ls "$RES/rows" | wc -l) rows in $RES"
