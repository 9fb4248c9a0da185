"""Pieces the benchmark scripts share: writing a result as OUT.json + OUT.md, and a random
training batch of a run's crop size. (Run as `python benchmarks/NAME.py`, a script finds
this module beside it.)"""

from __future__ import annotations

import json
import os


def write_outputs(out: str, record: dict, md: str) -> None:
    """Writes `record` to OUT.json and `md` to OUT.md, making OUT's folder if needed."""
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out + ".json", "w") as f:
        json.dump(record, f, indent=1)
    with open(out + ".md", "w") as f:
        f.write(md)


def random_train_batch(run, disp_high: float, rng=None) -> dict:
    """A training batch of uniform noise images at `run`'s batch and crop size, disparities
    uniform in [1, disp_high), every pixel valid (for timing a step, not for learning);
    drawn from `rng` (a NumPy Generator; seed 0 when None)."""
    import numpy as np

    h, w = run.loop.crop_size
    B = run.loop.batch_size
    rng = np.random.default_rng(0) if rng is None else rng
    return {"left": rng.integers(0, 256, (B, h, w, 3)).astype(np.uint8),
            "right": rng.integers(0, 256, (B, h, w, 3)).astype(np.uint8),
            "disp": rng.uniform(1, disp_high, (B, h, w)).astype(np.float32),
            "valid": np.ones((B, h, w), bool)}
