"""TD3 (Fujimoto et al. 2018) as one jitted scan: the `algo=td3` baseline.

The algorithm is CleanRL's `td3_continuous_action.py` (v1.0); the defaults live in
`TD3Config` below and come from that script's arguments:
- `exploration_noise=0.1` (`--exploration-noise`; SWEPT here, one value per run),
  `learning_rate=3e-4` (`--learning-rate`, one Adam for both critics, one for the actor),
  `batch_size=256` (`--batch-size`), `buffer_size=1e6` (`--buffer-size`),
  `learning_starts=25e3` (`--learning-starts`), `tau=0.005` (`--tau`),
  `policy_noise=0.2` (`--policy-noise`), `noise_clip=0.5` (`--noise-clip`),
  `policy_frequency=2` (`--policy-frequency`), `hidden=(256, 256)` (its `Actor` and
  `QNetwork`: two 256-unit ReLU layers); `gamma=0.99` (`--gamma`) is `TrainConfig.gamma`.
- Networks as CleanRL's: the actor is `tanh(MLP(s))·scale + bias` onto the action bounds,
  each critic an MLP of `concat(s, a)`; PyTorch's default initialisation (`TorchDense`).
- Actions: uniform over the bounds for the first `learning_starts` env steps of a run (in
  whole iterations of `num_envs` steps), then `clip(μ(s) + N(0, (exploration_noise·scale)²),
  low, high)`.
- Critic target: `y = r + γ·mask·min_i Q'_i(s', clip(μ'(s') + clip(N(0, policy_noise²),
  ±noise_clip)·scale, low, high))`; critic loss `MSE(Q_1, y) + MSE(Q_2, y)`; actor loss
  `-mean Q_1(s, μ(s))`, with the critic just updated. The actor and the three target
  networks (Polyak, τ) update after every `policy_frequency`-th critic update (the 2nd, 4th,
  ...: Fujimoto's `total_it % policy_freq == 0`, which CleanRL's `global_step` reproduces
  with one update per step).

Where this differs from the CleanRL script, on purpose:
- `mask` bootstraps through a truncation (the true final observation is stored, as CleanRL's
  `real_next_obs`) and stops at a termination; `bootstrap_truncation=False` treats a time
  limit as terminal instead (`losses.discount_mask`).
- Vectorised envs: one iteration steps `num_envs` envs and then takes `grad_steps` updates
  (CleanRL: one env, one update per step). Updates start once more than `learning_starts`
  transitions per run are stored (CleanRL: `global_step > learning_starts`).
- The exploration noise is drawn per env and per action dimension (CleanRL draws one
  vector of shape `action_scale` and adds it to every env), and the target action is clipped
  to each dimension's bounds (CleanRL clips to `low[0], high[0]`).

The run axis is as in `relara_jax.relara`: every leaf of `TrainState.runs` is batched over the
seed × exploration_noise grid, the noise is an array leaf, and the shared counters stay
unbatched, so the learning start and the delayed update are real `lax.cond`s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State as EnvState
from flax import struct

from relara_jax import buffer, checks, envs, loop
from relara_jax.loop import polyak
from relara_jax.losses import discount_mask
from relara_jax.networks import MLPTrunk, TanhGaussian, TorchDense, TwinQ

if TYPE_CHECKING:  # the config imports these settings, so this module imports it only for annotations
    from relara_jax.config import TrainConfig


run_values = loop.swept_values  # `init` takes the runs' exploration noise


@dataclasses.dataclass(frozen=True)
class TD3Config:
    """CleanRL `td3_continuous_action.py` (v1.0) defaults."""

    exploration_noise: tuple[float, ...] = (0.1,)  # SWEPT; std of the Gaussian action noise, × action scale
    learning_rate: float = 3e-4  # actor and critics (Adam)
    batch_size: int = 256
    buffer_size: int = 1_000_000
    learning_starts: int = 25_000  # env steps of uniform random actions before updates start
    tau: float = 0.005
    policy_noise: float = 0.2  # target policy smoothing noise std, × action scale
    noise_clip: float = 0.5  # clip of that noise, × action scale
    policy_frequency: int = 2  # actor and target updates every this many critic updates
    hidden: tuple[int, ...] = (256, 256)


RULES = {"exploration_noise": checks.NON_NEGATIVE, "learning_rate": checks.POSITIVE, "batch_size": checks.POSITIVE_INT,
         "buffer_size": checks.POSITIVE_INT, "learning_starts": checks.NON_NEGATIVE, "tau": checks.UNIT,
         "policy_noise": checks.NON_NEGATIVE, "noise_clip": checks.NON_NEGATIVE, "policy_frequency": checks.POSITIVE_INT}


def check_run(config: TrainConfig) -> None:
    """What `algo=td3` needs of the rest of the config."""
    checks.check_buffer("td3", config.td3.buffer_size, config.td3.batch_size, config.num_envs)


# -- networks ---------------------------------------------------------------------------------
class DeterministicActor(nn.Module):
    """CleanRL's TD3 `Actor` before its tanh: an MLP trunk and a linear head (pre-activation)."""

    hidden: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, obs):
        return TorchDense(self.action_size, name="mu")(MLPTrunk(tuple(self.hidden))(obs))


