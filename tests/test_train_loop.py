"""Training runs: resume after a kill, refusing other configs, NaN stop, 1 vs 2 devices."""

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from conftest import MACHINERY
from stereodiff_jax.train import step as step_lib
from stereodiff_jax.train.checkpoint import (
    Checkpointer,
    CheckpointReadError,
    ConfigMismatchError,
    restore_variables,
)
from stereodiff_jax.config import load_config
from stereodiff_jax.train.loop import train

# orbax's async reader leaves coroutines behind after a refused or failed read; the garbage
# collector reports them later, in whichever test runs then. Harmless.
pytestmark = [pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning"),
              pytest.mark.filterwarnings("ignore:coroutine '_read_array_index_and_device_put' "
                                         "was never awaited:RuntimeWarning")]

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The loop's mechanics do not depend on the network: the smoke config with
# conftest.MACHINERY's fields, 6 steps of batch 2 on 64 x 64 crops (a third of a 64 x 128
# step's time), a checkpoint every 2.
COMMON = ["--config.train.num_steps=6", "--config.train.checkpoint_every_steps=2",
          "--config.train.log_every_steps=2", "--config.data.val_size=0",
          "--config.train.batch_size=2", "--config.train.crop_size=(64,64)"] + [f"--config.model.{k}={v}"
                                            for k, v in MACHINERY.items()]
TRAIN_TOOL = os.path.join(os.path.dirname(sys.executable), "stereodiff-train")
EVALUATE_TOOL = os.path.join(os.path.dirname(sys.executable), "stereodiff-evaluate")


def _config():
    """The smoke config with COMMON applied, as the subprocesses below see it."""
    from stereodiff_jax.config import apply_overrides, parse_overrides

    config = load_config(os.path.join(REPO, "configs", "smoke.py"))
    apply_overrides(config, parse_overrides([a.removeprefix("--config.") for a in COMMON]))
    return config


def _env(**extra):
    """The subprocesses' environment: the test session's compilation cache and XLA options
    (conftest.py), so a program this process or an earlier subprocess compiled is loaded."""
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    env.pop("STEREODIFF_CRASH_AFTER_STEP", None)
    env.update(extra)
    return env


