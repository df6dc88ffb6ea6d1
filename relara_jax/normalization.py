"""Running observation statistics (gymnasium's `RunningMeanStd`) and the normalisation they give.

PPO and RND normalise their inputs with these, and so do the SAC agents with
`normalize_obs=true`. The statistics are a pytree, so they live in the train state, are
checkpointed with it and can be vmapped over runs.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import struct

OBS_CLIP = 10.0  # CleanRL's TransformObservation clip
NORM_EPS = 1e-8  # gymnasium's epsilon inside sqrt(var + eps)


@struct.dataclass
class RunningStats:
    mean: jax.Array
    var: jax.Array
    count: jax.Array


def running_stats(shape: Sequence[int] = ()) -> RunningStats:
    """Fresh statistics as gymnasium starts them: mean 0, variance 1, count 1e-4."""
    return RunningStats(jnp.zeros(shape, jnp.float32), jnp.ones(shape, jnp.float32), jnp.full((), 1e-4, jnp.float32))


def update_moments(stats: RunningStats, batch_mean, batch_var, batch_count) -> RunningStats:
    """Chan et al.'s parallel combination of two sets of moments (`update_from_moments`)."""
    delta = batch_mean - stats.mean
    total = stats.count + batch_count
    mean = stats.mean + delta * batch_count / total
    m2 = stats.var * stats.count + batch_var * batch_count + delta**2 * stats.count * batch_count / total
    return RunningStats(mean, m2 / total, total)


def update_stats(stats: RunningStats, batch) -> RunningStats:
    """Folds in a batch with a leading sample axis."""
    return update_moments(stats, jnp.mean(batch, axis=0), jnp.var(batch, axis=0), jnp.asarray(batch.shape[0], jnp.float32))


def normalize(stats: RunningStats, x, clip: float = OBS_CLIP):
    return jnp.clip((x - stats.mean) / jnp.sqrt(stats.var + NORM_EPS), -clip, clip)
