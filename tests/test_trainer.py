"""Training runs: resume after a kill, refusing other configs, NaN stop, 1 vs 2 devices."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from stereodiff_jax import training
from stereodiff_jax.checkpoint import Checkpointer, ConfigMismatchError, restore_variables
from stereodiff_jax.config_utils import load_config
from stereodiff_jax.trainer import TrainingDiverged, train

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMON = ["--config.train.num_steps=6", "--config.train.checkpoint_every_steps=2",
          "--config.train.log_every_steps=2", "--config.data.val_size=0"]


def _train_cli(workdir, *extra):
    env = dict(os.environ, JAX_DISABLE_MOST_OPTIMIZATIONS="1", TF_CPP_MIN_LOG_LEVEL="3")
    return subprocess.run(
        [sys.executable, os.path.join(REPO, "train.py"), f"--config={REPO}/configs/smoke.py",
         f"--workdir={workdir}", *COMMON, *extra],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    full = _train_cli(base / "full")
    assert full.returncode == 0, full.stderr[-3000:]
    crashed = _train_cli(base / "killed", "--crash_after_step=4")
    assert crashed.returncode == 17, crashed.stderr[-3000:]  # died abruptly after step 4
    steps_at_kill = Checkpointer(str(base / "killed" / "checkpoints"), async_save=False).all_steps()
    resumed = _train_cli(base / "killed")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    return base, steps_at_kill, resumed.stdout + resumed.stderr


def test_killed_run_resumes_to_the_same_parameters(runs):
    base, steps_at_kill, log = runs
    assert steps_at_kill and max(steps_at_kill) < 6  # the kill really was in the middle
    assert "resuming from" in log
    va, ca = restore_variables(str(base / "full"))
    vb, cb = restore_variables(str(base / "killed"))
    assert ca.to_dict() == cb.to_dict()
    la, lb = jax.tree_util.tree_leaves(va), jax.tree_util.tree_leaves(vb)
    assert len(la) == len(lb)
    for a, b in zip(la, lb):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    lines = (base / "full" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 3 and '"loss"' in lines[0] and '"pairs_per_s"' in lines[0]


def test_checkpoint_from_another_config_is_refused(runs):
    base, _, _ = runs
    config = load_config(os.path.join(REPO, "configs", "smoke.py"))
    config.model.gamma_channels = 4
    config.train.num_steps = 8
    config.train.batch_size = 2  # two simulated devices in this process
    with pytest.raises(ConfigMismatchError, match=r"model\.gamma_channels: checkpoint 8 != config 4"):
        train(config, str(base / "full"), progress=False)


def test_non_finite_loss_stops_without_saving(tmp_path):
    config = load_config(os.path.join(REPO, "configs", "smoke.py"))
    config.train.learning_rate = 1e18  # diverges after the first update
    config.train.batch_size = 2  # two simulated devices in this process
    config.train.num_steps = 6
    config.train.log_every_steps = 1
    config.train.checkpoint_every_steps = 1
    config.data.val_size = 0
    with pytest.raises(TrainingDiverged, match="non-finite loss"):
        train(config, str(tmp_path), progress=False)
    ck = Checkpointer(str(tmp_path / "checkpoints"), async_save=False)
    steps = ck.all_steps()
    assert steps and max(steps) < 6
    variables, _ = restore_variables(str(tmp_path))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(variables))


def test_one_and_two_devices_give_the_same_loss_and_gradients():
    assert len(jax.devices()) == 2  # conftest sets two simulated CPU devices
    config = load_config(os.path.join(REPO, "configs", "smoke.py"))
    config.train.batch_size = 2
    settings = training.StepSettings.from_config(config)
    state = training.create_train_state(config, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batch = {"left": rng.integers(0, 256, (2, 64, 128, 3), dtype=np.uint8),
             "right": rng.integers(0, 256, (2, 64, 128, 3), dtype=np.uint8),
             "disp": rng.uniform(1, 40, (2, 64, 128)).astype(np.float32),
             "valid": np.ones((2, 64, 128), bool)}

    def loss_and_grad(params, stats, batch):
        return jax.value_and_grad(training.compute_loss, has_aux=True)(
            params, stats, batch, jax.random.PRNGKey(1), settings)

    (l1, (m1, s1)), g1 = jax.jit(loss_and_grad)(state.params, state.batch_stats, batch)
    mesh = Mesh(np.array(jax.devices()), ("data",))
    repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    sharded = {k: jax.device_put(v, data) for k, v in batch.items()}
    (l2, (m2, s2)), g2 = jax.jit(loss_and_grad, in_shardings=(repl, repl, data),
                                 out_shardings=repl)(
        jax.device_put(state.params, repl), jax.device_put(state.batch_stats, repl), sharded)
    assert float(l1) == pytest.approx(float(l2), rel=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        scale = float(jnp.max(jnp.abs(a))) + 1e-6
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4 * scale, rtol=1e-4)
    for a, b in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_shipped_weights_round_trip_and_diagnose(runs, tmp_path):
    """Inference weights exported from a checkpoint load with restore_variables (same
    arrays), run evaluate.py --diagnose, and a mismatched file is refused by name."""
    sys.path.insert(0, REPO)
    import evaluate

    from stereodiff_jax import weights

    base, _, _ = runs
    out = tmp_path / "w"
    weights.main(["--checkpoint", str(base / "full"), "--out", str(out), "--info", "data=smoke"])
    v_ck, c_ck = restore_variables(str(base / "full"))
    v_w, c_w = restore_variables(str(out))
    assert c_w.to_dict() == c_ck.to_dict()
    for a, b in zip(jax.tree_util.tree_leaves(v_ck), jax.tree_util.tree_leaves(v_w)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with open(out / "info.json") as f:
        info = __import__("json").load(f)
    assert info["step"] == 6 and info["data"] == "smoke" and info["num_parameters"] > 0

    full = evaluate.main(["--checkpoint", str(out), "--dataset", "synthetic", "--max_pairs", "1",
                          "--steps", "2", "--diagnose", "--num_figures", "0", "--no_sgbm",
                          "--out", str(tmp_path / "eval")])
    d = full["synthetic"]["diagnostics"]
    assert [t["index"] for t in d["trajectory_epe"]] == [800, 0]
    assert d["trajectory_epe"][-1]["epe"] == pytest.approx(d["epe"]["refined"]["all"], rel=1e-5)
    assert d["epe"]["refined"]["all"] == pytest.approx(full["synthetic"]["refined"]["epe"],
                                                       rel=1e-4)
    for t in d["teacher_forced_epe"] + d["sensitivity_y_px"]:
        assert np.isfinite(list(t.values())).all()
    assert (tmp_path / "eval" / "report.md").read_text().count("diagnostics") == 1

    data = dict(np.load(out / "variables.npz"))
    name = sorted(data)[0]
    data.pop(name)
    np.savez(out / "variables.npz", **data)
    with pytest.raises(ValueError, match="missing"):
        restore_variables(str(out))


def test_learning_curve_script_writes_and_resumes(tmp_path):
    env = dict(os.environ, JAX_DISABLE_MOST_OPTIMIZATIONS="1", TF_CPP_MIN_LOG_LEVEL="3")
    cmd = [sys.executable, os.path.join(REPO, "benchmarks", "learning_curve.py"),
           "--config", f"{REPO}/configs/smoke.py", "--minutes", "5", "--eval_every_minutes", "5",
           "--workdir", str(tmp_path / "run"), "--out", str(tmp_path / "curve"),
           "--eval_pairs", "1", "--datasets", "synthetic",
           "--set", "train.num_steps=3", "--set", "train.checkpoint_every_steps=1"]
    first = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    import json

    with open(tmp_path / "curve.json") as f:
        curve = json.load(f)
    # one record after the first step (the untrained model) and one at the end
    assert [r["step"] for r in curve["records"]] == [1, 3]
    rec = curve["records"][-1]["synthetic"]
    assert rec["initial"]["all_epe"] > 0 and "edge_epe" in rec["refined"]
    assert curve["sgbm"]["synthetic"]["all_epe"] > 0
    assert os.path.getsize(tmp_path / "curve.png") > 1000
    again = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    with open(tmp_path / "curve.json") as f:
        assert [r["step"] for r in json.load(f)["records"]] == [1, 3]
