"""The update schedule of both SAC-style agents, observed through the fused trainer one update
at a time: Polyak target updates every `target_frequency` updates with τ, `policy_frequency`
actor (and α) rounds every `policy_frequency` updates, the entropy targets (−|A| for the
policy agent, −1 for the reward agent, α = 0 with `entropy=off`), and the policy agent's
shaping term drawn from the reward agent as it is at that very update.

`sac_update` is a closure inside `make_train`, so these tests drive `trainer.chunk` with
`num_envs=1`, `grad_steps=1` and one (or two) iterations per chunk: each chunk is one update
of each agent past its burn-in, and the schedule counters give the update index (counted from
0: the first update runs the actor rounds and the Polyak step)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _probes import ProbeTask, constant_heads
from test_trainer import leaves

from relara_jax.algos import run_keys
from relara_jax.config import TrainConfig
from relara_jax.networks import LOG_STD_MAX, LOG_STD_MIN
from relara_jax.relara import make_train

AGENTS = ("policy_agent", "reward_agent")
COUNTER = {"policy_agent": "policy_updates", "reward_agent": "reward_updates"}
TAU, TARGET_FREQUENCY, POLICY_FREQUENCY = 0.3, 2, 3  # τ ≠ 0.5, so swapping τ and 1 − τ shows
RECORDED_CHUNKS = 22


class DriftProbe(ProbeTask):
    """Two action dimensions (so the policy agent's −|A| = −2 differs from the reward agent's
    −1), a state that drifts with the first one, and a reward that depends on both."""

    observation_size, action_size = 1, 2

    def reset(self, rng):
        return self.start(jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0))

    def step(self, state, action):
        obs = jnp.clip(0.9 * state.obs + 0.1 * action[:1], -1.0, 1.0)
        zero = jnp.zeros((), jnp.float32)
        reward = obs[0] - 0.1 * jnp.sum(action**2)
        return state.replace(obs=obs, reward=reward, done=zero, info={**state.info, "success": zero})


def config(chunk_steps, policy_agent, reward_agent):
    return TrainConfig.from_dict(dict(
        env="mountain_car", num_envs=1, grad_steps=1, chunk_steps=chunk_steps, total_steps=1000,
        progress=False, tensorboard=False,
        policy_agent=dict(hidden=(16, 16), batch_size=128, buffer_size=256, **policy_agent),
        reward_agent=dict(width=16, blocks=1, batch_size=128, buffer_size=256, **reward_agent),
    ))


# -- host copies: `trainer.chunk` donates its input, so every state kept for later is NumPy -----
def host(tree):
    return jax.tree.map(np.array, tree)


def step(trainer, state):
    """One chunk from a host state; returns the new host state and the chunk's summary."""
    new, summary = trainer.chunk(jax.tree.map(lambda x: jnp.array(x, copy=True), state))
    return host(new), jax.device_get(summary)


def changed(a, b):
    return any(not np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b), strict=True))


def count(opt_state):
    return int(np.asarray(opt_state.count)[0])  # optax ScaleByAdamState.count of run 0


def raw_for_log_std(log_std):
    """The pre-squash value that the actor's log-std head maps to `log_std`."""
    return float(np.arctanh((log_std - LOG_STD_MIN) / (0.5 * (LOG_STD_MAX - LOG_STD_MIN)) - 1.0))


_EPS = np.random.default_rng(0).standard_normal(200_000)


def log_std_for_entropy(entropy_per_dim):
    """The log-std whose tanh-squashed, zero-mean Gaussian (scale 1) has this entropy per
    dimension: 0.5·log(2πe) + log σ + E[log(1 − tanh²(σε) + 1e-6)], solved by bisection."""
    def entropy(log_std):
        y = np.tanh(np.exp(log_std) * _EPS)
        return 0.5 * np.log(2 * np.pi * np.e) + log_std + np.mean(np.log(1.0 - y**2 + 1e-6))

    low, high = LOG_STD_MIN + 0.01, -0.5
    for _ in range(60):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if entropy(mid) < entropy_per_dim else (low, mid)
    return 0.5 * (low + high)


# -- trainer A: one iteration per chunk, τ = 0.3, target_frequency 2, policy_frequency 3 ---------
# The burn-ins differ by 5 updates, so the two agents' indices differ modulo 2 and 3: an agent
# that followed the other's counter would update on the wrong steps.
@pytest.fixture(scope="module")
def schedule():
    schedule_cfg = dict(tau=TAU, target_frequency=TARGET_FREQUENCY, policy_frequency=POLICY_FREQUENCY)
    cfg = config(1, dict(burn_in=12, **schedule_cfg), dict(burn_in=7, **schedule_cfg))
    trainer = make_train(cfg, DriftProbe(), 20)
    state = host(trainer.init(*run_keys(cfg)))
    records = []
    for _ in range(RECORDED_CHUNKS):
        after, summary = step(trainer, state)
        records.append((state, after, summary))
        state = after
    return trainer, records


