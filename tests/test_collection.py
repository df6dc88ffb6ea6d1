"""What one environment step stores, and when each agent starts to learn (spec: "One environment
step", "The updates"): the reward agent's buffer holds the next action really taken, both buffers
bootstrap from the true final observation at a time limit, the burn-ins give exact update counts,
burn-in actions and suggestions are uniform, and the R(s) variant trains on s alone.

Buffer layout (buffer.py): each iteration inserts `num_envs` rows at once, so while the buffer
has not wrapped, env e's transition of iteration k is row k * num_envs + e.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _probes import constant_heads
from test_trainer import tiny

from relara_jax import envs
from relara_jax.algos import run_keys
from relara_jax.loop import select_run
from relara_jax.relara import make_train

EPISODE_LENGTH = 13  # a short time limit: every env truncates after iterations 12, 25, 38, 51
# 8 envs, 2 chunks of 30 iterations (480 rows, well inside the 2000-row buffers). The policy
# agent's burn-in is a multiple of num_envs, so `>=` for `>` moves its start by one iteration; the
# reward agent's is not, so it starts inside an iteration. Both burn-ins end within the run,
# leaving ~200 uniform and ~250 policy samples of each agent.
CHANGES = dict(
    num_envs=8,
    grad_steps=2,
    chunk_steps=240,
    total_steps=480,
    policy_agent=dict(burn_in=200, hidden=(64, 64)),
    reward_agent=dict(burn_in=250, width=64, blocks=1),
)
# heads of a (nearly) deterministic actor: its samples are tanh(~15) = 1 (std e^-5) wherever it is asked
DETERMINISTIC = dict(mean=15.0, log_std=-20.0)


def config_of(policy_agent=None, reward_agent=None):
    return tiny(**{**CHANGES, **{name: {**CHANGES[name], **(changes or {})}
                                 for name, changes in (("policy_agent", policy_agent), ("reward_agent", reward_agent))}})


def run_chunks(trainer, state):
    summaries = []
    for _ in range(trainer.config.num_chunks):
        state, summary = trainer.chunk(state)
        summaries.append(jax.device_get(summary))
    return jax.device_get(state), summaries


@pytest.fixture(scope="module")
def trainer():
    config = config_of()
    return make_train(config, envs.make("mountain_car"), EPISODE_LENGTH)


@pytest.fixture(scope="module")
def natural(trainer):
    """The run as it trains: uniform in the burn-ins, the freshly initialised actors after."""
    return run_chunks(trainer, trainer.init(*run_keys(trainer.config)))


@pytest.fixture(scope="module")
def nearly_deterministic(trainer):
    """The same program, both actors made deterministic (always 1) before the first step."""
    state = trainer.init(*run_keys(trainer.config))
    runs = state.runs
    runs = runs.replace(
        policy_agent=runs.policy_agent.replace(actor_params=constant_heads(runs.policy_agent.actor_params,
                                                                           **DETERMINISTIC)),
        reward_agent=runs.reward_agent.replace(actor_params=constant_heads(runs.reward_agent.actor_params,
                                                                           **DETERMINISTIC)),
    )
    return run_chunks(trainer, state.replace(runs=runs))


def iterations(config):
    return config.num_chunks * config.iterations_per_chunk


def columns(buffer_state, config):
    """Run 0's stored rows as {field: [iterations, num_envs, ...]}."""
    data = select_run(buffer_state.data, 0)
    rows = iterations(config) * config.num_envs
    assert int(select_run(buffer_state.size, 0)) == rows
    return {k: np.asarray(v)[:rows].reshape((iterations(config), config.num_envs) + v.shape[1:]) for k, v in data.items()}


def acting_uniformly(config, burn_in):
    """[iterations] booleans: iteration k acts (or suggests) uniformly while the env steps taken
    before it, k * num_envs, are fewer than the burn-in."""
    return np.arange(iterations(config)) * config.num_envs < burn_in


