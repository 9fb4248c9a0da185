"""Evaluate a checkpoint or predict your own pair (the same tool as `stereodiff-evaluate`);
see stereodiff_jax/cli/evaluate.py.

    python evaluate.py --checkpoint weights/small_synthetic --left L.png --right R.png --out DIR
"""

from stereodiff_jax.cli.evaluate import main, run  # noqa: F401  (evaluate.main stays importable)

if __name__ == "__main__":
    run()
