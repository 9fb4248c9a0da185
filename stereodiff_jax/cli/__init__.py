"""Command-line tools: `stereodiff-train` / `train.py` and `stereodiff-evaluate` / `evaluate.py`."""