# -- 1. the reward agent's buffer ---------------------------------------------------------------
def test_reward_buffer_stores_the_next_action_really_taken(trainer, natural):
    config = trainer.config
    state, _ = natural
    pa = columns(state.runs.policy_buffer, config)
    ra = columns(state.runs.reward_buffer, config)
    # the same transitions as the policy agent's: (s, a) stored apart, concatenated by the losses
    for field in ("obs", "action", "env_reward", "next_obs", "terminated", "truncated"):
        np.testing.assert_array_equal(ra[field], pa[field], err_msg=field)

    done = np.maximum(pa["terminated"], pa["truncated"]) > 0  # [K, E]
    assert done.any() and not done.all()
    # the action taken at step k + 1 (the last one is still in the state, to be taken next)
    taken_next = np.concatenate([pa["action"][1:], np.asarray(state.runs.action)[:1]], axis=0)
    keep = ~done
    np.testing.assert_allclose(ra["next_action"][keep], taken_next[keep], rtol=0, atol=1e-6)
    # both phases are covered: uniform next actions and the policy's
    # row k's next action is drawn for iteration k + 1: uniform while (k + 1) * num_envs < burn-in
    policy_next = np.arange(1, iterations(config) + 1) * config.num_envs >= config.policy_agent.burn_in
    assert keep[~policy_next].sum() >= 100 and keep[policy_next].sum() >= 100
    assert not np.allclose(ra["next_action"][:-1], pa["action"][:-1])  # it is not the current action

    # Where an episode ended the policy's next action is drawn at the true final observation s_{t+1}
    # (the observation the RA's o' pairs it with), not at the reset observation it really acts on.
    ended_under_policy = done & policy_next[:, None]
    assert ended_under_policy.sum() >= 8
    differs = np.abs(ra["next_action"] - taken_next)[ended_under_policy] > 1e-6
    assert differs.all()

    suggestions = ra["suggested_reward"]
    assert np.all(np.abs(suggestions) <= config.reward_agent.reward_scale) and np.std(suggestions) > 0.1


# -- 2. bootstrapping from the true final observation ---------------------------------------
def test_time_limits_store_the_true_final_observation(trainer, natural):
    config = trainer.config
    state, _ = natural
    task = envs.make("mountain_car")
    k = np.arange(iterations(config))
    expected_truncated = np.broadcast_to(((k + 1) % EPISODE_LENGTH == 0)[:, None], (len(k), config.num_envs))

    def true_step(obs, action):
        return task.step(task.reset_to(obs[0], obs[1]), action)

    for name in ("policy_buffer", "reward_buffer"):
        b = columns(getattr(state.runs, name), config)
        np.testing.assert_array_equal(b["truncated"], expected_truncated.astype(np.float32), err_msg=name)
        np.testing.assert_array_equal(b["terminated"], 0.0, err_msg=name)  # 13 steps never reach the goal
        truncated = b["truncated"] > 0
        # s_{t+1} is the state the step really reached, truncated or not
        stepped = jax.vmap(true_step)(jnp.asarray(b["obs"].reshape(-1, 2)), jnp.asarray(b["action"].reshape(-1, 1)))
        np.testing.assert_allclose(b["next_obs"], np.asarray(stepped.obs).reshape(b["next_obs"].shape), atol=1e-6,
                                   err_msg=name)
        np.testing.assert_allclose(b["env_reward"], np.asarray(stepped.reward).reshape(b["env_reward"].shape),
                                   atol=1e-6, err_msg=name)
        # the next row starts where this one ended, except after a time limit: a fresh start there
        following = np.concatenate([b["obs"][1:], np.asarray(state.runs.env_state.obs)[:1]], axis=0)
        np.testing.assert_array_equal(b["next_obs"][~truncated], following[~truncated], err_msg=name)
        assert np.all(np.any(np.abs(b["next_obs"][truncated] - following[truncated]) > 1e-4, axis=-1)), name
        fresh = following[truncated]
        assert np.all(fresh[:, 1] == 0.0) and np.all((fresh[:, 0] >= -0.6) & (fresh[:, 0] <= -0.4)), name


# -- 3. burn-in: exact update counts ----------------------------------------------------------
def learning_iterations(config, burn_in, start, stop):
    """Iterations in [start, stop) that run updates. The update of iteration i follows its env
    step, which stores transitions i * n + 1 ... (i + 1) * n; updates start in the iteration that
    stores transition burn_in + 1, i.e. iteration burn_in // n (0-based)."""
    first = burn_in // config.num_envs
    return max(0, stop - max(first, start))


def test_burn_in_gives_exact_update_counts(trainer, natural):
    config = trainer.config
    state, summaries = natural
    total = iterations(config)
    agents = {"policy_agent": config.policy_agent, "reward_agent": config.reward_agent}
    expected = {name: config.grad_steps * learning_iterations(config, a.burn_in, 0, total) for name, a in agents.items()}
    assert 0 < expected["reward_agent"] < expected["policy_agent"] < config.grad_steps * total

    assert int(state.counters.iteration) == total
    assert int(state.counters.policy_updates) == expected["policy_agent"]
    assert int(state.counters.reward_updates) == expected["reward_agent"]
    for name, agent_config in agents.items():
        agent = getattr(state.runs, name)
        updates = expected[name]
        # Adam's step counts: one critic step per update; every policy_frequency-th update (0, pf, 2pf, ...)
        # runs policy_frequency actor and α steps
        actor_steps = agent_config.policy_frequency * math.ceil(updates / agent_config.policy_frequency)
        assert int(select_run(agent.critic_opt_state.count, 0)) == updates, name
        assert int(select_run(agent.actor_opt_state.count, 0)) == actor_steps, name
        assert int(select_run(agent.alpha_opt_state.count, 0)) == actor_steps, name
        # each chunk reports its own updates
        length = config.iterations_per_chunk
        for chunk, summary in enumerate(summaries):
            burn_in = agent_config.burn_in
            in_chunk = config.grad_steps * learning_iterations(config, burn_in, chunk * length, (chunk + 1) * length)
            assert float(summary[f"{name}/updates"][0]) == in_chunk, (name, chunk)


