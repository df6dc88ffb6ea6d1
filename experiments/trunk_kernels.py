"""Fused kernels for the reward agent's residual blocks (Pallas, Triton backend): a study.

The reward agent is 86% of a gradient step's arithmetic (docs/performance.md, flops section),
and most of it is the three residual blocks of its trunks, `x <- relu(fc2(relu(fc1(x))) + x)`
at width 256. XLA runs each of the six layers as its own matmul kernel, with the bias add,
ReLU and residual add (and, backward, the ReLU masks and the bias gradients) in kernels of
their own. `residual_chain` runs the whole chain of blocks as one forward kernel and one
backward kernel, each program owning `block_rows` rows of the batch through all six layers:

- forward: each layer's matmul (TF32, as XLA's default precision runs float32 matmuls on the
  GPU) with its bias add, ReLU and residual add fused; it stores every layer's input, which
  the backward pass reads, and reads it back for the next layer while it is still on chip or
  in L2. A forward that no gradient follows (a target critic, an actor sampling) stores only
  three scratch layers and the output;
- backward: walks the blocks in reverse, applying the ReLU masks and the residual path as it
  goes, stores each layer's pre-activation gradient and adds its rows' bias gradients in;
- the weight gradients (a reduction over the whole batch, which no one program owns) are one
  batched XLA matmul over the six layers.

Arrays carry a leading axis of independent networks (runs, or runs x twin critics): `x0`
[R, B, D], `w` [R, L, D, D] (`L = 2 x blocks`, layer `2i` is block `i`'s fc1), `b` [R, L, D].
`chain_reference` is the same function in plain jax, and the tests hold the two equal (values
and gradients, with `interpret=True` on the CPU). `experiments/bench_trunk.py` times them on a
GPU. The package does not use this module: `experiments/bench_bounds.py`'s `fused residual
blocks` variant puts `fused_trunk_class()` into the trainer only while it traces.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

BLOCK_ROWS = 64  # rows of the batch per program, by default
BLOCK_K = 32  # the contraction is split into chunks of this size (the operands stream through)


def chain_reference(x0, w, b, bare: bool = False):
    """The residual blocks in plain jax: `x0` [..., B, D], `w` [..., L, D, D], `b` [..., L, D].

    With `bare=True`, every layer is `x @ W` alone (no bias, ReLU or residual add): the matmuls
    of the same shapes, as `experiments/bench_bounds.py`'s matmul-only trunks."""
    x = x0
    for i in range(w.shape[-3] // 2):
        w1, w2 = w[..., 2 * i, :, :], w[..., 2 * i + 1, :, :]
        if bare:
            x = (x @ w1) @ w2
            continue
        h = jax.nn.relu(x @ w1 + b[..., 2 * i, None, :])
        x = jax.nn.relu(h @ w2 + b[..., 2 * i + 1, None, :] + x)
    return x


def layout_error(block_rows: int, rows: int, width: int) -> str | None:
    """Why the kernels cannot take `rows` x `width` in blocks of `block_rows` rows, or None."""
    if block_rows < 16 or block_rows & (block_rows - 1) or rows % block_rows:
        return f"block_rows ({block_rows}) must be a power of two >= 16 that divides the batch ({rows})"
    if width % BLOCK_K:
        return f"the width ({width}) must be a multiple of {BLOCK_K} (the contraction's chunk)"
    return None


def _check(x0, w, b, block_rows):
    if x0.ndim != 3 or w.ndim != 4 or b.ndim != 3:
        raise ValueError(f"residual_chain wants x0 [R, B, D], w [R, L, D, D], b [R, L, D]; got shapes "
                         f"{x0.shape}, {w.shape}, {b.shape}")
    r, rows, d = x0.shape
    layers = w.shape[1]
    if w.shape != (r, layers, d, d) or b.shape != (r, layers, d) or layers % 2 or layers == 0:
        raise ValueError(f"residual_chain: w must be [R, L, D, D] and b [R, L, D] with an even L >= 2, matching "
                         f"x0 [R, B, D] = {x0.shape}; got {w.shape} and {b.shape}")
    problem = layout_error(block_rows, rows, d)
    if problem:
        raise ValueError(f"residual_chain: {problem}")


def _params(num_warps, num_stages):
    return plt.CompilerParams(num_warps=num_warps, num_stages=num_stages)


def _dot(a, b, trans_b=False):
    """`a @ b` (or `a @ b.T`) with float32 accumulation, at TF32 (`Precision.HIGH`, which the
    Triton lowering maps to TF32 inputs). Written as `lax.dot_general`, not Pallas's own `dot`
    helper, which has moved between Pallas modules from one jax release to the next."""
    dims = (((1,), (1 if trans_b else 0,)), ((), ()))
    return jax.lax.dot_general(a, b, dims, precision=jax.lax.Precision.HIGH, preferred_element_type=jnp.float32)


def _atomic_add(*args):
    """Pallas's atomic add: in `pallas.triton` on the jax releases the project supports, and in
    `pallas` itself before that. Looked up when a kernel traces, so a jax without it fails that
    kernel (an error row in the benchmarks), not the import of this module."""
    return (getattr(plt, "atomic_add", None) or pl.atomic_add)(*args)


def _barrier(interpret):
    """Every thread of the program has stored before any reads back. The interpreter runs a
    program's operations one after another, so it needs none (and has no lowering for one)."""
    if not interpret:
        plt.debug_barrier()


def _forward_kernel(x_ref, w_ref, b_ref, xs_ref, y_ref, *, interpret, save):
    """One program: `block_rows` rows through every layer; `y_ref` gets the last block's output.

    With `save`, `xs_ref` [L, rows, D] gets every layer's input (`xs[0]` is `x0`), which the
    backward pass reads. Without, `xs_ref` [3, rows, D] is scratch: the blocks' inputs alternate
    between slots 0 and 1 and the hidden layer takes slot 2, so no layer overwrites what it
    reads. Either way, a layer reads its input back from `xs_ref` by chunks while it is still
    in L2 (or on chip)."""
    layers, d = w_ref.shape[1], w_ref.shape[-1]
    rows = y_ref.shape[1]
    blocks = layers // 2

    def block_slot(i):  # where block i's input lies (block 0 reads x_ref)
        return 2 * i if save else i % 2

    def hidden_slot(i):
        return 2 * i + 1 if save else 2

    def matmul(read_input, layer):
        def chunk(j, acc):  # a loop, not unrolled, so that Triton pipelines its loads
            k = pl.multiple_of(j * BLOCK_K, BLOCK_K)
            return acc + _dot(read_input(k), w_ref[0, layer, pl.ds(k, BLOCK_K), :])

        acc = jax.lax.fori_loop(0, d // BLOCK_K, chunk, jnp.zeros((rows, d), jnp.float32))
        return acc + b_ref[0, layer, :][None, :]

    def reader(slot):
        if slot is None:
            return lambda k: x_ref[0, :, pl.ds(k, BLOCK_K)]
        return lambda k: xs_ref[0, slot, :, pl.ds(k, BLOCK_K)]

    if save:
        xs_ref[0, 0] = x_ref[0]
    for i in range(blocks):
        source = None if i == 0 else block_slot(i)
        xs_ref[0, hidden_slot(i)] = jnp.maximum(matmul(reader(source), 2 * i), 0.0)
        _barrier(interpret)  # the next layer reads what every thread of the program just stored
        residual = x_ref[0] if i == 0 else xs_ref[0, block_slot(i)]
        out = jnp.maximum(matmul(reader(hidden_slot(i)), 2 * i + 1) + residual, 0.0)
        if i == blocks - 1:
            y_ref[0] = out
        else:
            xs_ref[0, block_slot(i + 1)] = out
            _barrier(interpret)


def _backward_kernel(g_ref, xs_ref, y_ref, w_ref, db_in_ref, dz_ref, dx_ref, db_ref, *, interpret):
    """One program, the blocks in reverse. For block `i` with input `x`, hidden `h` and output
    `y = relu(z2 + x)`, `z2 = h W2 + b2`, `h = relu(z1)`, `z1 = x W1 + b1`, given `dy`:
    `dz2 = dy * [y > 0]`, `dz1 = (dz2 W2^T) * [h > 0]`, `dx = dz1 W1^T + dz2`.
    `dz_ref` [L, rows, D] gets every layer's pre-activation gradient, `dx_ref` gets `dx0`, and
    each program adds its rows' sums of `dz` into `db_ref` [L, D] (zeros on entry, aliased to
    `db_in_ref`): the bias gradients, without another pass over `dz`."""
    del db_in_ref  # the same buffer as db_ref
    layers, rows, d = xs_ref.shape[1:]
    blocks = layers // 2

    def matmul_t(layer):  # dz[layer] @ W[layer]^T, contracting over the layer's outputs
        def chunk(j, acc):
            k = pl.multiple_of(j * BLOCK_K, BLOCK_K)
            return acc + _dot(dz_ref[0, layer, :, pl.ds(k, BLOCK_K)], w_ref[0, layer, :, pl.ds(k, BLOCK_K)], trans_b=True)

        return jax.lax.fori_loop(0, d // BLOCK_K, chunk, jnp.zeros((rows, d), jnp.float32))

    def keep(layer, dz):
        dz_ref[0, layer] = dz
        _atomic_add(db_ref, (jnp.int32(0), jnp.int32(layer), pl.ds(0, d)), jnp.sum(dz, axis=0))

    g = g_ref[0]
    for i in reversed(range(blocks)):
        out = y_ref[0] if i == blocks - 1 else xs_ref[0, 2 * i + 2]
        dz2 = jnp.where(out > 0.0, g, 0.0)
        keep(2 * i + 1, dz2)
        _barrier(interpret)
        keep(2 * i, jnp.where(xs_ref[0, 2 * i + 1] > 0.0, matmul_t(2 * i + 1), 0.0))
        _barrier(interpret)
        g = matmul_t(2 * i) + dz_ref[0, 2 * i + 1]
    dx_ref[0] = g


def _forward_call(x0, w, b, interpret, num_warps, num_stages, block_rows, save):
    r, rows, d = x0.shape
    layers = w.shape[1]
    slots = layers if save else 3
    rows_spec = pl.BlockSpec((1, block_rows, d), lambda n, i: (n, i, 0))
    return pl.pallas_call(
        functools.partial(_forward_kernel, interpret=interpret, save=save),
        out_shape=(jax.ShapeDtypeStruct((r, slots, rows, d), jnp.float32), jax.ShapeDtypeStruct((r, rows, d), jnp.float32)),
        grid=(r, rows // block_rows),
        in_specs=[
            rows_spec,
            pl.BlockSpec((1, layers, d, d), lambda n, i: (n, 0, 0, 0)),
            pl.BlockSpec((1, layers, d), lambda n, i: (n, 0, 0)),
        ],
        out_specs=(pl.BlockSpec((1, slots, block_rows, d), lambda n, i: (n, 0, i, 0)), rows_spec),
        compiler_params=_params(num_warps, num_stages),
        interpret=interpret,
        name="residual_chain_forward" if save else "residual_chain_forward_nosave",
    )(x0, w, b)


def _backward_call(g, xs, y, w, interpret, num_warps, num_stages, block_rows):
    r, layers, rows, d = xs.shape
    rows_spec = pl.BlockSpec((1, block_rows, d), lambda n, i: (n, i, 0))
    layers_spec = pl.BlockSpec((1, layers, block_rows, d), lambda n, i: (n, 0, i, 0))
    bias_spec = pl.BlockSpec((1, layers, d), lambda n, i: (n, 0, 0))
    return pl.pallas_call(
        functools.partial(_backward_kernel, interpret=interpret),
        out_shape=(jax.ShapeDtypeStruct((r, layers, rows, d), jnp.float32),
                   jax.ShapeDtypeStruct((r, rows, d), jnp.float32),
                   jax.ShapeDtypeStruct((r, layers, d), jnp.float32)),
        grid=(r, rows // block_rows),
        in_specs=[rows_spec, layers_spec, rows_spec, pl.BlockSpec((1, layers, d, d), lambda n, i: (n, 0, 0, 0)), bias_spec],
        out_specs=(layers_spec, rows_spec, bias_spec),
        input_output_aliases={4: 2},
        compiler_params=_params(num_warps, num_stages),
        interpret=interpret,
        name="residual_chain_backward",
    )(g, xs, y, w, jnp.zeros((r, layers, d), jnp.float32))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6))
def _chain(x0, w, b, interpret, num_warps, num_stages, block_rows):
    return _forward_call(x0, w, b, interpret, num_warps, num_stages, block_rows, save=False)[1]


def _chain_fwd(x0, w, b, interpret, num_warps, num_stages, block_rows):
    xs, y = _forward_call(x0, w, b, interpret, num_warps, num_stages, block_rows, save=True)
    return y, (xs, y, w)


def _chain_bwd(interpret, num_warps, num_stages, block_rows, saved, g):
    xs, y, w = saved
    dz, dx0, db = _backward_call(g, xs, y, w, interpret, num_warps, num_stages, block_rows)
    return dx0, jnp.einsum("rlbi,rlbo->rlio", xs, dz), db


_chain.defvjp(_chain_fwd, _chain_bwd)


def residual_chain(x0, w, b, *, interpret: bool = False, num_warps: int = 8, num_stages: int = 2,
                   block_rows: int = BLOCK_ROWS):
    """`chain_reference(x0, w, b)` as one fused forward kernel (and, under `jax.grad`, one fused
    backward kernel plus XLA's weight-gradient matmul). Float32 in and out; the matmuls use TF32
    on the GPU. `interpret=True` runs the kernels in Pallas's interpreter (any backend). Each
    program owns `block_rows` rows of one network's batch, with `num_warps` warps and
    `num_stages` pipeline stages in its contraction loops."""
    _check(x0, w, b, block_rows)
    return _chain(x0, w, b, interpret, num_warps, num_stages, block_rows)


# -- the reward agent's trunk with fused residual blocks ---------------------------------------

# The kernels' settings that `FusedResidualTrunk` uses (a benchmark may set them before tracing).
FUSED_CONFIG = {"num_warps": 8, "num_stages": 2, "block_rows": BLOCK_ROWS}


def apply_chain(x, w, b):
    """The residual blocks on `x` [..., D] with one network's `w` [L, D, D] and `b` [L, D]: the
    fused kernels on all leading axes' rows at once, or `chain_reference` (the same function)
    where the rows are not a multiple of the kernels' block (an init on one row, say). On the
    CPU the kernels run in Pallas's interpreter."""
    rows = int(np.prod(x.shape[:-1]))
    if rows % FUSED_CONFIG["block_rows"]:
        return chain_reference(x, w, b)
    flat = x.reshape(1, rows, x.shape[-1]).astype(jnp.float32)
    out = residual_chain(flat, w[None], b[None], interpret=jax.default_backend() == "cpu", **FUSED_CONFIG)
    return out.reshape(x.shape)


def fused_trunk_class():
    """A subclass of `networks.ResidualTrunk` (same fields and arithmetic) whose residual blocks
    run as `apply_chain`. Their weights are two stacked parameters, `blocks_kernel` [2 x blocks,
    width, width] and `blocks_bias` [2 x blocks, width] (layer `2i` is block `i`'s fc1),
    initialised as PyTorch initialises each `nn.Linear(width, width)`. Float32 only."""
    import flax.linen as nn

    from relara_jax import networks

    class FusedResidualTrunk(networks.ResidualTrunk):
        @nn.compact
        def __call__(self, x):
            if jnp.dtype(self.dtype) != jnp.float32:
                raise ValueError(f"the fused residual blocks compute in float32 only; got dtype {self.dtype}")
            x = networks.TorchDense(self.width, self.dtype)(x)
            init = networks._torch_uniform(self.width)
            w = self.param("blocks_kernel", init, (2 * self.blocks, self.width, self.width))
            b = self.param("blocks_bias", init, (2 * self.blocks, self.width))
            x = apply_chain(x, w, b)
            return nn.relu(networks.TorchDense(self.out, self.dtype)(x))

    return FusedResidualTrunk
