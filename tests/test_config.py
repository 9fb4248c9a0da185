"""Config files and options removed from the code: what still reads and what is refused."""

import json
import os

import pytest

from stereodiff_jax.config import REMOVED_OPTIONS, drop_removed_options, load_config
from stereodiff_jax.train.weights import load_weights

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_removed_options_read_at_the_kept_value_and_are_refused_at_another():
    old = {"model": {"max_disp": 64, "cond_warp": False, "target": "disparity",
                     "residual_scale": 8.0},
           "diffusion": {"train_perturb": [1.0, 2, 2.0], "train_sampler_chain": False},
           "train": {"refine_stage_steps": 0, "batch_size": 2}}
    kept = drop_removed_options(old, "old.json")
    assert kept == {"model": {"max_disp": 64}, "diffusion": {}, "train": {"batch_size": 2}}
    assert "cond_warp" in old["model"]  # the input is not changed
    for (section, field), value in [(("model", "cond_warp"), True),
                                    (("model", "target"), "residual"),
                                    (("train", "refine_stage_steps"), 100),
                                    (("diffusion", "train_sampler_index_fraction"), 0.5)]:
        bad = {section: {field: value}}
        with pytest.raises(ValueError, match=rf"old\.json: {section}\.{field} = .* removed"):
            drop_removed_options(bad, "old.json")
    with pytest.raises(ValueError, match="fine_stage = True .* commit 5200a88 is the last"):
        drop_removed_options({"model": {"fine_stage": True}}, "old.json")
    with pytest.raises(ValueError, match="natural_plain_background = 0.5 .* commit 64b2e25"):
        drop_removed_options({"data": {"natural_plain_background": 0.5}}, "old.json")
    with pytest.raises(ValueError, match="natural_plain_objects = 0.5 .* commit 64b2e25"):
        drop_removed_options({"data": {"natural_plain_objects": 0.5}}, "old.json")
    assert drop_removed_options({"data": {"natural_plain_background": 0.0}}, "old.json") == {
        "data": {}}
    # no option that is still in the default config is on the removed list
    defaults = load_config(os.path.join(REPO, "configs", "default.py"))
    assert not [k for k in REMOVED_OPTIONS if k[1] in defaults[k[0]]]


def test_a_weights_folder_and_a_config_file_that_name_removed_options(tmp_path):
    # weights written before the removal (their config.json has every option) load
    with open(os.path.join(REPO, "weights", "small_synthetic", "config.json")) as f:
        saved = json.load(f)
    assert saved["model"]["cond_warp"] is False and "train_sampler_chain" in saved["diffusion"]
    _, config = load_weights(os.path.join(REPO, "weights", "small_synthetic"))
    assert "cond_warp" not in config.model
    # a user's config file that sets a removed option at its kept value reads, else refused
    cfg = tmp_path / "mine.py"
    cfg.write_text("from configs import smoke\n\ndef get_config():\n    c = smoke.get_config()\n"
                   "    c.model.cond_warp = False\n    return c\n")
    assert "cond_warp" not in load_config(str(cfg)).model
    cfg.write_text(cfg.read_text().replace("cond_warp = False", "cond_warp = True"))
    with pytest.raises(ValueError, match="mine.py: model.cond_warp = True is an option"):
        load_config(str(cfg))


def test_a_run_config_is_parsed_once_into_typed_settings():
    """parse_run: every piece the training loop reads, typed and checked; a wrong value is
    refused by its field's name before anything is built."""
    from stereodiff_jax.config import parse_run
    from stereodiff_jax.models.stereodiffuer import ModelConfig

    c = load_config(os.path.join(REPO, "configs", "small_natural.py"))
    run = parse_run(c)
    assert isinstance(run.model, ModelConfig) and run.step.model == run.model
    assert run.model.max_disp == c.model.max_disp and run.loop.crop_size == tuple(c.train.crop_size)
    assert run.loop.batch_size == c.train.batch_size and run.loop.seed == c.seed
    assert run.optimizer.learning_rate == c.train.learning_rate
    assert len(run.sampler.indices) == c.diffusion.num_steps
    assert run.loop.augment is not None and run.loop.augment.color == c.data.aug_color
    hash(run.step), hash(run.sampler), hash(run.optimizer)  # static jit arguments
    for field, value, message in (("train.trainable", "some", "train.trainable"),
                                  ("data.photometric", -1.0, "data.photometric"),
                                  ("data.scene_reuse", 0, "data.scene_reuse"),
                                  ("train.refine_lr_scale", -0.5, "train.refine_lr_scale"),
                                  ("train.lr_schedule", "linear", "train.lr_schedule"),
                                  ("diffusion.start", "zeros", "diffusion.start")):
        bad = c.copy_and_resolve_references()
        section, name = field.split(".")
        bad[section][name] = value
        with pytest.raises(ValueError, match=message):
            parse_run(bad)


def test_averaged_weights_are_the_weighted_mean_and_other_networks_are_refused(tmp_path):
    """`cli.weights --average`: every array is the fractions' mean of the folders'; a folder
    of another network (here another D) is refused, naming the field."""
    import numpy as np

    from stereodiff_jax.cli import weights as weights_cli
    from stereodiff_jax.train.weights import save_weights

    src = os.path.join(REPO, "weights", "small_synthetic")
    variables, config = load_weights(src)
    tripled = {k: _scaled(variables.get(k, {}), 3.0) for k in ("params", "batch_stats")}
    save_weights(tripled, config, str(tmp_path / "b"))
    weights_cli.main(["--average", f"{src},{tmp_path / 'b'}", "--fractions", "0.75,0.25",
                      "--out", str(tmp_path / "mean")])
    mean, mean_cfg = load_weights(str(tmp_path / "mean"))
    assert mean_cfg.to_dict() == config.to_dict()
    import jax

    for a, m in zip(jax.tree_util.tree_leaves(variables), jax.tree_util.tree_leaves(mean)):
        np.testing.assert_allclose(m, 1.5 * np.asarray(a), rtol=1e-6, atol=1e-7)  # .75 + .25 * 3
    with open(tmp_path / "mean" / "info.json") as f:
        assert json.load(f)["fractions"] == [0.75, 0.25]
    other = config.copy_and_resolve_references()
    other.model.max_disp = 128
    save_weights(variables, other, str(tmp_path / "c"))
    from stereodiff_jax.train.checkpoint import average_weights

    with pytest.raises(ValueError, match="model.max_disp"):
        average_weights([src, str(tmp_path / "c")])
    with pytest.raises(ValueError, match="summing to 1"):  # refused before anything loads
        average_weights([src, str(tmp_path / "b")], [0.5, 0.6])


def _scaled(tree, f):
    import jax
    import numpy as np

    return jax.tree_util.tree_map(lambda x: (np.asarray(x) * f).astype(np.asarray(x).dtype), tree)
