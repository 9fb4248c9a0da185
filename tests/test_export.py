"""jax.export of predict: a fresh process without our model code gives predict's output."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from conftest import MACHINERY, smoke_config_with
from stereodiff_jax import export, inference

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
H, W = 50, 100  # pads to 64 x 128, as the any-size test's pair: one predict program for both

LOADER = r"""
import json, sys
import numpy as np
from stereodiff_jax import export
run = export.load(sys.argv[1])
data = np.load(sys.argv[2])
left, right = data["left"], data["right"]
one = run(left[None], right[None])
two = run(np.stack([left, left[::-1]]), np.stack([right, right[::-1]]))
np.savez(sys.argv[3], refined=one[0], initial=one[1], confidence=one[2],
         refined2=two[0], initial2=two[1], confidence2=two[2])
print(json.dumps({"models_imported": any(m.startswith("stereodiff_jax.models") for m in sys.modules),
                  "flax_imported": "flax" in sys.modules}))
"""


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    # the export's plumbing does not depend on the network: conftest.MACHINERY's smaller one
    config = smoke_config_with(MACHINERY)
    variables = inference.init_variables(config, jax.random.PRNGKey(0))
    # the U-Net's last conv starts at zero (refined = initial); make the sampler matter
    rng = np.random.default_rng(0)
    variables = jax.tree_util.tree_map(
        lambda a: a + 0.05 * rng.standard_normal(a.shape).astype(a.dtype)
        if not np.any(np.asarray(a)) else a, variables)
    tex = rng.integers(0, 256, (H, W + 16, 3), np.uint8)
    left, right = tex[:, 8:W + 8].copy(), tex[:, 16:W + 16].copy()
    path = str(tmp_path_factory.mktemp("export") / "smoke.jaxexport")
    exp, weights, meta = export.export_predict(variables, config, H, W, 2,
                                               platforms=("cpu", "cuda"))
    export.save(exp, weights, meta, path)
    return config, variables, left, right, path


def test_exported_predict_in_a_fresh_process_equals_predict(exported, tmp_path):
    config, variables, left, right, path = exported
    pred = inference.predict(variables, left, right, config=config, num_steps=2)
    flipped = inference.predict(variables, left[::-1].copy(), right[::-1].copy(), config=config,
                                num_steps=2)
    assert np.abs(pred.refined - pred.initial).max() > 1e-3  # the sampler does something
    np.savez(tmp_path / "pair.npz", left=left, right=right)
    r = subprocess.run([sys.executable, "-c", LOADER, path, str(tmp_path / "pair.npz"),
                        str(tmp_path / "out.npz")], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3",
                                                    JAX_DISABLE_MOST_OPTIMIZATIONS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    flags = json.loads(r.stdout.strip().splitlines()[-1])
    assert flags == {"models_imported": False, "flax_imported": False}
    out = np.load(tmp_path / "out.npz")
    for name in ("refined", "initial", "confidence"):
        assert out[name].shape == (1, H, W) and out[name + "2"].shape == (2, H, W)
        np.testing.assert_allclose(out[name][0], getattr(pred, name), atol=1e-5, rtol=0)
        # a batch of two runs other conv kernels than a batch of one: float32 round-off
        # (measured up to 1e-4 px on maps of 0-64 px)
        np.testing.assert_allclose(out[name + "2"][0], getattr(pred, name), atol=5e-4, rtol=0)
        np.testing.assert_allclose(out[name + "2"][1], getattr(flipped, name), atol=5e-4,
                                   rtol=0)


def test_metadata_and_input_errors(exported):
    config, _, left, right, path = exported
    with open(path + ".json") as f:
        meta = json.load(f)
    assert meta == export.read_metadata(path)
    assert (meta["padded_height"], meta["padded_width"]) == (64, 128)
    assert meta["num_steps"] == 2 and meta["indices"] == [0, 800]
    assert meta["platforms"] == ["cpu", "cuda"] and meta["jax_version"] == jax.__version__
    assert meta["eval_seed"] == int(config.diffusion.eval_seed)
    run = export.load(path)
    assert set(run.exported.platforms) == {"cpu", "cuda"}
    with pytest.raises(ValueError, match=r"left must be uint8 \[B, H, W, 3\], got dtype float32"):
        run(left[None].astype(np.float32), right[None])
    with pytest.raises(ValueError, match=r"got shape \(50, 100, 3\)"):
        run(left, right)
    with pytest.raises(ValueError, match=r"pad to 128 x 64 .* got 200 x 50.*--height 50 "
                                         r"--width 200"):
        big = np.zeros((1, 50, 200, 3), np.uint8)
        run(big, big)
    os.rename(path + ".json", path + ".bak")
    try:
        with pytest.raises(FileNotFoundError, match="JSON is missing"):
            export.load(path)
    finally:
        os.rename(path + ".bak", path + ".json")


def test_any_size_export_runs_other_sizes(exported, tmp_path):
    """Without --height / --width the spatial size is symbolic too: one artifact, any pair
    (a shape-generic program: equal to predict to float32 round-off, ~1e-4 px)."""
    config, variables, _, _, _ = exported
    exp, weights, meta = export.export_predict(variables, config, None, None, 2)
    assert meta["any_size"] and meta["padded_height"] is None
    path = str(tmp_path / "any.jaxexport")
    export.save(exp, weights, meta, path)
    run = export.load(path)
    rng = np.random.default_rng(5)
    tex = rng.integers(0, 256, (40, 90 + 8, 3), np.uint8)  # pads to 64 x 128
    left, right = tex[:, 4:94].copy(), tex[:, 8:98].copy()
    pred = inference.predict(variables, left, right, config=config, num_steps=2)
    refined, initial, conf = run(left[None], right[None])
    np.testing.assert_allclose(refined[0], pred.refined, atol=5e-4, rtol=0)
    np.testing.assert_allclose(initial[0], pred.initial, atol=5e-4, rtol=0)
    with pytest.raises(ValueError, match="give both height and width"):
        export.export_predict(variables, config, 64, None, 2)