@dataclasses.dataclass(frozen=True)
class TD3Networks:
    """The deterministic actor μ (tanh onto `[low, high]`) and the twin critic Q_1, Q_2 ([2, B])."""

    actor: nn.Module  # obs -> pre-tanh action
    critic: nn.Module  # (obs, action) -> Q-values [2, ...]
    low: np.ndarray
    high: np.ndarray
    obs_size: int

    @property
    def action_size(self) -> int:
        return int(self.low.shape[0])

    @property
    def head(self) -> TanhGaussian:
        """The action bounds' tanh rescaling, shared with the SAC agents (its Gaussian is unused)."""
        return TanhGaussian(self.low, self.high)

    @property
    def scale(self):
        return self.head.scale

    def init(self, key):
        """(actor_params, critic_params) of a fresh agent."""
        key_actor, key_critic = jax.random.split(key)
        obs = jnp.zeros((1, self.obs_size))
        action = jnp.zeros((1, self.action_size))
        return self.actor.init(key_actor, obs), self.critic.init(key_critic, obs, action)

    def mode(self, actor_params, obs):
        """μ(s): the deterministic action, inside the bounds."""
        return self.head.mode(self.actor.apply(actor_params, obs))

    def clip(self, action):
        return jnp.clip(action, jnp.asarray(self.low), jnp.asarray(self.high))

    def uniform(self, key, shape):
        return self.head.uniform(key, shape)


def td3_networks(obs_size: int, low, high, hidden: Sequence[int] = (256, 256)) -> TD3Networks:
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    hidden = tuple(hidden)
    return TD3Networks(
        actor=DeterministicActor(hidden, int(low.shape[0])),
        critic=TwinQ(lambda: MLPTrunk(hidden)),
        low=low,
        high=high,
        obs_size=obs_size,
    )


# -- losses (module-level, testable alone) ------------------------------------------------------
def smoothed_target_action(networks: TD3Networks, target_actor_params, next_obs, key, policy_noise, noise_clip):
    """Target policy smoothing: clip(μ'(s') + clip(ε, ±noise_clip)·scale, low, high), ε ~ N(0, policy_noise²)."""
    target_action = networks.mode(target_actor_params, next_obs)
    noise = jnp.clip(jax.random.normal(key, target_action.shape) * policy_noise, -noise_clip, noise_clip)
    return networks.clip(target_action + noise * networks.scale)


def critic_target(networks: TD3Networks, target_actor_params, target_critic_params, batch, key, *, gamma, mask,
                  policy_noise, noise_clip):
    """y = r + γ·mask·min_i Q'_i(s', ã'), with ã' the smoothed target action; shape [B], no gradient."""
    next_action = smoothed_target_action(networks, target_actor_params, batch["next_obs"], key, policy_noise, noise_clip)
    next_q = jnp.min(networks.critic.apply(target_critic_params, batch["next_obs"], next_action), axis=0)
    return jax.lax.stop_gradient(batch["reward"] + gamma * mask * next_q)


def critic_loss(networks: TD3Networks, critic_params, batch, target):
    """MSE(Q_1(s, a), y) + MSE(Q_2(s, a), y) (CleanRL's `qf1_loss + qf2_loss`)."""
    q = networks.critic.apply(critic_params, batch["obs"], batch["action"])  # [2, B]
    loss = jnp.sum(jnp.mean((q - jax.lax.stop_gradient(target)[None]) ** 2, axis=-1))
    return loss, {"critic_loss": loss, "q_mean": jnp.mean(q), "target_q_mean": jnp.mean(target)}


