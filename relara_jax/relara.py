"""ReLara: both agents' SAC-style updates fused into one jitted scan.

`make_train(config)` returns a `Trainer` whose `chunk` is one jitted function: a `lax.scan`
over iterations; each iteration takes one vmapped step of `num_envs` environments, inserts
into both replay buffers, then runs `grad_steps` updates of the policy agent and then of the
reward agent (Algorithm 1's order, so the policy agent's target uses the most recently
updated reward agent). Nothing returns to the host inside a chunk.

The run axis. Every leaf of `TrainState.runs` has a leading axis of independent runs (the
seed × β grid); the per-run functions are vmapped over it and β is an array leaf. The
schedule counters (iterations, update counts) are shared by all runs and stay unbatched, so
burn-in, the policy-update frequency and the shaping window are real `lax.cond`s, not
selects that would compute both branches.
"""

from __future__ import annotations

import contextlib
import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import State as EnvState
from flax import struct

from relara_jax import buffer, envs
from relara_jax.config import AgentConfig, TrainConfig
from relara_jax.losses import Losses, make_losses, nstep_batch, reward_agent_obs
from relara_jax.networks import AgentNetworks, Normalized, policy_agent_networks, reward_agent_networks
from relara_jax.normalization import RunningStats, normalize, running_stats, update_stats


@struct.dataclass
class AgentState:
    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    log_alpha: jax.Array
    alpha_opt_state: Any


@struct.dataclass
class Hyper:
    """Per-run hyperparameters as array leaves, so vmap can carry a sweep of them: β, and the
    settings that `config.variants` may vary (`run_hyper` fills them from each run's config)."""

    beta: jax.Array
    gamma: jax.Array
    shaping_from: jax.Array  # int32: β weights r_S from this env step ...
    shaping_until: jax.Array  # ... until before this one (Table 3's halves; "always": [0, 2^31 - 1))
    batch_mean: jax.Array  # 1.0: the authors' batch-mean shaping (quirk 1); 0.0: per sample
    bootstrap_truncation: jax.Array  # 1.0: bootstrap through time limits; 0.0: the authors' code (quirk 2)
    policy_alpha_lr: jax.Array
    reward_alpha_lr: jax.Array


_ALWAYS_UNTIL = 2**31 - 1


def run_hyper(config: TrainConfig) -> dict[str, np.ndarray]:
    """Every run's `Hyper` fields ([R] arrays, `config.grid` order) from its variant's config."""
    rows = []
    for run, (_seed, beta) in enumerate(config.grid):  # beta: the run's own (its variant's, or the β grid's)
        c = config.variant_config(config.run_variant(run))
        active, half = c.reward_agent.active, c.total_steps // 2
        window = {"always": (0, _ALWAYS_UNTIL), "first_half": (0, half), "second_half": (half, _ALWAYS_UNTIL)}[active]
        rows.append(dict(
            beta=beta, gamma=c.gamma,
            shaping_from=window[0], shaping_until=window[1], batch_mean=float(c.shaping == "batch_mean"),
            bootstrap_truncation=float(c.bootstrap_truncation), policy_alpha_lr=c.policy_agent.alpha_lr,
            reward_alpha_lr=c.reward_agent.alpha_lr,
        ))
    ints = ("shaping_from", "shaping_until")
    return {k: np.asarray([r[k] for r in rows], np.int32 if k in ints else np.float32) for k in rows[0]}


@struct.dataclass
class RunState:
    policy_agent: AgentState
    reward_agent: AgentState | None
    policy_buffer: buffer.BufferState
    reward_buffer: buffer.BufferState | None
    env_state: EnvState
    action: jax.Array  # the policy agent's action a_t for env_state.obs, drawn at the last step
    key: jax.Array
    hyper: Hyper
    obs_norm: RunningStats | None = None  # `normalize_obs`: of every observation collected so far


@struct.dataclass
class Counters:
    """Shared schedule counters (unbatched)."""

    iteration: jax.Array  # iterations completed; env steps per run = iteration · num_envs
    policy_updates: jax.Array
    reward_updates: jax.Array


@struct.dataclass
class TrainState:
    runs: RunState
    counters: Counters


_adam = optax.scale_by_adam()  # torch.optim.Adam defaults; the learning rate is applied below