# -- 4. burn-in actions and suggestions are uniform ---------------------------------------------
def assert_uniform(samples, low, high, what):
    samples = np.asarray(samples).ravel()
    assert samples.size >= 200, what
    width = high - low
    assert abs(np.mean(samples) - (low + high) / 2) < 0.1 * width, what
    assert 0.5 * width / 2 <= np.std(samples) <= 0.65 * width / 2, (what, np.std(samples))  # uniform: 0.577
    assert np.min(samples) < low + 0.05 * width and np.max(samples) > high - 0.05 * width, what
    counts = np.histogram(samples, bins=4, range=(low, high))[0] / samples.size
    assert np.all((counts > 0.15) & (counts < 0.35)), (what, counts)


def test_burn_in_acts_and_suggests_uniformly(trainer, nearly_deterministic, natural):
    config = trainer.config
    state, _ = nearly_deterministic
    pa = columns(state.runs.policy_buffer, config)
    ra = columns(state.runs.reward_buffer, config)
    for what, values, burn_in in (
        ("policy action", pa["action"][..., 0], config.policy_agent.burn_in),
        ("suggested reward", ra["suggested_reward"], config.reward_agent.burn_in),
    ):
        uniform = acting_uniformly(config, burn_in)
        assert uniform.any() and not uniform.all()
        assert_uniform(values[uniform], -1.0, 1.0, what)
        # after the burn-in the (deterministic) actor acts: always ~1; no uniform sample comes that close
        assert np.all(values[~uniform] > 0.9999), what
        assert np.all(values[uniform] < 0.9999), what
    # the untouched run's burn-in is uniform too (its actor would act with std ~0.2 around 0)
    natural_pa = columns(natural[0].runs.policy_buffer, config)
    assert_uniform(natural_pa["action"][acting_uniformly(config, config.policy_agent.burn_in)], -1.0, 1.0,
                   "natural policy action")


# -- 5. the R(s) variant --------------------------------------------------------------------------
def test_reward_agent_on_the_state_alone_trains(natural):
    # the burn-ins' roles swapped: here the reward agent's is the multiple of num_envs
    config = config_of(policy_agent=dict(burn_in=204), reward_agent=dict(input="s", burn_in=240))
    r_s = make_train(config)
    state, summaries = run_chunks(r_s, r_s.init(*run_keys(config)))
    obs_size, action_size = 2, 1  # mountain_car
    agent = state.runs.reward_agent
    # R(s): the actor reads s, the critic concat(s, r_S); R(s, a) reads s and a
    assert agent.actor_params["params"]["trunk"]["TorchDense_0"]["kernel"].shape[-2] == obs_size
    assert agent.critic_params["params"]["ResidualTrunk_0"]["TorchDense_0"]["kernel"].shape[-2] == obs_size + 1
    sa = natural[0].runs.reward_agent  # the R(s, a) run of the other tests
    assert sa.actor_params["params"]["trunk"]["TorchDense_0"]["kernel"].shape[-2] == obs_size + action_size
    assert sa.critic_params["params"]["ResidualTrunk_0"]["TorchDense_0"]["kernel"].shape[-2] == obs_size + action_size + 1
    # the suggestion the policy agent's target samples ignores the action
    obs = jnp.asarray([[-0.5, 0.01], [0.2, -0.03]])
    actor = select_run(agent.actor_params, 0)
    key = jax.random.PRNGKey(3)
    np.testing.assert_array_equal(r_s.parts["losses"].suggested_reward(actor, obs, -jnp.ones((2, 1)), key),
                                  r_s.parts["losses"].suggested_reward(actor, obs, jnp.ones((2, 1)), key))

    def expected_updates(agent_config):
        return config.grad_steps * learning_iterations(config, agent_config.burn_in, 0, iterations(config))

    assert int(state.counters.reward_updates) == expected_updates(config.reward_agent) > 0
    assert int(state.counters.policy_updates) == expected_updates(config.policy_agent) > 0
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(agent))
    for summary in summaries:
        assert summary["policy_agent/params_finite"].all() and summary["reward_agent/params_finite"].all()
    last = summaries[-1]
    for name in ("reward_agent/critic_loss", "reward_agent/actor_loss", "policy_agent/critic_loss",
                 "policy_agent/suggested_reward_mean"):
        assert np.all(np.isfinite(last[name])), name
    assert float(last["reward_agent/updates"][0]) > 0
