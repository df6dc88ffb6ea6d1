"""experiments/trunk_kernels.py: the fused residual-block kernels compute the reward agent's
residual blocks (the trainer's own module, values and gradients), in Pallas's interpreter on
the CPU; they lower to Triton for the GPU; bad shapes are refused; and the benchmark script
runs end to end and writes its section."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _experiments import load

from relara_jax import networks

tk = load("trunk_kernels")


def _inputs(nets=2, rows=64, width=32, layers=4, seed=0):
    k = jax.random.split(jax.random.key(seed), 4)
    x0 = jax.random.normal(k[0], (nets, rows, width))
    w = jax.random.normal(k[1], (nets, layers, width, width)) / np.sqrt(width)
    b = 0.3 * jax.random.normal(k[2], (nets, layers, width))
    ct = jax.random.normal(k[3], (nets, rows, width))
    return x0, w, b, ct


def _fused(x0, w, b, block_rows=32):
    return tk.residual_chain(x0, w, b, interpret=True, block_rows=block_rows)


def test_reference_is_the_reward_agents_residual_blocks():
    """`chain_reference` is what `networks.ResidualBlock` computes, block after block."""
    x0, w, b, _ = _inputs(nets=1, layers=6)
    block = networks.ResidualBlock(width=32)
    x = x0[0]
    for i in range(3):
        params = {"params": {"fc1": {"kernel": w[0, 2 * i], "bias": b[0, 2 * i]},
                             "fc2": {"kernel": w[0, 2 * i + 1], "bias": b[0, 2 * i + 1]}}}
        x = block.apply(params, x)
    np.testing.assert_allclose(tk.chain_reference(x0, w, b)[0], x, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("block_rows", [16, 32, 64])
def test_fused_forward_equals_reference(block_rows):
    x0, w, b, _ = _inputs()
    out = _fused(x0, w, b, block_rows)
    ref = tk.chain_reference(x0, w, b)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    assert float(jnp.mean(ref > 0)) > 0.2  # the ReLUs are neither all on nor all off


def test_fused_gradients_equal_reference():
    x0, w, b, ct = _inputs(layers=6)

    def grads(chain):
        return jax.grad(lambda *a: jnp.sum(chain(*a) * ct), argnums=(0, 1, 2))(x0, w, b)

    for ours, theirs in zip(grads(_fused), grads(tk.chain_reference), strict=True):
        assert ours.shape == theirs.shape
        np.testing.assert_allclose(ours, theirs, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(theirs))))
        assert float(jnp.max(jnp.abs(theirs))) > 0


def test_every_program_owns_its_rows_and_network():
    """Each network of the leading axis and each block of rows is computed from its own inputs:
    changing one network's input changes that network's output only."""
    x0, w, b, _ = _inputs(nets=3)
    base = _fused(x0, w, b)
    moved = _fused(x0.at[1, 40:].add(1.0), w, b)
    np.testing.assert_array_equal(moved[0], base[0])
    np.testing.assert_array_equal(moved[2], base[2])
    np.testing.assert_array_equal(moved[1, :32], base[1, :32])
    assert not np.allclose(moved[1, 40:], base[1, 40:])


def test_bad_shapes_are_refused_with_the_rule():
    x0, w, b, _ = _inputs()
    with pytest.raises(ValueError, match="multiple of|divides"):
        tk.residual_chain(x0[:, :40], w, b, interpret=True, block_rows=32)
    with pytest.raises(ValueError, match="even L"):
        tk.residual_chain(x0, w[:, :3], b[:, :3], interpret=True)
    with pytest.raises(ValueError, match="x0 \\[R, B, D\\]"):
        tk.residual_chain(x0[0], w, b, interpret=True)
    with pytest.raises(ValueError, match="power of two"):
        tk.residual_chain(x0, w, b, interpret=True, block_rows=24)


def test_kernels_lower_to_triton_at_the_trainers_shapes():
    """The forward and backward kernels at batch 1024, width 256, three blocks, 64 networks
    lower to Triton kernels for the GPU (compiling them needs one)."""
    x0 = jax.ShapeDtypeStruct((64, 1024, 256), jnp.float32)
    w = jax.ShapeDtypeStruct((64, 6, 256, 256), jnp.float32)
    b = jax.ShapeDtypeStruct((64, 6, 256), jnp.float32)

    def loss(x0, w, b):
        return jnp.sum(tk.residual_chain(x0, w, b))

    text = jax.jit(jax.grad(loss, argnums=(0, 1, 2))).trace(x0, w, b).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("__gpu$xla.gpu.triton") == 2  # one forward (saving), one backward kernel
    assert "residual_chain_forward" in text and "residual_chain_backward" in text


def test_bench_trunk_quick_writes_its_section(tmp_path):
    bench = load("bench_trunk")
    doc, out = tmp_path / "performance.md", tmp_path / "trunk.json"
    results = bench.main(["--quick", "--doc", str(doc), "--json", str(out)])
    rows = results["rows"]
    assert not [r for r in rows if "error" in r]
    assert {r["variant"] for r in rows} == {"xla", "xla bare", "pallas 4:2:32"}
    assert len(rows) == 3 * 2 * 2  # variants x run counts x passes
    fused = [r for r in rows if r["variant"].startswith("pallas") and r["pass"] == "forward+backward"]
    assert fused and all(r["grad_error"] < 1e-4 for r in fused)
    text = doc.read_text()
    assert "<!-- BEGIN trunk -->" in text and "| pallas 4:2:32 | 2 | 4 | forward+backward |" in text
    assert json.loads(out.read_text())["rows"] == rows


def test_bench_trunk_refuses_bad_arguments(capsys):
    bench = load("bench_trunk")
    for argv, message in ((["--configs", "8:2"], "triples"), (["--runs", "0"], ">= 1"), (["--iters", "0"], "positive"),
                          (["--configs", "8:2:24"], "power of two"), (["--batch", "1000", "--configs", "8:2:64"], "divides"),
                          (["--width", "100"], "multiple of 32")):
        with pytest.raises(SystemExit):
            bench.parse_args(argv)
        assert message in capsys.readouterr().err


@pytest.mark.parametrize("rows", [64, 3])  # the kernels; the reference where rows miss the block
def test_fused_trunk_equals_the_residual_trunk_with_the_same_weights(rows, monkeypatch):
    monkeypatch.setitem(tk.FUSED_CONFIG, "block_rows", 32)
    real, fused = networks.ResidualTrunk(width=32, blocks=3, out=8), tk.fused_trunk_class()(width=32, blocks=3, out=8)
    x = jax.random.normal(jax.random.key(2), (rows, 5))
    real_params = real.init(jax.random.key(3), x)["params"]
    blocks = [real_params[f"ResidualBlock_{i}"][fc] for i in range(3) for fc in ("fc1", "fc2")]
    fused_params = {"TorchDense_0": real_params["TorchDense_0"], "TorchDense_1": real_params["TorchDense_1"],
                    "blocks_kernel": jnp.stack([p["kernel"] for p in blocks]),
                    "blocks_bias": jnp.stack([p["bias"] for p in blocks])}
    init = fused.init(jax.random.key(3), x)["params"]
    assert jax.tree.map(jnp.shape, init) == jax.tree.map(jnp.shape, fused_params)
    np.testing.assert_allclose(fused.apply({"params": fused_params}, x), real.apply({"params": real_params}, x),
                               rtol=1e-5, atol=1e-5)
    # the input's gradient through both (the weights' gradients are held equal above, per layer)
    dx_fused = jax.grad(lambda x: jnp.sum(fused.apply({"params": fused_params}, x) ** 2))(x)
    dx_real = jax.grad(lambda x: jnp.sum(real.apply({"params": real_params}, x) ** 2))(x)
    np.testing.assert_allclose(dx_fused, dx_real, rtol=1e-4, atol=1e-5)


def test_fused_trunk_refuses_bfloat16():
    trunk = tk.fused_trunk_class()(width=32, blocks=1, out=8, dtype=jnp.bfloat16)
    with pytest.raises(ValueError, match="float32 only"):
        trunk.init(jax.random.key(0), jnp.zeros((2, 5)))


def test_a_forward_without_gradient_saves_nothing_and_lowers_to_its_own_kernel():
    x0, w, b, _ = _inputs(layers=6)
    np.testing.assert_allclose(_fused(x0, w, b), tk.chain_reference(x0, w, b), rtol=1e-5, atol=1e-5)
    shapes = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in (x0, w, b)]
    text = jax.jit(tk.residual_chain).trace(*shapes).lower(lowering_platforms=("cuda",)).as_text()
    assert "residual_chain_forward_nosave" in text and "residual_chain_backward" not in text
