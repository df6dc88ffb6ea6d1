"""The engine every trainer runs on: a chunk of iterations in one `lax.scan`, the replayed
gradient steps of off-policy agents, conditional updates that stay real `lax.cond`s, the
optimiser step, episode statistics, and the state types the runner drives.

A trainer (`relara_jax.relara`, `relara_jax.baselines.*`) builds a `Trainer`: a jitted `init`
(one PRNG key and one set of hyperparameters per run -> `TrainState`) and a jitted `chunk`
(`TrainState -> (TrainState, {metric: [runs]})`). Every leaf of `TrainState.runs` has a leading
axis of independent runs (the sweep grid), and the per-run functions are vmapped over it;
`TrainState.counters` holds the schedule counters that all runs share, unbatched, so that
burn-in and update frequencies stay real branches instead of selects computing both sides.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

if TYPE_CHECKING:  # the config imports the baselines' settings, so they import it only for annotations
    from relara_jax.config import TrainConfig


@struct.dataclass
class TrainState:
    runs: Any  # the algorithm's per-run state, every leaf [runs, ...]
    counters: Any  # the algorithm's shared counters (unbatched)


@dataclasses.dataclass(frozen=True)
class Trainer:
    """What the runner, checkpoints, evaluation and the CLI use of any algorithm."""

    config: TrainConfig
    env: Any  # the training env (wrapped and vmapped); `env.unwrapped` is the bare task
    policy_networks: Any  # `init(key)` and `mode(actor_params, obs)`, for evaluation
    reward_networks: Any  # ReLara's reward agent, else None
    init: Callable  # jitted (keys [R, 2], hyperparameters [R, ...]) -> TrainState
    chunk: Callable  # jitted TrainState -> (TrainState, {name: [R]})
    traces: dict  # how often `chunk` was traced (the retrace guard)
    memory: int  # bytes of the replay buffers (or rollouts) over the whole sweep
    parts: dict = dataclasses.field(default_factory=dict)  # the algorithm's pieces, for tests (its losses, its update)

    def buffer_bytes(self) -> int:
        return self.memory


def jitted_trainer(config: TrainConfig, env, policy_networks, init: Callable, chunk: Callable, traces: dict,
                   memory: int, reward_networks=None, **parts) -> Trainer:
    """A `Trainer` whose `init` is jitted and whose `chunk` is jitted with its state donated."""
    return Trainer(config, env, policy_networks, reward_networks, jax.jit(init), jax.jit(chunk, donate_argnums=0),
                   traces, memory, parts)


def state_shardings(state_shape: TrainState, mesh):
    """Shardings of any trainer's `TrainState` over a 1-D mesh of the run axis: the runs split
    along "runs", the shared counters replicated."""
    from jax.sharding import NamedSharding, PartitionSpec

    runs = jax.tree.map(lambda _: NamedSharding(mesh, PartitionSpec("runs")), state_shape.runs)
    counters = jax.tree.map(lambda _: NamedSharding(mesh, PartitionSpec()), state_shape.counters)
    return state_shape.replace(runs=runs, counters=counters)


# -- optimisation --------------------------------------------------------------------------------
adam = optax.scale_by_adam()  # torch.optim.Adam defaults; the learning rate is applied by `adam_step`


def adam_step(params, opt_state, grads, lr, optimizer=adam):
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, jax.tree.map(lambda u: -lr * u, updates)), opt_state


def polyak(target, online, tau):
    return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def cond_or_zeros(pred, update, carry):
    """`update(carry) -> (carry, metrics)` where `pred` holds; else `carry` unchanged and zero
    metrics of the same structure. With an unbatched `pred` this stays a real `lax.cond`.
    `update` is traced once: jitted, its trace is cached, so the shape query and the cond share
    it (nested conds would otherwise trace the innermost update 2^depth times)."""
    update = jax.jit(update)
    metrics_shape = jax.eval_shape(update, carry)[1]

    def skip(carry):
        return carry, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metrics_shape)

    return jax.lax.cond(pred, update, skip, carry)


def replay_updates(runs, counters, keys, grad_steps: int, sample: Callable, step: Callable):
    """`grad_steps` gradient steps of every run on batches sampled up front: `sample(run, key)`
    draws one run's batches with a leading [grad_steps] axis, then a scan applies
    `step(runs, batches, keys, counters) -> (runs, counters, metrics)` to each step's batches
    of all runs ([R, ...] leaves). `keys` [R, 2]; returns ((runs, counters), metrics [G, ...])."""
    keys = jax.vmap(lambda k: jax.random.split(k, grad_steps + 1))(keys)  # [R, G + 1, 2]
    batches = jax.vmap(sample)(runs, keys[:, 0])
    batches = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), batches)  # [G, R, B, ...]
    step_keys = jnp.swapaxes(keys[:, 1:], 0, 1)  # [G, R, 2]

    def body(carry, xs):
        runs, counters = carry
        runs, counters, metrics = step(runs, *xs, counters)
        return (runs, counters), metrics

    return jax.lax.scan(body, (runs, counters), (batches, step_keys))


# -- the chunk -----------------------------------------------------------------------------------
def matmul_precision(config: TrainConfig):
    """The context of `config.matmul_precision` (none for "default")."""
    if config.matmul_precision == "default":
        return contextlib.nullcontext()
    return jax.default_matmul_precision(config.matmul_precision)


def scan_chunk(config: TrainConfig, iteration, length: int, summarise):
    """One training chunk of any algorithm: `length` iterations of `iteration(state, _) ->
    (state, outputs)` in one `lax.scan` under the config's matmul precision, then
    `summarise(outputs, state) -> {name: [R]}`. Returns (chunk, traces): `traces["chunk"]`
    counts how often the chunk was traced (the retrace guard)."""
    traces = {"chunk": 0}

    def chunk(state):
        traces["chunk"] += 1
        with matmul_precision(config):
            state, outputs = jax.lax.scan(iteration, state, None, length=length)
        return state, summarise(outputs, state)

    return chunk, traces


# -- statistics ----------------------------------------------------------------------------------
def episode_stats(env_state) -> dict:
    """Sums over the envs of one vmapped step (the `EpisodeMetrics` wrapper's fields): the
    episodes that ended, their returns, squared returns, lengths and successes, and the env
    reward. Every trainer collects these per iteration and reduces them with `episode_summary`."""
    m = env_state.metrics
    return {
        "episodes": jnp.sum(m["episode_done"]),
        "return_sum": jnp.sum(m["episode_return"]),
        "return_sq_sum": jnp.sum(m["episode_return"] ** 2),
        "length_sum": jnp.sum(m["episode_length"]),
        "success_sum": jnp.sum(m["episode_success"]),
        "env_reward_sum": jnp.sum(env_state.reward),
    }


def episode_summary(stats: dict, num_envs: int) -> dict:
    """A chunk's episode metrics per run from `episode_stats` leaves shaped [iterations, runs]
    (one env step of `num_envs` envs per iteration): NaN where no episode ended."""
    total = jax.tree.map(lambda x: jnp.sum(x, axis=0), stats)
    episodes = total["episodes"]
    safe = jnp.maximum(episodes, 1.0)
    mean_return = total["return_sum"] / safe
    return {
        "episodes": episodes,
        "episode_return_mean": jnp.where(episodes > 0, mean_return, jnp.nan),
        "episode_return_std": jnp.where(
            episodes > 0, jnp.sqrt(jnp.maximum(total["return_sq_sum"] / safe - mean_return**2, 0.0)), jnp.nan
        ),
        "episode_length_mean": jnp.where(episodes > 0, total["length_sum"] / safe, jnp.nan),
        "success_rate": jnp.where(episodes > 0, total["success_sum"] / safe, jnp.nan),
        "env_reward_per_step": total["env_reward_sum"] / (stats["episodes"].shape[0] * num_envs),
    }


def masked_mean(values, mask, axis=0):
    mask = mask.astype(jnp.float32)
    return jnp.sum(values * mask, axis=axis) / jnp.maximum(jnp.sum(mask, axis=axis), 1.0)


def update_summary(prefix: str, metrics: dict, actor_keys=("actor_loss", "entropy", "alpha_loss")) -> dict:
    """One agent's update metrics of a chunk ([iterations, grad_steps, R] leaves, with
    `critic_updated` and `actor_updated` flags) as means over the updates that happened:
    `actor_keys` over the actor's, the rest over the critic's; `<prefix>/updates` counts them."""
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), metrics)
    critic_mask, actor_mask = flat["critic_updated"], flat["actor_updated"]
    out = {f"{prefix}/updates": jnp.sum(critic_mask, axis=0)}
    for name, value in flat.items():
        if not name.endswith("_updated"):
            out[f"{prefix}/{name}"] = masked_mean(value, actor_mask if name in actor_keys else critic_mask)
    return out


def params_finite(tree) -> jax.Array:
    """[R] booleans: every leaf of a run-batched pytree is finite in that run (the NaN guard)."""
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x), axis=tuple(range(1, x.ndim))) for x in leaves]), axis=0)


def select_run(tree, index: int):
    """One run's slice of a run-batched pytree."""
    return jax.tree.map(lambda x: np.asarray(x)[index], tree)


def seed_keys(config: TrainConfig) -> jax.Array:
    """One PRNG key per run of the grid, in `config.grid` order."""
    return jnp.stack([jax.random.PRNGKey(seed) for seed, _ in config.grid])


def swept_values(config: TrainConfig) -> jax.Array:
    """[R] the swept hyperparameter of each run (a baseline's `run_values`)."""
    return jnp.asarray([value for _, value in config.grid], jnp.float32)