def _train_cli(workdir, *extra, devices=2, crash_after=None, cwd=REPO):
    """train.py in one process with `devices` simulated CPU devices."""
    env = _env(JAX_NUM_CPU_DEVICES=str(devices))
    if crash_after is not None:
        env["STEREODIFF_CRASH_AFTER_STEP"] = str(crash_after)
    return subprocess.run(
        [sys.executable, os.path.join(REPO, "train.py"), f"--config={REPO}/configs/smoke.py",
         f"--workdir={workdir}", *COMMON, *extra],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train_two_processes(workdir, cwd, crash_after=None, timeout=420):
    """`stereodiff-train --distributed` as two processes of one CPU device each, on
    loopback; both are killed if either fails or the time runs out."""
    port = _free_port()
    env = _env(JAX_NUM_CPU_DEVICES="1")
    if crash_after is not None:
        env["STEREODIFF_CRASH_AFTER_STEP"] = str(crash_after)
    # Output to files, not pipes: a process blocked on a full pipe that nobody reads yet
    # would hold its peer at the next collective.
    logs = [tempfile.TemporaryFile("w+") for _ in range(2)]
    procs = [subprocess.Popen(
        [TRAIN_TOOL, "--config", "smoke", f"--workdir={workdir}", *COMMON, "--distributed",
         f"--coordinator=127.0.0.1:{port}", "--num_processes=2", f"--process_id={i}"],
        cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
        for i, log in enumerate(logs)]
    try:
        for p in procs:
            p.wait(timeout=timeout)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    outs = []
    for log in logs:
        log.seek(0)
        outs.append(log.read())
        log.close()
    return [p.returncode for p in procs], outs


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """One uninterrupted run in this process on its 2 simulated devices (conftest.py): the
    trained model and checkpoints (steps 2, 4, 6) the tests below read."""
    base = tmp_path_factory.mktemp("full")
    train(_config(), str(base), progress=False)
    return base


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """The same run as two processes (one device each), killed after step 4's checkpoint
    save started, with the leftover of an interrupted save added."""
    base = tmp_path_factory.mktemp("multi")
    elsewhere = tmp_path_factory.mktemp("elsewhere")  # the tool finds its configs anywhere
    codes, outs = _train_two_processes(base, elsewhere, crash_after=4)
    ckdir = base / "checkpoints"
    steps_at_kill = sorted(int(n) for n in os.listdir(ckdir) if n.isdigit())
    # a leftover of an interrupted save, to be removed when the run starts again
    (ckdir / "9.orbax-checkpoint-tmp").mkdir(exist_ok=True)
    (ckdir / "9.orbax-checkpoint-tmp" / "partial").write_text("x")
    return base, elsewhere, codes, outs, steps_at_kill


@pytest.fixture(scope="module")
def multi(killed):
    """The killed run resumed on two processes."""
    base, elsewhere, _, _, steps_at_kill = killed
    codes, outs = _train_two_processes(base, elsewhere)
    assert codes == [0, 0], outs[0][-3000:] + outs[1][-3000:]
    return base, steps_at_kill, outs[0]


def test_a_killed_two_process_run_stops_both_and_keeps_a_checkpoint(killed):
    _, _, codes, outs, steps_at_kill = killed
    assert codes[0] == 17, outs[0][-3000:]  # process 0 died abruptly after step 4
    assert codes[1] != 0, outs[1][-3000:]  # and its peer did not go on alone
    assert steps_at_kill and max(steps_at_kill) < 6  # the kill really was in the middle


def test_shared_workdir_is_checked(tmp_path, monkeypatch):
    """A process that cannot see process 0's config.json (no shared filesystem) stops."""
    from jax.experimental import multihost_utils

    from stereodiff_jax.train import loop as train_loop

    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    monkeypatch.setattr(multihost_utils, "sync_global_devices", lambda name: None)
    config = load_config(os.path.join(REPO, "configs", "smoke.py"))
    with pytest.raises(RuntimeError, match="shared by all hosts"):
        train_loop._write_config(str(tmp_path), config, is_main=False)


def test_checkpoint_from_another_config_is_refused(full):
    config = _config()
    config.model.gamma_channels = 4
    config.train.num_steps = 8
    before = (full / "config.json").read_text()
    with pytest.raises(ConfigMismatchError, match=r"model\.gamma_channels: checkpoint 8 != config 4"):
        train(config, str(full), progress=False)
    assert (full / "config.json").read_text() == before  # not overwritten first


def test_two_processes_killed_and_resumed_equal_one_process(full, multi):
    """Two processes, killed after a checkpoint and resumed on two, end with the parameters
    of an uninterrupted single-process run on two devices: same global batches, same steps."""
    base, steps_at_kill, log = multi
    assert "resuming from" in log
    assert not (base / "checkpoints" / "9.orbax-checkpoint-tmp").exists()
    va, ca = restore_variables(str(full))
    vb, cb = restore_variables(str(base))
    assert ca.to_dict() == cb.to_dict()
    la, lb = jax.tree_util.tree_leaves(va), jax.tree_util.tree_leaves(vb)
    assert len(la) == len(lb)
    for a, b in zip(la, lb):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    for run in (full, base):  # steps re-run after the resume are logged once
        lines = (run / "metrics.jsonl").read_text().splitlines()
        assert [json.loads(x)["step"] for x in lines] == [2, 4, 6], run
        assert '"pairs_per_s"' in lines[0] and '"finite": 1.0' in lines[0]
    with open(base / "config.json") as f:
        assert json.load(f)["name"] == "smoke"


def _make_read_only(folder):
    """chmod 555, or (as root, which ignores modes) the immutable attribute; skips when the
    filesystem allows neither."""
    def writable():
        probe = os.path.join(folder, ".probe")
        try:
            with open(probe, "w"):
                pass
        except OSError:
            return False
        os.remove(probe)
        return True

    os.chmod(folder, 0o555)
    if writable():
        subprocess.run(["chattr", "+i", str(folder)], capture_output=True)
        if writable():
            _undo_read_only(folder)
            pytest.skip("cannot make a folder read-only on this filesystem")


def _undo_read_only(folder):
    subprocess.run(["chattr", "-i", str(folder)], capture_output=True)
    os.chmod(folder, 0o755)


def test_failing_save_stops_with_a_clear_error_and_keeps_the_last_checkpoint(full, tmp_path):
    work = tmp_path / "run"
    shutil.copytree(full, work)
    shutil.rmtree(work / "checkpoints" / "6")  # resumes at 4; the save at 6 must fail
    _make_read_only(work / "checkpoints")
    try:  # with other training data: the saved loader position belongs to the old source
        r = _train_cli(work, "--config.data.synthetic_size=15")
    finally:
        _undo_read_only(work / "checkpoints")
    assert r.returncode != 0
    assert "the training data changed since checkpoint 4" in r.stdout, r.stdout[-1500:]
    tail = r.stderr[-1500:]
    assert "CheckpointSaveError" in tail and "could not write checkpoint step 6" in tail, tail
    assert "last complete checkpoint is step 4" in tail, tail
    assert sorted(Checkpointer(str(work / "checkpoints"), read_only=True).all_steps()) == [2, 4]
    v4, _ = restore_variables(str(work))
    vf, _ = restore_variables(str(full / "checkpoints" / "4"))  # a step's folder
    for a, b in zip(jax.tree_util.tree_leaves(v4), jax.tree_util.tree_leaves(vf)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_reading_a_run_logs_no_warnings(full, caplog):
    """Reading a run's weights (evaluate, cli.weights) opens orbax read-only, which logs
    what it turns off at WARNING unless told not to: lines a user takes for errors."""
    import logging

    with caplog.at_level(logging.INFO):
        restore_variables(str(full))
    loud = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert not loud, loud


def test_corrupt_and_empty_checkpoints_name_the_folder_and_step(full, tmp_path):
    work = tmp_path / "run"
    shutil.copytree(full, work)
    state_dir = work / "checkpoints" / "6" / "state"
    files = sorted((p for p in state_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    biggest = files[-1]
    biggest.write_bytes(biggest.read_bytes()[: biggest.stat().st_size // 3])  # truncated
    with pytest.raises(CheckpointReadError, match=r"(?s)checkpoint step 6 in .*run/checkpoints"
                                                  r" cannot be read.*previous step is 4"):
        restore_variables(str(work))
    v, _ = restore_variables(str(work), fallback=True)
    v4, _ = restore_variables(str(full), step=4)
    for a, b in zip(jax.tree_util.tree_leaves(v), jax.tree_util.tree_leaves(v4)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no checkpoint in .*empty"):
        restore_variables(str(tmp_path / "empty"))
    with pytest.raises(FileNotFoundError, match=r"no step 5 .* holds steps \[2, 4, 6\]"):
        restore_variables(str(full), step=5)


def test_evaluate_tool_on_a_trained_step_folder(full, tmp_path):
    """`stereodiff-evaluate --checkpoint <workdir>/checkpoints/6` on one's own pair, from a
    folder that is not the repository."""
    rng = np.random.default_rng(3)
    # 50 x 100 pads to 64 x 128 and the tool predicts with 4 steps, as the round-trip and
    # learning-curve tests below do: one predict program for the three (the session's
    # compilation cache)
    img = rng.integers(0, 256, (50, 100, 3), np.uint8)
    from stereodiff_jax.data import io

    io.write_image(tmp_path / "l.png", img)
    io.write_image(tmp_path / "r.png", np.roll(img, -4, axis=1))
    r = subprocess.run([EVALUATE_TOOL, "--checkpoint", str(full / "checkpoints" / "6"),
                        "--left", "l.png", "--right", "r.png", "--steps", "4", "--out", "out"],
                       cwd=tmp_path, env=_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    d = io.read_pfm(tmp_path / "out" / "disparity.pfm")
    assert d.shape == (50, 100) and np.isfinite(d).all()


def test_non_finite_state_stops_without_saving(full, tmp_path):
    """A NaN that appears at step 1 is caught at the first log / checkpoint step (2) by the
    flag the step carries on the device, and nothing is saved. (The NaN comes from the
    initial weights, so the compiled program is the cached one of the runs above.)"""
    from stereodiff_jax.cli import weights as weights_cli

    init = tmp_path / "nan_init"
    weights_cli.main(["--checkpoint", str(full), "--out", str(init)])
    arrays = dict(np.load(init / "variables.npz"))
    name = next(k for k in sorted(arrays) if k.startswith("params/") and arrays[k].ndim == 4)
    arrays[name] = np.full_like(arrays[name], np.nan)
    np.savez(init / "variables.npz", **arrays)
    r = _train_cli(tmp_path / "run", f"--config.train.init_from={init}")
    assert r.returncode != 0
    assert "TrainingDiverged: non-finite loss, gradients or parameters at step 1" in r.stderr, \
        r.stderr[-2000:]
    ck = tmp_path / "run" / "checkpoints"
    assert not ck.exists() or not Checkpointer(str(ck), read_only=True).all_steps()


def test_one_and_two_devices_give_the_same_loss_and_gradients():
    assert len(jax.devices()) == 2  # conftest sets two simulated CPU devices
    config = _config()
    settings = step_lib.StepSettings.from_config(config)
    state = step_lib.create_train_state(config, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batch = {"left": rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8),
             "right": rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8),
             "disp": rng.uniform(1, 40, (2, 64, 64)).astype(np.float32),
             "valid": np.ones((2, 64, 64), bool)}

    def loss_and_grad(params, stats, batch):
        return jax.value_and_grad(step_lib.compute_loss, has_aux=True)(
            params, stats, batch, jax.random.PRNGKey(1), settings)

    (l1, (m1, s1)), g1 = jax.jit(loss_and_grad)(state.params, state.batch_stats, batch)
    mesh = Mesh(np.array(jax.devices()), ("data",))
    repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
    sharded = {k: jax.device_put(v, data) for k, v in batch.items()}
    (l2, (m2, s2)), g2 = jax.jit(loss_and_grad, in_shardings=(repl, repl, data),
                                 out_shardings=repl)(
        jax.device_put(state.params, repl), jax.device_put(state.batch_stats, repl), sharded)
    assert float(l1) == pytest.approx(float(l2), rel=1e-5)
    # (on the host: an eager jnp reduction would compile a program per parameter shape)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(a, b, atol=1e-4 * (np.abs(a).max() + 1e-6), rtol=1e-4)
    for a, b in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_shipped_weights_round_trip_and_diagnose(full, tmp_path):
    """Inference weights exported from a checkpoint load with restore_variables (same
    arrays), run evaluate.py --diagnose, and a mismatched file is refused by name."""
    from stereodiff_jax.cli import evaluate
    from stereodiff_jax.cli import weights as weights_cli

    out = tmp_path / "w"
    weights_cli.main(["--checkpoint", str(full), "--out", str(out), "--info", "data=smoke"])
    v_ck, c_ck = restore_variables(str(full))
    v_w, c_w = restore_variables(str(out))
    assert c_w.to_dict() == c_ck.to_dict()
    for a, b in zip(jax.tree_util.tree_leaves(v_ck), jax.tree_util.tree_leaves(v_w)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with open(out / "info.json") as f:
        info = __import__("json").load(f)
    assert info["step"] == 6 and info["data"] == "smoke" and info["num_parameters"] > 0

    full = evaluate.main(["--checkpoint", str(out), "--dataset", "synthetic", "--max_pairs", "1",
                          "--steps", "4", "--diagnose", "--num_figures", "0", "--no_sgbm",
                          "--out", str(tmp_path / "eval")])
    d = full["synthetic"]["diagnostics"]
    assert [t["index"] for t in d["trajectory_epe"]] == [800, 355, 88, 0]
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
    # the training settings of the runs above, so their compiled step is reused
    env = _env(JAX_NUM_CPU_DEVICES="2")
    cmd = [sys.executable, os.path.join(REPO, "benchmarks", "learning_curve.py"),
           "--config", f"{REPO}/configs/smoke.py", "--minutes", "5", "--eval_every_minutes", "5",
           "--workdir", str(tmp_path / "run"), "--out", str(tmp_path / "curve"),
           "--eval_pairs", "1", "--datasets", "synthetic"]
    cmd += [x for a in COMMON for x in ("--set", a.removeprefix("--config."))]
    first = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    import json

    with open(tmp_path / "curve.json") as f:
        curve = json.load(f)
    # one record after the first step (the untrained model) and one at the end
    assert [r["step"] for r in curve["records"]] == [1, 6]
    rec = curve["records"][-1]["synthetic"]
    assert rec["initial"]["all_epe"] > 0 and "edge_epe" in rec["refined"]
    assert curve["sgbm"]["synthetic"]["all_epe"] > 0
    assert os.path.getsize(tmp_path / "curve.png") > 1000
    again = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    with open(tmp_path / "curve.json") as f:
        assert [r["step"] for r in json.load(f)["records"]] == [1, 6]


def test_model_fields_added_after_a_checkpoint_read_as_their_defaults():
    from stereodiff_jax.train.checkpoint import config_differences

    saved = {"model": {"max_disp": 64}, "diffusion": {"num_timesteps": 1000}}
    current = {"model": {"max_disp": 64, "condition": "dini_and_cprime"},
               "diffusion": {"num_timesteps": 1000}}
    assert config_differences(saved, current) == []
    current["model"]["condition"] = "dini_only"
    assert config_differences(saved, current) == [
        "model.condition: checkpoint 'dini_and_cprime' != config 'dini_only'"]


def test_diffusion_fields_added_after_a_checkpoint_read_as_the_default_configs():
    # a checkpoint written before a diffusion field existed reads as if it held
    # configs/default.py's value of it; another value in the current config is refused
    from configs import default
    from stereodiff_jax.train.checkpoint import config_differences

    d = default.get_config().diffusion
    saved = {"model": {}, "diffusion": {"num_timesteps": 1000}}
    current = {"model": {}, "diffusion": {"num_timesteps": 1000, "train_noised": d.train_noised,
                                          "train_refine_scales": list(d.train_refine_scales)}}
    assert config_differences(saved, current) == []
    current["diffusion"]["train_noised"] = "initial"
    assert config_differences(saved, current) == [
        f"diffusion.train_noised: checkpoint {d.train_noised!r} != config 'initial'"]


def _toy_state():
    """A train state over a two-array tree, with the smoke config's Adam and made-up moments."""
    params = {"a": jnp.arange(3.0), "b": {"c": jnp.linspace(-1.0, 1.0, 4).reshape(2, 2)}}
    tx = step_lib.make_optimizer(_config())
    rng = np.random.default_rng(0)
    moments = lambda: jax.tree_util.tree_map(  # noqa: E731
        lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32), params)
    per_array = tx.init(params)
    adam = per_array.inner_state[0]._replace(mu=moments(), nu=jax.tree_util.tree_map(
        jnp.abs, moments()), count=jnp.asarray(7, jnp.int32))
    per_array = per_array._replace(inner_state=(adam,) + tuple(per_array.inner_state[1:]))
    state = step_lib.TrainState(step=jnp.asarray(7, jnp.int32), apply_fn=None, params=params,
                                tx=tx, opt_state=step_lib.flat_optimizer_state(per_array, params),
                                batch_stats={}, ema_params=None)
    return state, per_array


def test_adam_over_one_vector_is_adam_over_the_tree():
    # the step's update (Adam on flat_params) against optax's over the tree, bit for bit
    state, per_array = _toy_state()
    grads = jax.tree_util.tree_map(lambda x: jnp.sin(3.0 * x) + 0.1, state.params)
    tree_updates, tree_state = state.tx.update(grads, per_array, state.params)
    flat_updates, flat_state = state.tx.update(step_lib.flat_params(grads), state.opt_state,
                                               step_lib.flat_params(state.params))
    np.testing.assert_array_equal(flat_updates, step_lib.flat_params(tree_updates))
    for got, want in zip(jax.tree_util.tree_leaves(flat_state), jax.tree_util.tree_leaves(
            step_lib.flat_optimizer_state(tree_state, state.params))):
        np.testing.assert_array_equal(got, want)
    assert state.opt_state.inner_state[0].mu.shape == (7,)  # 3 + 2 x 2, a's elements first
    np.testing.assert_array_equal(state.opt_state.inner_state[0].mu[:3],
                                  per_array.inner_state[0].mu["a"])


def test_a_checkpoint_with_adam_per_array_resumes_with_the_same_moments(tmp_path):
    # checkpoints written before Adam's state became one vector restore into today's state
    state, per_array = _toy_state()
    ck = Checkpointer(str(tmp_path), async_save=False)
    ck.save(7, state.replace(opt_state=per_array), _config())
    abstract = jax.eval_shape(lambda: state)
    restored, _, step = ck.restore(abstract, _config())
    ck.close()
    assert step == 7
    assert jax.tree_util.tree_structure(restored.opt_state) == jax.tree_util.tree_structure(
        state.opt_state)
    for got, want in zip(jax.tree_util.tree_leaves(restored.opt_state),
                         jax.tree_util.tree_leaves(state.opt_state)):
        np.testing.assert_array_equal(got, want)
