"""Training wrappers: time limit, episode metrics, auto-reset and vmap.

Compose them with `wrap_for_training`. Unlike Brax's training wrappers:
- truncation and termination are separate flags (`info["truncated"]`, `info["terminated"]`);
- auto-reset draws a fresh random start for every episode (Brax reuses one start state per
  env) and keeps the true final observation in `info["final_obs"]`, so a learner can
  bootstrap through a truncation from the state the episode really reached.

Per-step outputs live in `info` (flags) and `metrics` (finished-episode statistics).
Counters that belong to an episode are zeroed by the wrapper that owns them when `done`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper

from ._base import f32


class TimeLimit(Wrapper):
    """Cuts episodes at `episode_length` steps, marking a truncation that is not a termination."""

    def __init__(self, env: Env, episode_length: int):
        super().__init__(env)
        self.episode_length = int(episode_length)

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        info = {**state.info, "steps": jnp.zeros((), jnp.int32), "terminated": f32(0.0), "truncated": f32(0.0)}
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        state = self.env.step(state, action)
        steps = state.info["steps"] + 1
        terminated = state.done
        truncated = f32((steps >= self.episode_length) & (terminated == 0))
        done = jnp.maximum(terminated, truncated)
        info = {
            **state.info,
            "steps": jnp.where(done > 0, 0, steps).astype(jnp.int32),
            "terminated": terminated,
            "truncated": truncated,
        }
        return state.replace(done=done, info=info)


class EpisodeMetrics(Wrapper):
    """Accumulates return, length and success (any success step) of the running episode.

    On the step that ends an episode, `metrics["episode_done"]` is 1 and
    `metrics["episode_return" | "episode_length" | "episode_success"]` hold its totals;
    on other steps all four are 0.
    """

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        zero = f32(0.0)
        info = {**state.info, "running_return": zero, "running_length": zero, "running_success": zero}
        metrics = {
            **state.metrics,
            "episode_done": zero,
            "episode_return": zero,
            "episode_length": zero,
            "episode_success": zero,
        }
        return state.replace(info=info, metrics=metrics)

    def step(self, state: State, action: jax.Array) -> State:
        state = self.env.step(state, action)
        ret = state.info["running_return"] + state.reward
        length = state.info["running_length"] + 1.0
        success = jnp.maximum(state.info["running_success"], state.info["success"])
        done = state.done
        keep = 1.0 - done
        info = {**state.info, "running_return": ret * keep, "running_length": length * keep, "running_success": success * keep}
        metrics = {
            **state.metrics,
            "episode_done": done,
            "episode_return": ret * done,
            "episode_length": length * done,
            "episode_success": success * done,
        }
        return state.replace(info=info, metrics=metrics)


class AutoReset(Wrapper):
    """Starts a fresh, randomly drawn episode where the last one ended.

    The observation returned on a `done` step is the first observation of the new episode;
    the observation the finished episode really reached is kept in `info["final_obs"]`.
    """

    def reset(self, rng: jax.Array) -> State:
        rng, reset_key = jax.random.split(rng)
        state = self.env.reset(reset_key)
        info = {**state.info, "final_obs": state.obs, "reset_key": rng}
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        next_key, reset_key = jax.random.split(state.info["reset_key"])
        state = self.env.step(state, action)
        fresh = self.env.reset(reset_key)
        done = state.done > 0

        def select(new, old):
            return jnp.where(jnp.reshape(done, done.shape + (1,) * (new.ndim - done.ndim)), new, old)

        pipeline_state = jax.tree.map(select, fresh.pipeline_state, state.pipeline_state)
        obs = select(fresh.obs, state.obs)
        info = {**state.info, "final_obs": state.obs, "reset_key": next_key}
        return state.replace(pipeline_state=pipeline_state, obs=obs, info=info)


class VmapWrapper(Wrapper):
    """Runs `batch_size` independent environments; `reset` splits its key into one per env."""

    def __init__(self, env: Env, batch_size: int):
        super().__init__(env)
        self.batch_size = int(batch_size)

    def reset(self, rng: jax.Array) -> State:
        return jax.vmap(self.env.reset)(jax.random.split(rng, self.batch_size))

    def step(self, state: State, action: jax.Array) -> State:
        return jax.vmap(self.env.step)(state, action)


def stagger_starts(state: State, key: jax.Array, episode_length: int) -> State:
    """Cuts each env's running episode at a uniformly drawn point of its time limit: a vmapped
    `TimeLimit` state whose step counters start at random in [0, episode_length), so the
    first episodes last 1 to episode_length steps, evenly spread (or end sooner, by
    termination). Later episodes start from 0 and run whole."""
    steps = state.info["steps"]
    offset = jax.random.randint(key, steps.shape, 0, int(episode_length), jnp.int32)
    return state.replace(info={**state.info, "steps": offset})


def wrap_for_training(env: Env, episode_length: int, num_envs: int | None = None) -> Env:
    """Time limit, episode metrics and auto-reset, then vmap over `num_envs` when given."""
    env = AutoReset(EpisodeMetrics(TimeLimit(env, episode_length)))
    return env if num_envs is None else VmapWrapper(env, num_envs)
