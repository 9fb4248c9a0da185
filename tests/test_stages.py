"""train.refine_stage_steps: a joint stage, then a fresh refinement on the held stereo part."""

import os

import jax
import numpy as np
import pytest

from stereodiff_jax.checkpoint import restore_variables
from stereodiff_jax.config_utils import load_config
from stereodiff_jax.train_loop import STAGE1_DIR, stage_configs, train_stages

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _smoke():
    return load_config(os.path.join(REPO, "configs", "smoke.py"))


def test_stage_configs_split_the_run_and_refuse_what_cannot_be_split(tmp_path):
    c = _smoke()
    assert stage_configs(c, str(tmp_path)) == [(c, str(tmp_path))]
    c.train.refine_stage_steps = 7
    (a, wa), (b, wb) = stage_configs(c, str(tmp_path))
    assert wa == os.path.join(str(tmp_path), STAGE1_DIR) and wb == str(tmp_path)
    assert a.train.refine_stage_steps == 0 and b.train.refine_stage_steps == 0
    assert a.train.num_steps == c.train.num_steps and a.train.init_from == ""
    assert b.train.num_steps == 7 and b.train.init_from == wa
    assert tuple(b.train.init_fresh) == ("unet",) and b.train.trainable == "refinement"
    assert a.model.to_dict() == b.model.to_dict() == c.model.to_dict()
    c.model.refinement = "cnn"
    assert tuple(stage_configs(c, str(tmp_path))[1][0].train.init_fresh) == ("refiner",)
    c.model.refinement = "none"
    with pytest.raises(ValueError, match="needs a refinement operator"):
        stage_configs(c, str(tmp_path))
    c.model.refinement = "diffusion"
    c.train.init_from = "/somewhere"
    with pytest.raises(ValueError, match="cannot be combined with train.init_from"):
        stage_configs(c, str(tmp_path))
    c.train.init_from = ""
    os.makedirs(tmp_path / "checkpoints")  # a one-stage run's folder is not taken for stage 2
    with pytest.raises(ValueError, match="holds a one-stage run's checkpoints"):
        train_stages(c, str(tmp_path), progress=False)
    c.train.refine_stage_steps = -1
    with pytest.raises(ValueError, match=">= 0"):
        stage_configs(c, str(tmp_path))


def test_two_stages_train_a_fresh_unet_on_the_stage1_stereo_part(tmp_path, lean_smoke):
    c = lean_smoke()  # what is held and what trains does not depend on the pyramid
    c.train.num_steps = 3  # (the smoke config warms up over 2 steps)
    c.train.batch_size = 2  # conftest gives two CPU devices
    c.train.refine_stage_steps = 2  # stage 2's warm-up shrinks to fit its 2 steps
    result = train_stages(c, str(tmp_path), progress=False)
    assert result.step == 2
    first, _ = restore_variables(os.path.join(str(tmp_path), STAGE1_DIR))
    final, saved = restore_variables(str(tmp_path))
    assert saved.train.trainable == "refinement"
    for name in final["params"]:
        pairs = list(zip(jax.tree_util.tree_leaves(final["params"][name]),
                         jax.tree_util.tree_leaves(first["params"][name])))
        if name in ("features", "gamma0"):
            # the stereo part is stage 1's (the EMA d e + (1 - d) p with e = p: up to rounding)
            for x, y in pairs:
                np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7,
                                           err_msg=name)
        elif name == "unet":  # a fresh U-Net, trained for two steps
            assert max(float(np.abs(np.asarray(x) - np.asarray(y)).max()) for x, y in pairs) > 1e-3
    # running again resumes both stages at their ends: nothing more is trained
    again = train_stages(c, str(tmp_path), progress=False)
    assert again.step == 2
