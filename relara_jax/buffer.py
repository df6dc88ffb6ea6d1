"""A circular replay buffer that lives on the device.

Why not flashbax: the trainer needs uniform sampling of single transitions, inserted
`num_envs` at a time, vmapped over independent runs. That is one `dynamic_update_slice` and
one gather; a small buffer written for it keeps the compiled program minimal and adds no
dependency with its own jax pins. Capacity is counted in transitions and rounded down to
a multiple of `num_envs`, so an insert never wraps in the middle of a batch.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class BufferState:
    data: Any  # a pytree of arrays with leading axis `capacity`
    insert_position: jax.Array  # int32, next row to write
    size: jax.Array  # int32, rows filled


def capacity_for(buffer_size: int, num_envs: int) -> int:
    return (int(buffer_size) // int(num_envs)) * int(num_envs)


def init(example: Any, capacity: int) -> BufferState:
    """An empty buffer whose rows look like `example` (a pytree of unbatched arrays)."""
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return BufferState(data=data, insert_position=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def add(state: BufferState, batch: Any) -> BufferState:
    """Inserts a batch of rows (leading axis n, a divisor of the capacity)."""
    n = jax.tree.leaves(batch)[0].shape[0]
    capacity = jax.tree.leaves(state.data)[0].shape[0]
    data = jax.tree.map(
        lambda buf, x: jax.lax.dynamic_update_slice_in_dim(buf, x.astype(buf.dtype), state.insert_position, axis=0),
        state.data,
        batch,
    )
    return BufferState(
        data=data,
        insert_position=(state.insert_position + n) % capacity,
        size=jnp.minimum(state.size + n, capacity),
    )


def sample(state: BufferState, key: jax.Array, shape: tuple[int, ...]) -> Any:
    """Rows drawn uniformly with replacement from the filled part, shaped `shape + row`."""
    index = jax.random.randint(key, shape, 0, jnp.maximum(state.size, 1))
    return jax.tree.map(lambda buf: buf[index], state.data)


def sample_sequences(state: BufferState, key: jax.Array, shape: tuple[int, ...], length: int, stride: int) -> Any:
    """Runs of `length` consecutive steps of one env, drawn uniformly with replacement, shaped
    `shape + (length,) + row`. A buffer filled `stride` (= num_envs) rows per insert holds env
    e's step t + k at `stride · k` rows after its step t, so step k of a run is that row. Only
    starts whose whole run is stored are drawn: the newest `length - 1` inserts start none.
    With `length` 1 this draws exactly as `sample` does until the buffer is full."""
    capacity = jax.tree.leaves(state.data)[0].shape[0]
    starts = jnp.maximum(state.size - (length - 1) * stride, 1)
    oldest = jnp.where(state.size < capacity, 0, state.insert_position)
    offset = jax.random.randint(key, shape, 0, starts)
    index = (oldest + offset[..., None] + stride * jnp.arange(length)) % capacity
    return jax.tree.map(lambda buf: buf[index], state.data)


def row_bytes(example: Any) -> int:
    return int(sum(math.prod(np.shape(x)) * np.dtype(jnp.asarray(x).dtype).itemsize for x in jax.tree.leaves(example)))