def actor_loss(networks: TD3Networks, actor_params, critic_params, obs):
    """-mean Q_1(s, μ(s)): the deterministic policy gradient through the first critic only."""
    q1 = networks.critic.apply(critic_params, obs, networks.mode(actor_params, obs))[0]
    loss = -jnp.mean(q1)
    return loss, {"actor_loss": loss}


# -- state ---------------------------------------------------------------------------------------
@struct.dataclass
class AgentState:
    actor_params: Any
    critic_params: Any
    target_actor_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any


@struct.dataclass
class Hyper:
    """Per-run hyperparameters as array leaves (vmapped)."""

    exploration_noise: jax.Array  # std of the action noise, × action scale


@struct.dataclass
class RunState:
    policy_agent: AgentState
    reward_agent: None  # always None: TD3 has no reward agent (checkpoints and evaluation look)
    policy_buffer: buffer.BufferState
    env_state: EnvState
    key: jax.Array
    hyper: Hyper


@struct.dataclass
class Counters:
    """Shared schedule counters (unbatched)."""

    iteration: jax.Array  # iterations completed; env steps per run = iteration · num_envs
    critic_updates: jax.Array  # critic updates per run so far; the actor updates every policy_frequency-th


def init_agent(networks: TD3Networks, key) -> AgentState:
    actor_params, critic_params = networks.init(key)
    return AgentState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=actor_params,
        target_critic_params=critic_params,
        actor_opt_state=loop.adam.init(actor_params),
        critic_opt_state=loop.adam.init(critic_params),
    )


def make_update(networks: TD3Networks, config: TrainConfig):
    """`update(agent, batch, key, critic_updates) -> (agent, metrics)`: one TD3 gradient step of one
    run. `critic_updates` counts the critic updates including this one (unbatched); when it is a
    multiple of `td3.policy_frequency` the actor and the targets update too (a real `lax.cond`)."""
    t = config.td3

    def update(agent: AgentState, batch, key, critic_updates):
        # UPDATE CRITICS
        mask = discount_mask(batch, config.bootstrap_truncation)
        target = critic_target(networks, agent.target_actor_params, agent.target_critic_params, batch, key,
                               gamma=config.gamma, mask=mask, policy_noise=t.policy_noise, noise_clip=t.noise_clip)
        (_, critic_metrics), grads = jax.value_and_grad(critic_loss, argnums=1, has_aux=True)(
            networks, agent.critic_params, batch, target
        )
        critic_params, critic_opt_state = loop.adam_step(agent.critic_params, agent.critic_opt_state, grads, t.learning_rate)
        agent = agent.replace(critic_params=critic_params, critic_opt_state=critic_opt_state)

        # DELAYED UPDATE: ACTOR, THEN TARGETS
        def delayed(agent: AgentState):
            (_, metrics), grads = jax.value_and_grad(actor_loss, argnums=1, has_aux=True)(
                networks, agent.actor_params, agent.critic_params, batch["obs"]
            )
            actor_params, actor_opt_state = loop.adam_step(agent.actor_params, agent.actor_opt_state, grads, t.learning_rate)
            agent = agent.replace(
                actor_params=actor_params,
                actor_opt_state=actor_opt_state,
                target_actor_params=polyak(agent.target_actor_params, actor_params, t.tau),
                target_critic_params=polyak(agent.target_critic_params, agent.critic_params, t.tau),
            )
            return agent, {**metrics, "actor_updated": jnp.ones((), jnp.float32)}

        agent, actor_metrics = loop.cond_or_zeros(critic_updates % t.policy_frequency == 0, delayed, agent)
        return agent, {**critic_metrics, **actor_metrics, "critic_updated": jnp.ones((), jnp.float32)}

    return update


