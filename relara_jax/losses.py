"""The losses of both agents, each a function of params and a batch, testable alone.

Built by `make_losses(policy_networks, reward_networks, reward_input=...)`. Each loss returns
`(scalar, metrics)`. Notation follows the paper: β weights the suggested reward r_S,
γ discounts, α is the entropy temperature.

Policy agent (PA) critic target (paper Eq. 5):
    y = r_E + β·r_S(s, a) + γ·(1 - d)·(min Q'(s', a') - α·log π(a'|s')),   a' ~ π_PA(·|s')
with r_S sampled per sample from the *current* reward agent actor at update time.
`batch_mean=True` (config `shaping=batch_mean`) reproduces the authors' code (quirk 1): there r_E [B] + r_S [B, 1]
broadcasts to [B, B], so the critic regresses onto the batch mean of r_S; the loss value
equals that broadcast MSE exactly (it differs from the mean form by the constant β²·Var(r_S)).

Reward agent (RA) critic target, on the environment reward only:
    y = r_E + γ·(1 - d)·(min Q'_RA(o', r'_S) - α_RA·log π_RA(r'_S|o')),  o' = (s', a')
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from relara_jax.networks import AgentNetworks


def discount_mask(batch, bootstrap_truncation):
    """1 - d: bootstrapping goes through a truncation and stops at a termination. With
    `bootstrap_truncation` false a time limit counts as terminal (the authors' code, quirk 2).
    `bootstrap_truncation` may be a traced per-run value (1.0 / 0.0)."""
    as_terminal = jnp.maximum(batch["terminated"], batch["truncated"])
    done = jnp.where(jnp.asarray(bootstrap_truncation, bool), batch["terminated"], as_terminal)
    return 1.0 - done


def reward_agent_obs(obs, action, use_action: bool):
    """The reward agent's observation: (s, a) for R(s, a), s alone for R(s)."""
    return jnp.concatenate([obs, action], axis=-1) if use_action else obs


@dataclasses.dataclass(frozen=True)
class Losses:
    policy_critic: Callable
    reward_critic: Callable
    policy_actor: Callable
    reward_actor: Callable
    alpha: Callable
    suggested_reward: Callable


def make_losses(policy: AgentNetworks, reward: AgentNetworks | None, *, reward_input: str) -> Losses:
    use_action = reward_input == "sa"

    def suggested_reward(reward_actor_params, obs, action, key):
        """r_S ~ π_RA(·|s, a), one sample per row, shape [B]."""
        suggestion, _ = reward.sample(reward_actor_params, reward_agent_obs(obs, action, use_action), key)
        return suggestion[..., 0]

    def soft_target(networks, target_critic_params, actor_params, alpha, next_obs, key):
        next_action, next_log_prob = networks.sample(actor_params, next_obs, key)
        next_q = networks.critic.apply(target_critic_params, next_obs, next_action)
        return jnp.min(next_q, axis=0) - alpha * next_log_prob

    def twin_mse(networks, critic_params, obs, action, target):
        q = networks.critic.apply(critic_params, obs, action)  # [2, B]
        per_critic = jnp.mean((q - target[None]) ** 2, axis=-1)
        return jnp.sum(per_critic), q

    def policy_critic(critic_params, target_critic_params, actor_params, alpha, reward_actor_params, batch, key,
                      beta, gamma, discount_mask, batch_mean=False):
        """SAC critic loss of the PA, with the shaping term β·r_S (β = 0 gives plain SAC).
        `batch_mean` (a bool, or a traced per-run 1.0 / 0.0) picks the authors' batch-mean shaping."""
        key_next, key_shaping = jax.random.split(key)
        soft_next = soft_target(policy, target_critic_params, actor_params, alpha, batch["next_obs"], key_next)
        target = batch["env_reward"] + gamma * discount_mask * soft_next
        metrics = {}
        shaping_variance = 0.0
        if reward_actor_params is not None:
            r_s = suggested_reward(reward_actor_params, batch["obs"], batch["action"], key_shaping)
            batch_mean = jnp.asarray(batch_mean, bool)
            target = target + beta * jnp.where(batch_mean, jnp.mean(r_s), r_s)
            shaping_variance = jnp.where(batch_mean, beta**2 * jnp.var(r_s), 0.0)
            metrics.update(suggested_reward_mean=jnp.mean(r_s), suggested_reward_std=jnp.std(r_s))
        target = jax.lax.stop_gradient(target)
        loss, q = twin_mse(policy, critic_params, batch["obs"], batch["action"], target)
        loss = loss + 2.0 * shaping_variance
        metrics.update(critic_loss=loss, q_mean=jnp.mean(q))
        return loss, metrics

    def reward_critic(critic_params, target_critic_params, actor_params, alpha, batch, key, gamma, discount_mask):
        obs = reward_agent_obs(batch["obs"], batch["action"], use_action)
        next_obs = reward_agent_obs(batch["next_obs"], batch["next_action"], use_action)
        soft_next = soft_target(reward, target_critic_params, actor_params, alpha, next_obs, key)
        target = jax.lax.stop_gradient(batch["env_reward"] + gamma * discount_mask * soft_next)
        loss, q = twin_mse(reward, critic_params, obs, batch["suggested_reward"][..., None], target)
        return loss, {"critic_loss": loss, "q_mean": jnp.mean(q)}

    def actor(networks, actor_params, critic_params, alpha, obs, key):
        """mean(α·log π(a|s) - min Q(s, a)), a ~ π(·|s) reparameterised."""
        action, log_prob = networks.sample(actor_params, obs, key)
        q = jnp.min(networks.critic.apply(critic_params, obs, action), axis=0)
        loss = jnp.mean(alpha * log_prob - q)
        return loss, {"actor_loss": loss, "entropy": -jnp.mean(log_prob), "log_prob": log_prob}

    def policy_actor(actor_params, critic_params, alpha, batch, key):
        return actor(policy, actor_params, critic_params, alpha, batch["obs"], key)

    def reward_actor(actor_params, critic_params, alpha, batch, key):
        obs = reward_agent_obs(batch["obs"], batch["action"], use_action)
        return actor(reward, actor_params, critic_params, alpha, obs, key)

    def alpha(log_alpha, log_prob, target_entropy):
        """mean(-exp(log α)·(log π + target entropy)), with log π held fixed."""
        loss = jnp.mean(-jnp.exp(log_alpha) * (jax.lax.stop_gradient(log_prob) + target_entropy))
        return loss, {"alpha_loss": loss}

    return Losses(policy_critic, reward_critic, policy_actor, reward_actor, alpha, suggested_reward)
