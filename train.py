"""Train StereoDiffuer (the same tool as `stereodiff-train`); see stereodiff_jax/cli/train.py.

    python train.py --config configs/small.py --workdir runs/small
"""

from stereodiff_jax.cli.train import run

if __name__ == "__main__":
    run()
