#!/bin/bash
# CPU-scale ablation tables (issue 8): the demo recipe's own budget (480 steps) per row.
# Resumable: rerun the same script; finished rows are skipped (results in runs/ablations/).
cd "$(dirname "$0")/.."
A=".venv/bin/python -m stereodiff_jax.ablations --recipe configs/small.py --out runs/ablations"
$A --table pyramid --seeds 0 && \
$A --table refinement --seeds 0,1 && \
$A --table steps --seeds 0 && \
$A --table sap --seeds 0 && \
$A --table attention --seeds 0