# -- the trainer -----------------------------------------------------------------------------------
def make_train(config: TrainConfig, task=None, episode_length: int | None = None) -> loop.Trainer:
    """Builds the TD3 trainer for `config`. `task` replaces the registered env (probe tasks in tests)."""
    c, t = config, config.td3
    if task is None:
        task = envs.make(c.env, **dict(c.env_overrides))
        episode_length = c.task_config().episode_length
    env = envs.wrap_for_training(task, episode_length, c.num_envs)
    low, high = task.action_bounds
    networks = td3_networks(task.observation_size, low, high, t.hidden)
    update = make_update(networks, c)
    capacity = buffer.capacity_for(t.buffer_size, c.num_envs)

    zeros_obs = jnp.zeros((task.observation_size,), jnp.float32)
    zero = jnp.zeros((), jnp.float32)
    row = dict(obs=zeros_obs, action=jnp.zeros((task.action_size,), jnp.float32), reward=zero, next_obs=zeros_obs,
               terminated=zero, truncated=zero)

    # -------------------------------------------------------------------------------------------
    def init_run(key, exploration_noise) -> RunState:
        key_env, key_agent, key_run = jax.random.split(key, 3)
        return RunState(
            policy_agent=init_agent(networks, key_agent),
            reward_agent=None,
            policy_buffer=buffer.init(row, capacity),
            env_state=env.reset(key_env),
            key=key_run,
            hyper=Hyper(exploration_noise=jnp.asarray(exploration_noise, jnp.float32)),
        )

    def init(keys, exploration_noise) -> loop.TrainState:
        runs = jax.vmap(init_run)(keys, exploration_noise)
        zero_count = jnp.zeros((), jnp.int32)
        return loop.TrainState(runs=runs, counters=Counters(iteration=zero_count, critic_updates=zero_count))

    # -------------------------------------------------------------------------------------------
    def collect(run: RunState, iteration):
        """One vmapped env step of one run; returns the run, per-step statistics and an update key."""
        key, key_action, key_update = jax.random.split(run.key, 3)
        obs = run.env_state.obs

        # ACT: uniform for the first learning_starts env steps, then μ(s) + Gaussian noise
        def explore():
            noise = jax.random.normal(key_action, obs.shape[:1] + networks.low.shape)
            action = networks.mode(run.policy_agent.actor_params, obs)
            return networks.clip(action + noise * run.hyper.exploration_noise * networks.scale)

        action = jax.lax.cond(
            iteration * c.num_envs < t.learning_starts, lambda: networks.uniform(key_action, (c.num_envs,)), explore
        )

        # STEP ENVIRONMENTS
        env_state = env.step(run.env_state, action)

        # STORE TRANSITIONS (next_obs: the true last observation where an episode ended)
        transition = dict(obs=obs, action=action, reward=env_state.reward, next_obs=env_state.info["final_obs"],
                          terminated=env_state.info["terminated"], truncated=env_state.info["truncated"])
        run = run.replace(env_state=env_state, key=key, policy_buffer=buffer.add(run.policy_buffer, transition))
        return run, loop.episode_stats(env_state), key_update

    def iteration(state: loop.TrainState, _):
        counters = state.counters
        # COLLECT
        runs, stats, update_keys = jax.vmap(collect, in_axes=(0, None))(state.runs, counters.iteration)
        learning = (counters.iteration + 1) * c.num_envs > t.learning_starts  # transitions stored per run

        # UPDATE, grad_steps times, on batches sampled up front
        def sample(run, key):
            return buffer.sample(run.policy_buffer, key, (c.grad_steps, t.batch_size))

        def step(runs, batch, key, counters):
            critic_updates = counters.critic_updates + 1
            agents, metrics = jax.vmap(update, in_axes=(0, 0, 0, None))(runs.policy_agent, batch, key, critic_updates)
            return runs.replace(policy_agent=agents), counters.replace(critic_updates=critic_updates), metrics

        def updates(carry):
            return loop.replay_updates(*carry, update_keys, c.grad_steps, sample, step)

        (runs, counters), metrics = loop.cond_or_zeros(learning, updates, (runs, counters))
        counters = counters.replace(iteration=counters.iteration + 1)
        return loop.TrainState(runs=runs, counters=counters), (stats, metrics)

    def summarise(stats, metrics, runs: RunState):
        out = {**loop.episode_summary(stats, c.num_envs), **loop.update_summary("policy_agent", metrics, ("actor_loss",))}
        out["policy_agent/actor_updates"] = jnp.sum(metrics["actor_updated"], axis=(0, 1))
        agent = runs.policy_agent
        out["policy_agent/params_finite"] = loop.params_finite(
            (agent.actor_params, agent.critic_params, agent.target_actor_params, agent.target_critic_params)
        )
        return out

    chunk, traces = loop.scan_chunk(c, iteration, c.iterations_per_chunk,
                               lambda outputs, state: summarise(*outputs, state.runs))

    return loop.jitted_trainer(c, env, networks, init, chunk, traces, capacity * buffer.row_bytes(row) * c.num_runs,
                               update=update)
