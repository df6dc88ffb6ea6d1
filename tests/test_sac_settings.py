"""The settings a massively parallel SAC needs, each against a computation of its own: n-step
targets by hand, replay runs by their row layout, observation statistics against NumPy, the
spread of staggered episode ends, LayerNorm on and off, and the initial entropy coefficient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _probes import ProbeTask, f64, linear_agent, np_q, np_sample

from relara_jax import buffer, checkpoint, envs, evaluation
from relara_jax.algos import run_keys
from relara_jax.config import ConfigError, TrainConfig
from relara_jax.loop import select_run
from relara_jax.losses import make_losses, nstep_batch
from relara_jax.networks import MLPTrunk, ResidualTrunk
from relara_jax.normalization import normalize
from relara_jax.relara import make_train

GAMMA = 0.9
B, N, OBS, ACT = 4, 3, 2, 1


def runs_example():
    """Four runs of three steps: no end; a termination at step 1; a truncation at step 0; a
    truncation at the last step."""
    rng = np.random.default_rng(1)
    terminated = np.zeros((B, N), np.float32)
    truncated = np.zeros((B, N), np.float32)
    terminated[1, 1] = 1.0
    truncated[2, 0] = 1.0
    truncated[3, 2] = 1.0
    return {
        "obs": rng.normal(size=(B, N, OBS)).astype(np.float32),
        "action": rng.uniform(-0.5, 0.5, size=(B, N, ACT)).astype(np.float32),
        "env_reward": rng.normal(size=(B, N)).astype(np.float32),
        "next_obs": rng.normal(size=(B, N, OBS)).astype(np.float32),
        "next_action": rng.uniform(-0.5, 0.5, size=(B, N, ACT)).astype(np.float32),
        "suggested_reward": rng.uniform(-1, 1, size=(B, N)).astype(np.float32),
        "terminated": terminated,
        "truncated": truncated,
    }


def nstep_by_hand(runs, gamma, bootstrap_truncation):
    """Per run: the steps used, Σ γ^k r_k over them, and the bootstrap discount."""
    out = []
    for i in range(B):
        total, used, discount = 0.0, N, gamma**N
        for k in range(N):
            total += gamma**k * float(runs["env_reward"][i, k])
            if runs["terminated"][i, k]:
                used, discount = k + 1, 0.0
                break
            if runs["truncated"][i, k]:
                used, discount = k + 1, gamma ** (k + 1) if bootstrap_truncation else 0.0
                break
        out.append((used, total, discount))
    return out


@pytest.mark.parametrize("bootstrap_truncation", [True, False])
def test_nstep_batch_against_a_hand_computation(bootstrap_truncation):
    runs = runs_example()
    folded = jax.device_get(nstep_batch(jax.tree.map(jnp.asarray, runs), GAMMA, bootstrap_truncation))
    for i, (used, total, discount) in enumerate(nstep_by_hand(runs, GAMMA, bootstrap_truncation)):
        np.testing.assert_allclose(folded["env_reward"][i], total, rtol=1e-6)
        np.testing.assert_allclose(folded["discount"][i], discount, rtol=1e-6)
        np.testing.assert_array_equal(folded["next_obs"][i], runs["next_obs"][i, used - 1])
        np.testing.assert_array_equal(folded["next_action"][i], runs["next_action"][i, used - 1])
        np.testing.assert_allclose(folded["step_weight"][i], [GAMMA**k if k < used else 0.0 for k in range(N)], rtol=1e-6)
        np.testing.assert_array_equal(folded["obs"][i], runs["obs"][i, 0])
        np.testing.assert_array_equal(folded["suggested_reward"][i], runs["suggested_reward"][i, 0])


def test_one_step_runs_fold_to_the_one_step_batch_bit_for_bit():
    runs = jax.tree.map(lambda x: jnp.asarray(x[:, :1]), runs_example())
    folded = nstep_batch(runs, GAMMA, True)
    done = np.asarray(runs["terminated"][:, 0])
    np.testing.assert_array_equal(np.asarray(folded["env_reward"]), np.asarray(runs["env_reward"][:, 0]))
    np.testing.assert_array_equal(np.asarray(folded["discount"]), np.float32(GAMMA) * (1.0 - done))


@pytest.mark.parametrize("shaping", ["per_sample", "batch_mean"])
def test_policy_critic_sums_the_shaped_reward_over_the_n_steps(shaping):
    """y = Σ_{k<m} γ^k (r_E + β·r_S(s_k, a_k)) + discount·soft value, r_S from the reward agent
    as it is at update time, one draw per step."""
    runs = runs_example()
    policy = linear_agent(OBS, [-1.0], [1.0])
    reward = linear_agent(OBS + ACT, [-1.0], [1.0])
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    pa_actor, pa_critic = policy.init(keys[0])
    pa_target = policy.critic.init(keys[1], jnp.zeros((1, OBS)), jnp.zeros((1, ACT)))
    ra_actor, _ = reward.init(keys[2])
    losses = make_losses(policy, reward, reward_input="sa")
    beta, alpha, key = 0.3, 0.2, jax.random.PRNGKey(8)
    batch = nstep_batch(jax.tree.map(jnp.asarray, runs), GAMMA, True)
    loss, _ = losses.policy_critic(pa_critic, pa_target, pa_actor, alpha, ra_actor, batch, key, beta,
                                   shaping == "batch_mean")

    r = f64(runs)
    key_next, key_shaping = jax.random.split(key)
    eps = np.asarray(jax.random.normal(key_shaping, (B, N, 1)), np.float64).reshape(B * N, 1)
    r_s, _ = np_sample(ra_actor, np.concatenate([r["obs"], r["action"]], -1).reshape(B * N, -1), eps,
                       np.array([-1.0]), np.array([1.0]))
    r_s = r_s.reshape(B, N)
    if shaping == "batch_mean":
        r_s = np.broadcast_to(r_s.mean(axis=0), (B, N))
    hand = nstep_by_hand(runs, GAMMA, True)
    last_obs = np.stack([r["next_obs"][i, used - 1] for i, (used, _, _) in enumerate(hand)])
    eps_next = np.asarray(jax.random.normal(key_next, (B, ACT)), np.float64)
    next_action, next_logp = np_sample(pa_actor, last_obs, eps_next, np.array([-1.0]), np.array([1.0]))
    soft = np.min(np_q(pa_target, last_obs, next_action), axis=0) - alpha * next_logp
    target = np.array([total + beta * sum(GAMMA**k * r_s[i, k] for k in range(used)) + discount * soft[i]
                       for i, (used, total, discount) in enumerate(hand)])
    q = np_q(pa_critic, r["obs"][:, 0], r["action"][:, 0])
    expected = np.sum(np.mean((q - target) ** 2, axis=-1))
    if shaping == "batch_mean":  # the broadcast form's constant, from the first step's suggestions
        first = np_sample(ra_actor, np.concatenate([r["obs"], r["action"]], -1).reshape(B * N, -1), eps,
                          np.array([-1.0]), np.array([1.0]))[0].reshape(B, N)[:, 0]
        expected += 2.0 * beta**2 * np.var(first)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)


def test_replay_runs_follow_one_env_and_skip_the_newest_steps():
    """Rows are inserted `num_envs` at a time, so a run of env e is its rows `num_envs` apart;
    only starts whose whole run is stored are drawn, also after the buffer wraps."""
    envs_, capacity, length = 3, 12, 3
    state = buffer.init({"t": jnp.zeros((), jnp.int32), "env": jnp.zeros((), jnp.int32)}, capacity)
    for t in range(6):  # 18 rows into 12: the buffer holds steps 2..5
        state = buffer.add(state, {"t": jnp.full((envs_,), t, jnp.int32), "env": jnp.arange(envs_, dtype=jnp.int32)})
        runs = jax.device_get(buffer.sample_sequences(state, jax.random.PRNGKey(t), (400,), length, envs_))
        oldest = max(0, t + 1 - capacity // envs_)
        if t + 1 - oldest < length:
            continue
        starts = runs["t"][:, 0]
        np.testing.assert_array_equal(runs["t"], starts[:, None] + np.arange(length))
        np.testing.assert_array_equal(runs["env"], np.broadcast_to(runs["env"][:, :1], runs["env"].shape))
        assert set(starts) == set(range(oldest, t + 2 - length))  # every valid start, no other


class NeverEnds(ProbeTask):
    def reset(self, rng):
        return self.start(jnp.zeros((1,), jnp.float32))

    def step(self, state, action):
        return state.replace(done=jnp.zeros((), jnp.float32))


def test_staggered_starts_spread_the_first_episode_ends_evenly():
    length, num_envs = 10, 4000
    env = envs.wrap_for_training(NeverEnds(), length, num_envs)
    key = jax.random.PRNGKey(0)
    state = envs.stagger_starts(env.reset(key), jax.random.PRNGKey(1), length)
    step = jax.jit(env.step)
    ends = []
    for _ in range(3 * length):
        state = step(state, jnp.zeros((num_envs, 1)))
        ends.append(np.asarray(state.metrics["episode_done"]))
    ends = np.stack(ends)  # [steps, envs]
    first = np.argmax(ends > 0, axis=0) + 1  # the first episode's length, 1..length
    counts = np.bincount(first, minlength=length + 1)[1:]
    expected = num_envs / length
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected)), counts  # uniform over 1..length
    for env_index in range(0, num_envs, 97):  # later episodes run whole
        np.testing.assert_array_equal(np.flatnonzero(ends[:, env_index]) + 1,
                                      [first[env_index] + k * length for k in range(3) if first[env_index] + k * length <= 3 * length])
    unstaggered = env.reset(key)
    for _ in range(length):
        unstaggered = step(unstaggered, jnp.zeros((num_envs, 1)))
    assert np.all(np.asarray(unstaggered.metrics["episode_done"]) == 1.0)  # without it, all end together


def _dense_params(tree):
    return [v for k, v in sorted(tree.items()) if k.startswith("TorchDense")]


@pytest.mark.parametrize("layer_norm", [False, True])
def test_mlp_trunk_with_and_without_layer_norm(layer_norm):
    trunk = MLPTrunk((5, 4), layer_norm=layer_norm)
    x = jax.random.normal(jax.random.PRNGKey(0), (6, 3))
    params = trunk.init(jax.random.PRNGKey(1), x)
    names = set(params["params"])
    assert any(n.startswith("LayerNorm") for n in names) == layer_norm
    h = np.asarray(x, np.float64)
    for i, dense in enumerate(_dense_params(params["params"])):
        h = h @ np.asarray(dense["kernel"], np.float64) + np.asarray(dense["bias"], np.float64)
        if layer_norm:
            norm = params["params"][f"LayerNorm_{i}"]
            h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-6)
            h = h * np.asarray(norm["scale"], np.float64) + np.asarray(norm["bias"], np.float64)
        h = np.maximum(h, 0.0)
    np.testing.assert_allclose(np.asarray(trunk.apply(params, x)), h, rtol=1e-5, atol=1e-6)


def test_residual_trunk_layer_norm_adds_norms_in_every_block():
    x = jnp.ones((2, 3))
    plain = ResidualTrunk(8, 2, 4).init(jax.random.PRNGKey(0), x)["params"]
    normed = ResidualTrunk(8, 2, 4, layer_norm=True).init(jax.random.PRNGKey(0), x)["params"]
    assert "LayerNorm_0" in normed and "LayerNorm_0" not in plain
    for block in ("ResidualBlock_0", "ResidualBlock_1"):
        assert {"norm1", "norm2"} <= set(normed[block]) and not {"norm1", "norm2"} & set(plain[block])


# -- in the trainer: one program with every setting on ------------------------------------------
SETTINGS = dict(
    env="mountain_car", num_envs=16, grad_steps=2, chunk_steps=800, total_steps=2400, progress=False, tensorboard=False,
    n_step=3, normalize_obs=True, stagger_starts=True,
    policy_agent=dict(batch_size=32, buffer_size=4000, burn_in=100, alpha_init=0.05, critic_layer_norm=True),
    reward_agent=dict(batch_size=32, buffer_size=4000, burn_in=40, alpha_init=0.3, critic_layer_norm=True),
)
TIME_LIMIT = 100  # two chunks of 50 iterations: unstaggered, the first and the third chunk end no episode


@pytest.fixture(scope="module")
def trained():
    config = TrainConfig.from_dict({**SETTINGS, "env_overrides": {"episode_length": TIME_LIMIT}})
    trainer = make_train(config)
    state = trainer.init(*run_keys(config))
    initial = jax.device_get((state.runs.policy_agent.log_alpha, state.runs.reward_agent.log_alpha))
    summaries = []
    for _ in range(config.num_chunks):
        state, summary = trainer.chunk(state)
        summaries.append(jax.device_get(summary))
    return config, trainer, state, initial, summaries


def test_initial_entropy_coefficients(trained):
    _, _, _, (policy_log_alpha, reward_log_alpha), _ = trained
    np.testing.assert_allclose(np.exp(policy_log_alpha), 0.05, rtol=1e-6)
    np.testing.assert_allclose(np.exp(reward_log_alpha), 0.3, rtol=1e-6)


def _paths(tree) -> str:
    return " ".join(jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0])


def test_trainer_critics_have_layer_norm_and_actors_do_not(trained):
    _, _, state, _, _ = trained
    for agent in (state.runs.policy_agent, state.runs.reward_agent):
        assert "LayerNorm" in _paths(agent.critic_params) and "LayerNorm" not in _paths(agent.actor_params)


def test_observation_statistics_against_numpy(trained):
    """The statistics hold every observation the runs saw: the buffer's (one per env step) and
    the envs' current one, folded into gymnasium's prior (mean 0, variance 1, count 1e-4)."""
    config, _, state, _, _ = trained
    run = select_run(state.runs, 0)
    seen = np.concatenate([run.policy_buffer.data["obs"][:config.trained_steps], run.env_state.obs]).astype(np.float64)
    n, prior = len(seen), 1e-4
    mean = seen.mean(0) * n / (n + prior)
    var = (prior * 1.0 + n * seen.var(0) + seen.mean(0) ** 2 * prior * n / (n + prior)) / (n + prior)
    np.testing.assert_allclose(run.obs_norm.mean, mean, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(run.obs_norm.var, var, rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(run.obs_norm.count, n + prior, rtol=1e-6)


def test_evaluation_reads_the_actor_with_its_statistics(trained):
    """The checkpointed actor carries the run's statistics, in the structure evaluation restores,
    and acts on normalised observations."""
    config, trainer, state, _, _ = trained
    actors = checkpoint.actors_of(state)
    setup = evaluation.EvalSetup(config, trainer.env.unwrapped, trainer.policy_networks, trainer.reward_networks, TIME_LIMIT)
    assert jax.tree.structure(evaluation.abstract_actors(setup)) == jax.tree.structure(actors)
    obs = jnp.asarray([[-0.5, 0.01], [0.2, -0.03]], jnp.float32)
    actor = select_run(actors["policy_agent"], 0)
    inner = trainer.policy_networks.inner
    expected = inner.mode(actor["net"], normalize(actor["obs_norm"], obs))
    np.testing.assert_allclose(np.asarray(trainer.policy_networks.mode(actor, obs)), np.asarray(expected), rtol=1e-6)
    assert not np.allclose(np.asarray(expected), np.asarray(inner.mode(actor["net"], obs)))


def test_staggered_runs_end_episodes_in_every_chunk(trained):
    _, _, _, _, summaries = trained
    assert all(float(s["episodes"][0]) > 0 for s in summaries)
    assert all(np.isfinite(s["policy_agent/critic_loss"]).all() for s in summaries[1:])


@pytest.mark.parametrize("changes, message", [
    ({"n_step": 0}, "n_step must be a positive integer"),
    ({"policy_agent": {"alpha_init": 0.0}}, "policy_agent.alpha_init must be positive"),
    ({"normalize_obs": "yes"}, "normalize_obs must be true or false"),
    ({"stagger_starts": 1}, "stagger_starts must be true or false"),
    ({"reward_agent": {"critic_layer_norm": "on"}}, "reward_agent.critic_layer_norm must be true or false"),
    ({"n_step": 5, "num_envs": 100, "chunk_steps": 1000}, "policy_agent.burn_in (100) must cover"),
])
def test_bad_settings_are_refused_in_one_line(changes, message):
    raw = {**SETTINGS, **changes}
    for agent in ("policy_agent", "reward_agent"):
        raw[agent] = {**SETTINGS[agent], **changes.get(agent, {})}
    with pytest.raises(ConfigError) as error:
        TrainConfig.from_dict(raw)
    assert message in str(error.value) and "\n" not in str(error.value)
