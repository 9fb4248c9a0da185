"""The training-memory estimate (stereodiff_jax.train.memory) and benchmarks/gpu_check.py's CPU path."""

import json
import os
import sys

import jax
import jax.numpy as jnp
import pytest

from conftest import MACHINERY, smoke_config_with
from stereodiff_jax.train import memory

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_largest_op_bytes_counts_inputs_and_outputs_of_the_biggest_equation():
    def f(x, w):
        h = x @ w  # [8, 32] @ [32, 64] -> [8, 64]: (256 + 2048 + 512) * 4 bytes
        return jnp.sum(jnp.tanh(h))

    jaxpr = jax.make_jaxpr(f)(jnp.zeros((8, 32)), jnp.zeros((32, 64)))
    assert memory.largest_op_bytes(jaxpr.jaxpr) == (8 * 32 + 32 * 64 + 8 * 64) * 4
    # equations inside a sub-program (here a jit) are seen too
    jaxpr2 = jax.make_jaxpr(lambda x, w: jax.jit(f)(x, w))(jnp.zeros((8, 32)), jnp.zeros((32, 64)))
    assert memory.largest_op_bytes(jaxpr2.jaxpr) >= (8 * 32 + 32 * 64 + 8 * 64) * 4


@pytest.fixture(scope="module")
def table():
    # the estimate's parts do not depend on the network's modules: conftest.MACHINERY's
    # config, the smallest trace (four settings, each a traced backward pass)
    return {r["setting"]: r for r in memory.settings_table(smoke_config_with(MACHINERY), 1, 64,
                                                           128, flops=False)}


def test_estimate_state_is_parameters_gradients_adam_and_ema(table):
    from stereodiff_jax.train import step as step_lib
    from stereodiff_jax.models.stereodiffuer import count_params

    c = smoke_config_with(MACHINERY)
    st = jax.eval_shape(lambda k: step_lib.create_train_state(c, k), jax.random.PRNGKey(0))
    n = count_params(st.params)
    # params + grads + Adam mu, nu + EMA, float32; the batch: 2 uint8 images, disp, valid
    expected = 5 * n * 4 + 64 * 128 * (3 + 3 + 4 + 1) + 4 + 4  # + Adam's count + inject step
    got = table["float32"]["state_gb"] * 1e9
    assert abs(got - expected) < 64, (got, expected)


def test_bfloat16_and_remat_each_shrink_the_saved_activations(table):
    f32 = table["float32"]["saved_residuals_gb"]
    assert table["bfloat16"]["saved_residuals_gb"] < 0.8 * f32
    assert table["float32 + remat"]["saved_residuals_gb"] < 0.8 * f32
    both = table["bfloat16 + remat"]
    assert both["saved_residuals_gb"] < min(table["bfloat16"]["saved_residuals_gb"],
                                            table["float32 + remat"]["saved_residuals_gb"])
    for r in table.values():
        assert r["estimated_peak_gb"] == pytest.approx(
            r["saved_residuals_gb"] + r["state_gb"] + r["transient_gb"])
        assert r["six_loss_terms"] is False  # the smoke config refines the finest scale only


def test_gpu_check_tiny_writes_every_section(tmp_path):
    sys.path.insert(0, os.path.join(REPO, "benchmarks"))
    try:
        import gpu_check
    finally:
        sys.path.pop(0)
    out = tmp_path / "check.json"
    # float32 only: the bfloat16 rows run the same code with another compute dtype, whose
    # training and predict tests/test_mixed_precision.py checks
    lean = [x for k, v in MACHINERY.items() for x in ("--set", f"model.{k}={v}")]  # conftest.py
    gpu_check.main(["--tiny", "--out", str(out), "--steps", "4", "--repeats", "1",
                    "--dtypes", "float32", *lean])
    rep = json.loads(out.read_text())
    assert set(rep) == {"device", "predict", "train_step"}
    assert rep["device"]["backend"] == jax.default_backend()
    assert set(rep["predict"]["by_dtype"]) == {"float32"}
    assert set(rep["train_step"]["settings"]) == {"float32"}
    with pytest.raises(SystemExit):
        gpu_check.main(["--tiny", "--out", str(out), "--dtypes", "float16"])
    for dtype in ("float32",):
        rows = rep["predict"]["by_dtype"][dtype]
        assert set(rows) == {"4"} and rows["4"]["indices"] == [0, 88, 355, 800]
        assert all(r["seconds"] > 0 and r["tflops"] > 0 for r in rows.values())
    assert rep["predict"]["padded"] == [64, 128]
    for row in rep["train_step"]["settings"].values():
        assert row["seconds"] > 0 and row["tflops"] > 0
        assert row["estimate"]["estimated_peak_gb"] > 0
        # CPU devices report no memory stats; accelerators report the peak
        assert (row["peak_bytes_in_use"] is None) == (jax.default_backend() == "cpu")


def test_compare_pytorch_profile_reads_custom_calls_and_tuple_types():
    """The profiler's HLO index names thunks whose type is a tuple and files the oneDNN
    extension's custom calls under their own family (a hand-written HLO excerpt)."""
    sys.path.insert(0, os.path.join(REPO, "benchmarks"))
    try:
        import compare_pytorch
    finally:
        sys.path.pop(0)
    hlo = "\n".join([
        "ENTRY %main.1 (p: f32[2,4]) -> f32[2,4] {",
        '  %cc.1 = f32[1,4,8,16,16]{4,3,2,1,0} custom-call(%a, %b), '
        'custom_call_target="SdConvForward", metadata={op_name="jit(f)/gamma2/pre0_0/conv"}',
        '  %cc.2 = f32[4,1,8,8,16]{4,3,2,1,0} custom-call(%c, %d), '
        'custom_call_target="SdConvBackwardData", '
        'metadata={op_name="jit(f)/features/layer1_0/conv1/conv"}',
        '  %fusion.3 = (f32[2,4]{1,0}, f32[4]{0}) fusion(%e), kind=kLoop, calls=%fused_3',
        "}",
    ])
    inst, comps = compare_pytorch._hlo_index(hlo)
    assert inst["cc.1"][0] == "custom-call:SdConvForward"
    assert inst["fusion.3"][0] == "fusion" and inst["fusion.3"][2] == "fused_3"
    fam = lambda n: compare_pytorch._family(n, inst, comps)  # noqa: E731
    assert fam("cc.1") == "oneDNN 3-D convs (forward primitives)"
    assert fam("cc.2") == "oneDNN 2-D convs (backward primitives)"
