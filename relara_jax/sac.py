"""One SAC-style agent (Haarnoja et al. 2018, as CleanRL's `sac_continuous_action.py`): its
state, its initialisation and one update. Both of ReLara's agents are such agents; `relara.py`
gives each its critic loss.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from relara_jax import loop
from relara_jax.config import AgentConfig
from relara_jax.networks import AgentNetworks


@struct.dataclass
class AgentState:
    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    log_alpha: jax.Array
    alpha_opt_state: Any


def target_entropy(agent_cfg: AgentConfig, default: float) -> float:
    """The configured target entropy, or `default`: -|A| for the PA, -1 for the RA (the authors' run script)."""
    return default if agent_cfg.target_entropy is None else float(agent_cfg.target_entropy)


def init(networks: AgentNetworks, agent_cfg: AgentConfig, key) -> AgentState:
    actor_params, critic_params = networks.init(key)
    log_alpha = jnp.full((), np.log(agent_cfg.alpha_init), jnp.float32)
    return AgentState(actor_params, critic_params, critic_params, loop.adam.init(actor_params),
                      loop.adam.init(critic_params), log_alpha, loop.adam.init(log_alpha))


def update(agent: AgentState, agent_cfg: AgentConfig, entropy_target, critic_loss, actor_loss, alpha_loss, batch,
           update_index, key, alpha_lr):
    """One SAC update of one agent: the critic; every `policy_frequency` updates, the actor and
    α `policy_frequency` times; every `target_frequency`, the Polyak target update."""
    autotune = agent_cfg.entropy == "autotune"

    def alpha_of(agent):
        return jnp.exp(agent.log_alpha) if autotune else jnp.zeros((), jnp.float32)

    key_critic, key_actor = jax.random.split(key)
    (_, critic_metrics), grads = jax.value_and_grad(critic_loss, has_aux=True)(
        agent.critic_params, agent.target_critic_params, agent.actor_params, alpha_of(agent), key_critic)
    critic_params, critic_opt_state = loop.adam_step(agent.critic_params, agent.critic_opt_state, grads, agent_cfg.critic_lr)
    agent = agent.replace(critic_params=critic_params, critic_opt_state=critic_opt_state)

    def update_actor(agent):
        metrics = []
        for key_round in jax.random.split(key_actor, agent_cfg.policy_frequency):
            key_loss, key_alpha = jax.random.split(key_round)
            alpha = alpha_of(agent)
            (_, actor_metrics), grads = jax.value_and_grad(actor_loss, has_aux=True)(
                agent.actor_params, agent.critic_params, alpha, batch, key_loss)
            actor_params, actor_opt_state = loop.adam_step(agent.actor_params, agent.actor_opt_state, grads, agent_cfg.actor_lr)
            agent = agent.replace(actor_params=actor_params, actor_opt_state=actor_opt_state)
            loss_alpha = jnp.zeros((), jnp.float32)
            if autotune:  # α's loss uses log π of the just-updated actor, held fixed (CleanRL)
                _, fresh = actor_loss(agent.actor_params, agent.critic_params, alpha, batch, key_alpha)
                (loss_alpha, _), grad = jax.value_and_grad(alpha_loss, has_aux=True)(
                    agent.log_alpha, fresh["log_prob"], entropy_target)
                log_alpha, alpha_opt_state = loop.adam_step(agent.log_alpha, agent.alpha_opt_state, grad, alpha_lr)
                agent = agent.replace(log_alpha=log_alpha, alpha_opt_state=alpha_opt_state)
            metrics.append((actor_metrics["actor_loss"], actor_metrics["entropy"], loss_alpha))
        loss, entropy, loss_alpha = (jnp.mean(jnp.stack(x)) for x in zip(*metrics, strict=True))
        return agent, {"actor_loss": loss, "entropy": entropy, "alpha_loss": loss_alpha, "actor_updated": jnp.ones(())}

    agent, actor_metrics = loop.cond_or_zeros(update_index % agent_cfg.policy_frequency == 0, update_actor, agent)
    agent = jax.lax.cond(update_index % agent_cfg.target_frequency == 0, lambda a: a.replace(
        target_critic_params=loop.polyak(a.target_critic_params, a.critic_params, agent_cfg.tau)), lambda a: a, agent)
    return agent, {**critic_metrics, **actor_metrics, "alpha": alpha_of(agent), "critic_updated": jnp.ones(())}
