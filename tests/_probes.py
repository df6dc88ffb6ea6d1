"""Tiny networks and probe tasks with answers that can be computed by hand."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from relara_jax.networks import AgentNetworks, TanhGaussian


class LinearActor(nn.Module):
    """mean = obs·W + b, a state-independent log-std: easy to mirror in NumPy."""

    action_size: int

    @nn.compact
    def __call__(self, obs):
        mean = nn.Dense(self.action_size, name="mean")(obs)
        log_std = self.param("log_std", lambda k, s: jnp.full(s, -0.5), (self.action_size,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


class LinearTwinQ(nn.Module):
    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], axis=-1)
        return jnp.stack([nn.Dense(1, name="q1")(x)[..., 0], nn.Dense(1, name="q2")(x)[..., 0]])


def linear_agent(obs_size: int, low, high) -> AgentNetworks:
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    return AgentNetworks(LinearActor(int(low.shape[0])), LinearTwinQ(), TanhGaussian(low, high), obs_size)


def np_actor(params, obs):
    p = params["params"]
    mean = obs @ np.asarray(p["mean"]["kernel"], np.float64) + np.asarray(p["mean"]["bias"], np.float64)
    log_std = np.broadcast_to(np.asarray(p["log_std"], np.float64), mean.shape)
    return mean, log_std


def np_q(params, obs, action):
    x = np.concatenate([obs, action], axis=-1)
    p = params["params"]
    return np.stack([x @ np.asarray(p[n]["kernel"], np.float64)[:, 0] + float(p[n]["bias"][0]) for n in ("q1", "q2")])


def np_sample(params, obs, eps, low, high):
    """The tanh-Gaussian sample and log-probability, written out in NumPy float64."""
    mean, log_std = np_actor(params, obs)
    std = np.exp(log_std)
    x = mean + std * eps
    y = np.tanh(x)
    scale, bias = (high - low) / 2.0, (high + low) / 2.0
    gauss = -0.5 * ((x - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    log_prob = np.sum(gauss - np.log(scale * (1 - y**2) + 1e-6), axis=-1)
    return y * scale + bias, log_prob


class ProbeTask(Env):
    """A pure-JAX task for tests: sizes as class attributes, actions in [-bound, bound], and
    `start(obs)` for the reset state (no physics; `success` in info as the training wrappers expect)."""

    observation_size, action_size, backend = 1, 1, "jax"
    bound = 1.0

    @property
    def action_bounds(self):
        return (np.full((self.action_size,), -self.bound, np.float32),
                np.full((self.action_size,), self.bound, np.float32))

    @staticmethod
    def start(obs) -> State:
        zero = jnp.zeros((), jnp.float32)
        return State(None, obs, zero, zero, {}, {"success": zero})


class TwoStateProbe(ProbeTask):
    """Reward 1 on every step; the observation, drawn at reset and then fixed, says whether
    the episode terminates after every step ([1]) or runs on until the time limit ([0]).

    With α = 0 the soft Q is known by hand: Q([1]) = 1; Q([0]) = 1/(1-γ) when bootstrapping
    goes through the truncation, and 1/(1 - γ(1 - 1/T)) when the limit T counts as terminal.
    """

    def reset(self, rng):
        return self.start(jax.random.bernoulli(rng, 0.5, (1,)).astype(jnp.float32))

    def step(self, state, action):
        one = jnp.ones((), jnp.float32)
        return state.replace(reward=one, done=state.obs[0], info={**state.info, "success": one})


def f64(tree):
    """A copy of a pytree (or one array) as NumPy float64, for references computed outside JAX."""
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def constant_heads(actor_params, **biases):
    """A copy of an actor's parameters with each named head (`mean`, `log_std`) made constant:
    kernel 0 and the given bias, so the head gives that value at every input."""
    params = jax.tree.map(np.array, actor_params)
    for name, bias in biases.items():
        head = params["params"][name]
        head["kernel"] = np.zeros_like(head["kernel"])
        head["bias"] = np.full_like(head["bias"], bias)
    return params


def keys_of(key, n):
    return list(jax.random.split(key, n))


def two_chunks_then_runner(trainer, config) -> dict:
    """The smoke-sweep fixture of the trainer tests: a fresh state (`first`: its runs as NumPy),
    two direct chunks (`traces_after_two`: traces counted after them, for the retrace guard),
    then a whole `runner.train` of the config with the same trainer (`result`)."""
    from relara_jax import runner
    from relara_jax.algos import run_keys

    state = trainer.init(*run_keys(config))
    first = jax.tree.map(np.asarray, state.runs)
    state, _ = trainer.chunk(state)
    state, _ = trainer.chunk(state)
    traces_after_two = trainer.traces["chunk"]
    result = runner.train(config, write=False, trainer=trainer)
    return dict(config=config, trainer=trainer, first=first, traces_after_two=traces_after_two, result=result)