def updates_of(records, agent):
    """(update index, agent before, agent after, summary, whole state before) of every chunk in
    which `agent` updated."""
    out = []
    for before, after, summary in records:
        index = int(getattr(before.counters, COUNTER[agent]))
        if int(getattr(after.counters, COUNTER[agent])) == index + 1:
            out.append((index, getattr(before.runs, agent), getattr(after.runs, agent), summary, before))
        else:  # still burning in: nothing of the agent moves
            assert not changed(getattr(before.runs, agent), getattr(after.runs, agent))
    return out


@pytest.mark.parametrize("agent", AGENTS)
def test_polyak_target_update_every_target_frequency_with_tau(schedule, agent):
    _, records = schedule
    updates = updates_of(records, agent)
    indices = [u[0] for u in updates]
    assert indices == list(range(len(updates))) and len(updates) >= 8, indices  # counted from 0
    for index, before, after, _, _ in updates:
        assert changed(after.critic_params, before.critic_params), index
        if index % TARGET_FREQUENCY == 0:
            # towards the online critics as they are after this update's critic step
            expected = jax.tree.map(lambda t, o: TAU * o + (1 - TAU) * t, before.target_critic_params,
                                    after.critic_params)
            for x, y in zip(leaves(after.target_critic_params), leaves(expected), strict=True):
                np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7, err_msg=f"{agent} update {index}")
            assert changed(after.target_critic_params, before.target_critic_params), index
        else:
            assert not changed(after.target_critic_params, before.target_critic_params), (agent, index)


@pytest.mark.parametrize("agent", AGENTS)
def test_actor_and_alpha_update_every_policy_frequency_for_policy_frequency_rounds(schedule, agent):
    _, records = schedule
    updates = updates_of(records, agent)
    actor_steps = 0
    for index, before, after, summary, _ in updates:
        delayed = index % POLICY_FREQUENCY == 0
        actor_steps += delayed
        assert count(after.critic_opt_state) - count(before.critic_opt_state) == 1, index
        assert changed(after.actor_params, before.actor_params) == delayed, (agent, index)
        assert (float(after.log_alpha[0]) != float(before.log_alpha[0])) == delayed, (agent, index)
        rounds = POLICY_FREQUENCY if delayed else 0  # Adam steps this update
        assert count(after.actor_opt_state) - count(before.actor_opt_state) == rounds, (agent, index)
        assert count(after.alpha_opt_state) - count(before.alpha_opt_state) == rounds, (agent, index)
        assert (float(summary[f"{agent}/actor_loss"][0]) != 0.0) == delayed, (agent, index)
    assert actor_steps >= 3
    last = updates[-1][2]
    assert count(last.actor_opt_state) == POLICY_FREQUENCY * actor_steps


def test_log_alpha_starts_at_zero_and_target_entropies_default(schedule):
    trainer, records = schedule
    first = records[0][0]
    for agent in AGENTS:
        assert float(getattr(first.runs, agent).log_alpha[0]) == 0.0
        assert getattr(trainer.config, agent).target_entropy is None  # the defaults below apply
    assert trainer.policy_networks.action_size == 2 and trainer.reward_networks.action_size == 1


# The sign of the first α steps: the α loss −exp(log α)·(log π + target) has gradient
# −α·(mean log π + target), so log α falls when the entropy −mean log π is above the target and
# rises below it. An actor made to have a known entropy half a nat either side of the default
# target pins the target that the code uses to that interval.
@pytest.mark.parametrize("agent, target", [("policy_agent", -2.0), ("reward_agent", -1.0)])
@pytest.mark.parametrize("offset", [0.5, -0.5])
def test_alpha_moves_towards_the_default_target_entropy(schedule, agent, target, offset):
    trainer, records = schedule
    # the agent's first update: its actor and α steps, and Adam's moments still at zero (later,
    # the moments of earlier α steps would carry log α on in their direction)
    index, before, _, _, whole = updates_of(records, agent)[0]
    assert index == 0 and count(before.alpha_opt_state) == 0
    dims = -target if agent == "policy_agent" else 1.0  # -|A| over |A| dimensions; the RA has one
    log_std = log_std_for_entropy((target + offset) / dims)
    agent_state = before.replace(actor_params=constant_heads(before.actor_params, mean=0.0,
                                                             log_std=raw_for_log_std(log_std)))
    state = whole.replace(runs=whole.runs.replace(**{agent: agent_state}))
    after, summary = step(trainer, state)
    moved = float(getattr(after.runs, agent).log_alpha[0]) - float(before.log_alpha[0])
    entropy = float(summary[f"{agent}/entropy"][0])
    assert abs(entropy - (target + offset)) < 0.25, entropy  # the actor has the entropy we set
    assert moved != 0.0
    assert np.sign(moved) == -np.sign(offset), (agent, entropy, target, moved)  # above target: α falls