def _adam_step(params, opt_state, grads, lr):
    updates, opt_state = _adam.update(grads, opt_state, params)
    return optax.apply_updates(params, jax.tree.map(lambda u: -lr * u, updates)), opt_state


def _cond_or_zeros(pred, update, carry):
    """`update(carry) -> (carry, metrics)` where `pred` holds; else `carry` unchanged and zero
    metrics of the same structure. With an unbatched `pred` this stays a real `lax.cond`."""
    metrics_shape = jax.eval_shape(update, carry)[1]

    def skip(carry):
        return carry, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metrics_shape)

    return jax.lax.cond(pred, update, skip, carry)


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


def params_finite(tree) -> jax.Array:
    """[R] booleans: every leaf of a run-batched pytree is finite in that run (the NaN guard)."""
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x), axis=tuple(range(1, x.ndim))) for x in leaves]), axis=0)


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


def _masked_mean(values, mask, axis=0):
    mask = mask.astype(jnp.float32)
    return jnp.sum(values * mask, axis=axis) / jnp.maximum(jnp.sum(mask, axis=axis), 1.0)


@dataclasses.dataclass(frozen=True)
class Trainer:
    config: TrainConfig
    env: Any
    policy_networks: AgentNetworks
    reward_networks: AgentNetworks | None
    losses: Losses
    init: Any  # (keys [R, 2], `run_hyper(config)`) -> TrainState
    chunk: Any  # jitted TrainState -> (TrainState, metrics {name: [R]})
    policy_buffer_row: dict
    reward_buffer_row: dict | None
    traces: dict  # how many times `chunk` was traced (the retrace guard)

    def buffer_bytes(self) -> int:
        """Bytes of both replay buffers over the whole sweep."""
        c = self.config
        total = buffer.capacity_for(c.policy_agent.buffer_size, c.num_envs) * buffer.row_bytes(self.policy_buffer_row)
        if self.reward_buffer_row is not None:
            total += buffer.capacity_for(c.reward_agent.buffer_size, c.num_envs) * buffer.row_bytes(self.reward_buffer_row)
        return total * c.num_runs