def test_autotuned_alpha_enters_the_reward_agents_critic_loss(schedule):
    """The counterpart of the entropy=off check below: with autotune, α changes the update."""
    trainer, records = schedule
    before = next(b for b, a, _ in records if int(a.counters.reward_updates) > int(b.counters.reward_updates))
    hot = before.replace(runs=before.runs.replace(reward_agent=before.runs.reward_agent.replace(
        log_alpha=np.full_like(before.runs.reward_agent.log_alpha, 2.0))))
    plain, _ = step(trainer, before)
    changed_alpha, _ = step(trainer, hot)
    assert changed(plain.runs.reward_agent.critic_params, changed_alpha.runs.reward_agent.critic_params)


# -- trainer B: two iterations per chunk, the reward agent without an entropy term -------------
@pytest.fixture(scope="module")
def entropy_off():
    cfg = config(2, dict(burn_in=8, policy_frequency=1), dict(burn_in=4, policy_frequency=1, entropy="off"))
    trainer = make_train(cfg, DriftProbe(), 20)
    state = host(trainer.init(*run_keys(cfg)))
    for _ in range(8):  # 16 env steps: 8 policy-agent updates, 12 reward-agent updates
        state, summary = step(trainer, state)
    return trainer, state, summary


def test_reward_agent_entropy_off_has_alpha_zero_while_the_policy_agent_tunes(entropy_off):
    trainer, state, summary = entropy_off
    ra, pa = state.runs.reward_agent, state.runs.policy_agent
    assert int(state.counters.reward_updates) == 12 and int(state.counters.policy_updates) == 8
    assert float(ra.log_alpha[0]) == 0.0 and count(ra.alpha_opt_state) == 0
    assert float(summary["reward_agent/alpha"][0]) == 0.0 and float(summary["reward_agent/alpha_loss"][0]) == 0.0
    assert count(ra.actor_opt_state) == 12  # its actor still trains
    assert float(pa.log_alpha[0]) != 0.0 and count(pa.alpha_opt_state) == 8
    assert 0.0 < float(summary["policy_agent/alpha"][0]) != 1.0

    # α does not enter the reward agent's losses: a different log α gives the same update
    hot = state.replace(runs=state.runs.replace(reward_agent=ra.replace(log_alpha=np.full_like(ra.log_alpha, 2.0))))
    plain, _ = step(trainer, state)
    after_hot, _ = step(trainer, hot)
    for name in ("actor_params", "critic_params", "target_critic_params"):
        assert not changed(getattr(plain.runs.reward_agent, name), getattr(after_hot.runs.reward_agent, name)), name
    assert float(after_hot.runs.reward_agent.log_alpha[0]) == 2.0
    assert not changed(plain.runs.policy_agent, after_hot.runs.policy_agent)


def constant_suggestion(state, mean_bias):
    """The reward agent's actor made to suggest tanh(mean_bias) everywhere, with log σ = −5."""
    ra = state.runs.reward_agent
    ra = ra.replace(actor_params=constant_heads(ra.actor_params, mean=mean_bias, log_std=-10.0))
    return state.replace(runs=state.runs.replace(reward_agent=ra))


def test_policy_agent_target_draws_r_s_from_the_current_reward_agent(entropy_off):
    trainer, state, _ = entropy_off
    assert trainer.config.iterations_per_chunk == 2
    up, down = constant_suggestion(state, 10.0), constant_suggestion(state, -10.0)
    after_up, summary_up = step(trainer, up)
    after_down, summary_down = step(trainer, down)
    assert float(summary_up["policy_agent/updates"][0]) == 2
    assert float(summary_up["policy_agent/suggested_reward_mean"][0]) > 0.99
    assert float(summary_down["policy_agent/suggested_reward_mean"][0]) < -0.99
    assert changed(after_up.runs.policy_agent.critic_params, after_down.runs.policy_agent.critic_params)

    # Within the chunk: an Adam moment that makes the reward agent's first actor step (after the
    # policy agent's first update) throw its mean from +10 to far below −10. The policy agent's
    # second update must then see r_S ≈ −1, so the chunk's mean is ≈ 0; parameters read at the
    # chunk's start would give ≈ +1.
    ra = up.runs.reward_agent
    mu = jax.tree.map(np.array, ra.actor_opt_state.mu)
    nu = jax.tree.map(np.array, ra.actor_opt_state.nu)
    mu["params"]["mean"]["bias"][...] = 1.0
    nu["params"]["mean"]["bias"][...] = 0.0
    flip = up.replace(runs=up.runs.replace(reward_agent=ra.replace(
        actor_opt_state=ra.actor_opt_state._replace(mu=mu, nu=nu))))
    after_flip, summary_flip = step(trainer, flip)
    assert float(np.max(after_flip.runs.reward_agent.actor_params["params"]["mean"]["bias"])) < -10.0
    assert abs(float(summary_flip["policy_agent/suggested_reward_mean"][0])) < 0.05