def make_train(config: TrainConfig, task=None, episode_length: int | None = None) -> Trainer:
    """Builds the trainer for `config`. `task` replaces the registered env (probe tasks in tests)."""
    c = config
    if task is None:
        task = envs.make(c.env, **dict(c.env_overrides))
        episode_length = c.task_config().episode_length
    env = envs.wrap_for_training(task, episode_length, c.num_envs)
    low, high = task.action_bounds
    obs_size = task.observation_size
    action_size = task.action_size
    use_reward_agent = c.reward_agent.enabled
    use_action = c.reward_agent.input == "sa"

    dtype = jnp.dtype(c.compute_dtype)
    policy = policy_agent_networks(obs_size, low, high, c.policy_agent.hidden, dtype, c.policy_agent.critic_layer_norm)
    reward = (
        reward_agent_networks(
            obs_size + (action_size if use_action else 0), c.reward_agent.reward_scale, c.reward_agent.width,
            c.reward_agent.blocks, dtype, c.reward_agent.critic_layer_norm,
        )
        if use_reward_agent
        else None
    )
    losses = make_losses(policy, reward, reward_input=c.reward_agent.input)
    pa_cfg, ra_cfg = c.policy_agent, c.reward_agent
    pa_target_entropy = -float(action_size) if pa_cfg.target_entropy is None else float(pa_cfg.target_entropy)
    ra_target_entropy = -1.0 if ra_cfg.target_entropy is None else float(ra_cfg.target_entropy)
    pa_capacity = buffer.capacity_for(pa_cfg.buffer_size, c.num_envs)
    ra_capacity = buffer.capacity_for(ra_cfg.buffer_size, c.num_envs)

    zeros_obs = jnp.zeros((obs_size,), jnp.float32)
    zeros_action = jnp.zeros((action_size,), jnp.float32)
    zero = jnp.zeros((), jnp.float32)
    policy_row = dict(obs=zeros_obs, action=zeros_action, env_reward=zero, next_obs=zeros_obs, terminated=zero, truncated=zero)
    reward_row = (
        dict(policy_row, suggested_reward=zero, next_action=zeros_action) if use_reward_agent else None
    )

    # ---------------------------------------------------------------------------------------
    def init_agent(networks: AgentNetworks, agent_cfg: AgentConfig, key) -> AgentState:
        actor_params, critic_params = networks.init(key)
        log_alpha = jnp.full((), np.log(agent_cfg.alpha_init), jnp.float32)
        return AgentState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            actor_opt_state=_adam.init(actor_params),
            critic_opt_state=_adam.init(critic_params),
            log_alpha=log_alpha,
            alpha_opt_state=_adam.init(log_alpha),
        )

    def init_run(key, hyper) -> RunState:
        key_env, key_policy, key_reward, key_action, key_run = jax.random.split(key, 5)
        env_state = env.reset(key_env)
        if c.stagger_starts:
            env_state = envs.stagger_starts(env_state, jax.random.fold_in(key_env, 1), episode_length)
        # The first action: uniform during the burn-in; without one, `init` draws it from the
        # freshly initialised actor.
        action = policy.head.uniform(key_action, (c.num_envs,))
        return RunState(
            policy_agent=init_agent(policy, pa_cfg, key_policy),
            reward_agent=init_agent(reward, ra_cfg, key_reward) if use_reward_agent else None,
            policy_buffer=buffer.init(policy_row, pa_capacity),
            reward_buffer=buffer.init(reward_row, ra_capacity) if use_reward_agent else None,
            env_state=env_state,
            action=action,
            key=key_run,
            hyper=Hyper(**hyper),
            obs_norm=update_stats(running_stats((obs_size,)), env_state.obs) if c.normalize_obs else None,
        )

    def seen(run: RunState, obs):
        """An observation as the networks see it: normalised with the run's statistics, or raw."""
        return normalize(run.obs_norm, obs) if c.normalize_obs else obs

    def init(keys, hyper) -> TrainState:
        runs = jax.vmap(init_run)(keys, hyper)
        if pa_cfg.burn_in == 0:  # the first action needs the freshly initialised actor
            def first_action(run):
                key, sub = jax.random.split(run.key)
                action = policy.sample(run.policy_agent.actor_params, seen(run, run.env_state.obs), sub)[0]
                return run.replace(action=action, key=key)

            runs = jax.vmap(first_action)(runs)
        zero_count = jnp.zeros((), jnp.int32)
        return TrainState(runs=runs, counters=Counters(zero_count, zero_count, zero_count))

    # ---------------------------------------------------------------------------------------
    def collect(run: RunState, iteration):
        """One vmapped env step of one run; returns the run and per-step statistics."""
        key, key_suggest, key_next, key_uniform, key_update = jax.random.split(run.key, 5)
        env_steps = iteration * c.num_envs
        obs, action = run.env_state.obs, run.action

        # SUGGEST REWARD (stored for the reward agent; the policy agent never reads it)
        if use_reward_agent:
            suggestion = jax.lax.cond(
                env_steps < ra_cfg.burn_in,
                lambda: reward.head.uniform(key_suggest, (c.num_envs,)),
                lambda: reward.sample(
                    run.reward_agent.actor_params, reward_agent_obs(seen(run, obs), action, use_action), key_suggest
                )[0],
            )[..., 0]

        # STEP ENVIRONMENTS
        env_state = env.step(run.env_state, action)
        final_obs = env_state.info["final_obs"]
        if c.normalize_obs:  # every observation joins the statistics before a network sees it
            run = run.replace(obs_norm=update_stats(run.obs_norm, env_state.obs))

        # NEXT ACTION: drawn at s_{t+1}; the same noise at the true final observation gives
        # the next action the reward agent stores (identical unless the episode ended).
        def policy_next():
            params = run.policy_agent.actor_params
            taken = policy.sample(params, seen(run, env_state.obs), key_next)[0]
            at_final = policy.sample(params, seen(run, final_obs), key_next)[0]
            return taken, at_final

        def uniform_next():
            uniform = policy.head.uniform(key_uniform, (c.num_envs,))
            return uniform, uniform

        next_action, next_action_at_final = jax.lax.cond(
            env_steps + c.num_envs < pa_cfg.burn_in, uniform_next, policy_next
        )

        # STORE TRANSITIONS
        transition = dict(
            obs=obs,
            action=action,
            env_reward=env_state.reward,
            next_obs=final_obs,
            terminated=env_state.info["terminated"],
            truncated=env_state.info["truncated"],
        )
        policy_buffer = buffer.add(run.policy_buffer, transition)
        reward_buffer = (
            buffer.add(run.reward_buffer, dict(transition, suggested_reward=suggestion, next_action=next_action_at_final))
            if use_reward_agent
            else None
        )
        stats = episode_stats(env_state)
        if use_reward_agent:
            stats["suggestion_sum"] = jnp.sum(suggestion)
            stats["suggestion_sq_sum"] = jnp.sum(suggestion**2)
        run = run.replace(
            env_state=env_state,
            action=next_action,
            key=key,
            policy_buffer=policy_buffer,
            reward_buffer=reward_buffer,
        )
        return run, stats, key_update

    # ---------------------------------------------------------------------------------------
    def alpha_of(agent: AgentState, agent_cfg: AgentConfig):
        return jnp.exp(agent.log_alpha) if agent_cfg.entropy == "autotune" else jnp.zeros((), jnp.float32)

    def sac_update(agent: AgentState, agent_cfg: AgentConfig, target_entropy, critic_loss, actor_loss, batch,
                   update_index, key, alpha_lr):
        """One SAC update of one agent: critic, then (every `policy_frequency`) the actor and α
        `policy_frequency` times, then (every `target_frequency`) the Polyak target update."""
        key_critic, key_actor = jax.random.split(key)
        alpha = alpha_of(agent, agent_cfg)
        (_, critic_metrics), grads = jax.value_and_grad(critic_loss, has_aux=True)(
            agent.critic_params, agent.target_critic_params, agent.actor_params, alpha, key_critic
        )
        critic_params, critic_opt_state = _adam_step(agent.critic_params, agent.critic_opt_state, grads, agent_cfg.critic_lr)
        agent = agent.replace(critic_params=critic_params, critic_opt_state=critic_opt_state)

        def update_actor(agent):
            metrics = []
            for key_round in jax.random.split(key_actor, agent_cfg.policy_frequency):
                key_loss, key_alpha = jax.random.split(key_round)
                alpha = alpha_of(agent, agent_cfg)
                (_, actor_metrics), grads = jax.value_and_grad(actor_loss, has_aux=True)(
                    agent.actor_params, agent.critic_params, alpha, batch, key_loss
                )
                actor_params, actor_opt_state = _adam_step(agent.actor_params, agent.actor_opt_state, grads, agent_cfg.actor_lr)
                agent = agent.replace(actor_params=actor_params, actor_opt_state=actor_opt_state)
                alpha_loss = jnp.zeros((), jnp.float32)
                if agent_cfg.entropy == "autotune":
                    # α's loss uses log π of the just-updated actor, held fixed (CleanRL).
                    _, fresh = actor_loss(agent.actor_params, agent.critic_params, alpha, batch, key_alpha)
                    (alpha_loss, _), grad = jax.value_and_grad(losses.alpha, has_aux=True)(
                        agent.log_alpha, fresh["log_prob"], target_entropy
                    )
                    log_alpha, alpha_opt_state = _adam_step(agent.log_alpha, agent.alpha_opt_state, grad, alpha_lr)
                    agent = agent.replace(log_alpha=log_alpha, alpha_opt_state=alpha_opt_state)
                metrics.append((actor_metrics["actor_loss"], actor_metrics["entropy"], alpha_loss))
            actor_loss_v, entropy, alpha_loss_v = (jnp.mean(jnp.stack(x)) for x in zip(*metrics, strict=False))
            return agent, {"actor_loss": actor_loss_v, "entropy": entropy, "alpha_loss": alpha_loss_v, "actor_updated": jnp.ones(())}

        agent, actor_metrics = _cond_or_zeros(update_index % agent_cfg.policy_frequency == 0, update_actor, agent)

        def polyak(agent):
            tau = agent_cfg.tau
            target = jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, agent.target_critic_params, agent.critic_params)
            return agent.replace(target_critic_params=target)

        agent = jax.lax.cond(update_index % agent_cfg.target_frequency == 0, polyak, lambda a: a, agent)
        metrics = {**critic_metrics, **actor_metrics, "alpha": alpha_of(agent, agent_cfg), "critic_updated": jnp.ones(())}
        return agent, metrics

    def shaping_weight(hyper: Hyper, env_steps):
        """β inside the run's shaping window (Table 3), else 0. An update belongs to the env step
        whose transition was stored last, index `env_steps - 1` (Algorithm 1 updates after each
        step), so the updates after step `half - 1` are still the first half's."""
        step = env_steps - 1
        on = (step >= hyper.shaping_from) & (step < hyper.shaping_until)
        return hyper.beta * on.astype(jnp.float32)

    def update_policy_agent(run: RunState, batch, update_index, env_steps, key):
        reward_actor = run.reward_agent.actor_params if use_reward_agent else None
        hyper = run.hyper
        beta = shaping_weight(hyper, env_steps)

        def critic_loss(critic_params, target_params, actor_params, alpha, key):
            return losses.policy_critic(
                critic_params, target_params, actor_params, alpha, reward_actor, batch, key, beta, hyper.batch_mean,
            )

        return sac_update(
            run.policy_agent, pa_cfg, pa_target_entropy, critic_loss, losses.policy_actor, batch, update_index, key,
            hyper.policy_alpha_lr,
        )

    def update_reward_agent(run: RunState, batch, update_index, key):
        def critic_loss(critic_params, target_params, actor_params, alpha, key):
            return losses.reward_critic(critic_params, target_params, actor_params, alpha, batch, key)

        return sac_update(
            run.reward_agent, ra_cfg, ra_target_entropy, critic_loss, losses.reward_actor, batch, update_index, key,
            run.hyper.reward_alpha_lr,
        )

    def grad_step(run: RunState, batches, key, counters: Counters, env_steps, policy_learning, reward_learning):
        key_policy, key_reward = jax.random.split(key)
        policy_batch, reward_batch = batches

        # UPDATE POLICY AGENT
        def do_policy(run):
            agent, metrics = update_policy_agent(run, policy_batch, counters.policy_updates, env_steps, key_policy)
            return run.replace(policy_agent=agent), metrics

        run, policy_metrics = _cond_or_zeros(policy_learning, do_policy, run)
        metrics = {f"policy_agent/{k}": v for k, v in policy_metrics.items()}

        # UPDATE REWARD AGENT
        if use_reward_agent:
            def do_reward(run):
                agent, metrics = update_reward_agent(run, reward_batch, counters.reward_updates, key_reward)
                return run.replace(reward_agent=agent), metrics

            run, reward_metrics = _cond_or_zeros(reward_learning, do_reward, run)
            metrics.update({f"reward_agent/{k}": v for k, v in reward_metrics.items()})
        return run, metrics

    def sample_batches(run: RunState, key):
        """Each agent's `grad_steps` batches of `nstep_batch` form, observations as seen."""
        key_policy, key_reward = jax.random.split(key)

        def draw(buf, key, batch_size):
            runs = buffer.sample_sequences(buf, key, (c.grad_steps, batch_size), c.n_step, c.num_envs)
            fold = jax.vmap(nstep_batch, in_axes=(0, None, None))
            batch = fold(runs, run.hyper.gamma, run.hyper.bootstrap_truncation)
            return {k: seen(run, v) if k in ("obs", "next_obs", "step_obs") else v for k, v in batch.items()}

        policy_batch = draw(run.policy_buffer, key_policy, pa_cfg.batch_size)
        reward_batch = draw(run.reward_buffer, key_reward, ra_cfg.batch_size) if use_reward_agent else None
        return policy_batch, reward_batch

    # ---------------------------------------------------------------------------------------
    def iteration(state: TrainState, _):
        counters = state.counters
        # COLLECT
        runs, stats, update_keys = jax.vmap(collect, in_axes=(0, None))(state.runs, counters.iteration)
        env_steps = (counters.iteration + 1) * c.num_envs  # transitions stored per run so far
        policy_learning = env_steps > pa_cfg.burn_in
        reward_learning = (env_steps > ra_cfg.burn_in) if use_reward_agent else jnp.zeros((), bool)

        # UPDATE BOTH AGENTS, grad_steps times, on batches sampled up front
        def updates(carry):
            runs, counters = carry
            keys = jax.vmap(lambda k: jax.random.split(k, c.grad_steps + 1))(update_keys)  # [R, G + 1, 2]
            batches = jax.vmap(sample_batches)(runs, keys[:, 0])
            batches = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), batches)  # [G, R, B, ...]
            step_keys = jnp.swapaxes(keys[:, 1:], 0, 1)  # [G, R, 2]

            def body(carry, xs):
                runs, counters = carry
                step_batches, step_keys = xs
                runs, metrics = jax.vmap(grad_step, in_axes=(0, 0, 0, None, None, None, None))(
                    runs, step_batches, step_keys, counters, env_steps, policy_learning, reward_learning
                )
                counters = counters.replace(
                    policy_updates=counters.policy_updates + policy_learning.astype(jnp.int32),
                    reward_updates=counters.reward_updates + reward_learning.astype(jnp.int32),
                )
                return (runs, counters), metrics

            return jax.lax.scan(body, (runs, counters), (batches, step_keys))

        (runs, counters), metrics = _cond_or_zeros(policy_learning | reward_learning, updates, (runs, counters))
        counters = counters.replace(iteration=counters.iteration + 1)
        return TrainState(runs=runs, counters=counters), (stats, metrics)

    def summarise(stats, metrics):
        """Per-run chunk summaries ([R] each) from per-iteration outputs."""
        total = jax.tree.map(lambda x: jnp.sum(x, axis=0), stats)  # [R]
        out = episode_summary(stats, c.num_envs)
        if use_reward_agent:
            n = stats["episodes"].shape[0] * c.num_envs
            mean = total["suggestion_sum"] / n
            out["collected_suggestion_mean"] = mean
            out["collected_suggestion_std"] = jnp.sqrt(jnp.maximum(total["suggestion_sq_sum"] / n - mean**2, 0.0))
        # metrics leaves: [I, G, R]
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), metrics)
        for prefix in ("policy_agent", "reward_agent"):
            if f"{prefix}/critic_updated" not in flat:
                continue
            critic_mask = flat[f"{prefix}/critic_updated"]
            actor_mask = flat[f"{prefix}/actor_updated"]
            out[f"{prefix}/updates"] = jnp.sum(critic_mask, axis=0)
            for name, value in flat.items():
                if not name.startswith(prefix + "/") or name.endswith("_updated"):
                    continue
                short = name.split("/", 1)[1]
                mask = actor_mask if short in ("actor_loss", "entropy", "alpha_loss") else critic_mask
                out[name] = _masked_mean(value, mask)
        return out

    def finite_flags(runs: RunState):
        out = {"policy_agent/params_finite": params_finite((runs.policy_agent.actor_params, runs.policy_agent.critic_params))}
        if use_reward_agent:
            out["reward_agent/params_finite"] = params_finite((runs.reward_agent.actor_params, runs.reward_agent.critic_params))
        return out

    chunk, traces = scan_chunk(c, iteration, c.iterations_per_chunk,
                               lambda outputs, state: {**summarise(*outputs), **finite_flags(state.runs)})

    return Trainer(
        config=c,
        env=env,
        policy_networks=Normalized(policy, obs_size) if c.normalize_obs else policy,
        reward_networks=Normalized(reward, obs_size) if c.normalize_obs and use_reward_agent else reward,
        losses=losses,
        init=jax.jit(init),
        chunk=jax.jit(chunk, donate_argnums=0),
        policy_buffer_row=policy_row,
        reward_buffer_row=reward_row,
        traces=traces,
    )


def run_keys(config: TrainConfig) -> tuple[jax.Array, Any]:
    """One PRNG key per run of the grid, in `config.grid` order, and the runs' swept values:
    `run_hyper(config)` for ReLara and SAC, the [R] swept hyperparameter for the baselines."""
    keys = jnp.stack([jax.random.PRNGKey(seed) for seed, _ in config.grid])
    if config.algo in ("relara", "sac"):
        return keys, {k: jnp.asarray(v) for k, v in run_hyper(config).items()}
    return keys, jnp.asarray([value for _, value in config.grid], jnp.float32)


def select_run(tree, index: int):
    """One run's slice of a run-batched pytree."""
    return jax.tree.map(lambda x: np.asarray(x)[index], tree)
