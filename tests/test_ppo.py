"""PPO: GAE, the losses and the normalisers against NumPy float64, the rollout's bookkeeping on a
probe task, tiny runs through the runner on ant_far and mountain_car, the retrace guard,
independent seeds, and (slow) learning: a point-mass task and mountain_car.

One compiled mountain_car trainer (`mountain_car`) serves the smoke, retrace and seed tests."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _probes import ProbeTask, f64, two_chunks_then_runner

from relara_jax import evaluation, runner
from relara_jax.algos import run_keys
from relara_jax.baselines import ppo
from relara_jax.cli import compose
from relara_jax.loop import select_run

TINY = ["algo=ppo", "num_envs=4", "ppo.num_steps=8", "ppo.num_minibatches=2", "ppo.update_epochs=2", "chunk_steps=64",
        "total_steps=128", "tensorboard=false", "progress=false"]


# -- GAE -------------------------------------------------------------------------------------------
def np_gae(rewards, values, last_value, terminated, truncated, final_values, gamma, lam, bootstrap_truncation):
    """CleanRL's backward loop, one env at a time, with the truncation bootstrap written out."""
    T, N = rewards.shape
    advantages = np.zeros((T, N))
    for n in range(N):
        running = 0.0
        for t in reversed(range(T)):
            next_value = values[t + 1, n] if t < T - 1 else last_value[n]
            done = max(terminated[t, n], truncated[t, n])
            if bootstrap_truncation:
                if truncated[t, n]:
                    next_value = final_values[t, n]
                not_terminal = 1.0 - terminated[t, n]
            else:
                not_terminal = 1.0 - done
            delta = rewards[t, n] + gamma * next_value * not_terminal - values[t, n]
            running = delta + gamma * lam * (1.0 - done) * running
            advantages[t, n] = running
    return advantages


@pytest.fixture(scope="module")
def rollout_arrays():
    rng = np.random.default_rng(0)
    T, N = 7, 3
    terminated, truncated = np.zeros((T, N)), np.zeros((T, N))
    terminated[2, 0] = 1.0  # env 0 terminates at step 2
    truncated[4, 0] = 1.0  # ... and is cut by the time limit at step 4
    truncated[1, 1] = 1.0  # env 1 is truncated at step 1; env 2 runs through
    terminated[6, 2] = 1.0  # env 2 terminates at the rollout's last step
    return dict(rewards=rng.normal(size=(T, N)), values=rng.normal(size=(T, N)), last_value=rng.normal(size=N),
                terminated=terminated, truncated=truncated, final_values=rng.normal(size=(T, N)) * 5)


@pytest.mark.parametrize("bootstrap_truncation", [True, False])
def test_gae_matches_a_python_loop(rollout_arrays, bootstrap_truncation):
    a = rollout_arrays
    gamma, lam = 0.9, 0.8
    adv, ret = ppo.gae(*(jnp.asarray(a[k], jnp.float32) for k in ("rewards", "values", "last_value")), gamma, lam,
                       terminated=jnp.asarray(a["terminated"], jnp.float32), truncated=jnp.asarray(a["truncated"], jnp.float32),
                       final_values=jnp.asarray(a["final_values"], jnp.float32), bootstrap_truncation=bootstrap_truncation)
    expected = np_gae(a["rewards"], a["values"], a["last_value"], a["terminated"], a["truncated"], a["final_values"],
                      gamma, lam, bootstrap_truncation)
    np.testing.assert_allclose(f64(adv), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(f64(ret), expected + a["values"], rtol=1e-5, atol=1e-5)
    # by hand at the three kinds of step ending an episode
    r, v, fv = a["rewards"], a["values"], a["final_values"]
    assert np.isclose(adv[2, 0], r[2, 0] - v[2, 0], atol=1e-5)  # termination: no bootstrap, no carry
    truncated_target = fv[1, 1] if bootstrap_truncation else 0.0
    assert np.isclose(adv[1, 1], r[1, 1] + gamma * truncated_target - v[1, 1], atol=1e-5)  # truncation
    assert np.isclose(adv[6, 1], r[6, 1] + gamma * a["last_value"][1] - v[6, 1], atol=1e-5)  # the rollout's end


def test_final_values_matter_only_where_truncated(rollout_arrays):
    a = {k: jnp.asarray(v, jnp.float32) for k, v in rollout_arrays.items()}
    base = ppo.gae(a["rewards"], a["values"], a["last_value"], 0.9, 0.8, terminated=a["terminated"],
                   truncated=a["truncated"], final_values=a["final_values"])[0]
    moved = ppo.gae(a["rewards"], a["values"], a["last_value"], 0.9, 0.8, terminated=a["terminated"],
                    truncated=a["truncated"], final_values=a["final_values"] * (1 - a["truncated"]) + 100.0 * a["truncated"])[0]
    changed = np.abs(f64(moved) - f64(base)) > 1e-4
    # the truncated steps and the steps of the same episode before them change; nothing else
    expected = np.zeros_like(changed)
    expected[3:5, 0] = True  # env 0: the episode after the termination at step 2, cut at 4
    expected[0:2, 1] = True  # env 1: cut at 1
    np.testing.assert_array_equal(changed, expected)


# -- losses ----------------------------------------------------------------------------------------
def test_clipped_surrogate_value_loss_and_entropy_by_hand():
    clip = 0.2
    new_lp = np.array([-1.0, -0.5, -2.0, -1.2, -0.3])
    old_lp = np.array([-1.1, -0.9, -1.5, -1.2, -0.2])
    adv = np.array([1.0, -2.0, 0.5, 3.0, -1.0])
    loss, metrics = ppo.policy_loss(jnp.asarray(new_lp), jnp.asarray(old_lp), jnp.asarray(adv), clip, True)
    ratio = np.exp(new_lp - old_lp)
    norm = (adv - adv.mean()) / (adv.std(ddof=1) + 1e-8)
    expected = np.mean(np.maximum(-norm * ratio, -norm * np.clip(ratio, 0.8, 1.2)))
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["clipfrac"]), np.mean(np.abs(ratio - 1) > clip), rtol=1e-6)
    np.testing.assert_allclose(float(metrics["approx_kl"]), np.mean(ratio - 1 - np.log(ratio)), rtol=1e-4)
    unnormalised, _ = ppo.policy_loss(jnp.asarray(new_lp), jnp.asarray(old_lp), jnp.asarray(adv), clip, False)
    np.testing.assert_allclose(float(unnormalised), np.mean(np.maximum(-adv * ratio, -adv * np.clip(ratio, 0.8, 1.2))), rtol=1e-5)
    # by hand: ratio e^0.4 = 1.49 with a negative advantage is not clipped (the max keeps -A·r)
    assert np.isclose(np.maximum(-norm[1] * ratio[1], -norm[1] * 1.2), -norm[1] * ratio[1])

    new_v = np.array([1.0, 0.0, 2.5, -1.0, 0.3])
    old_v = np.array([0.5, 0.1, 2.0, -1.5, 0.2])
    ret = np.array([2.0, -1.0, 2.2, 0.0, 0.3])
    clipped_v = old_v + np.clip(new_v - old_v, -clip, clip)
    expected_clipped = 0.5 * np.mean(np.maximum((new_v - ret) ** 2, (clipped_v - ret) ** 2))
    np.testing.assert_allclose(float(ppo.value_loss(jnp.asarray(new_v), jnp.asarray(old_v), jnp.asarray(ret), clip, True)),
                               expected_clipped, rtol=1e-5)
    np.testing.assert_allclose(float(ppo.value_loss(jnp.asarray(new_v), jnp.asarray(old_v), jnp.asarray(ret), clip, False)),
                               0.5 * np.mean((new_v - ret) ** 2), rtol=1e-5)

    log_std = np.array([[-0.5, 0.2], [-0.5, 0.2]])
    mean, action = np.array([[0.1, -0.3], [1.0, 0.0]]), np.array([[1.5, 0.0], [-2.0, 0.4]])
    expected_lp = np.sum(-0.5 * ((action - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), axis=-1)
    np.testing.assert_allclose(f64(ppo.gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(action))),
                               expected_lp, rtol=1e-5)
    np.testing.assert_allclose(f64(ppo.gaussian_entropy(jnp.asarray(log_std))),
                               np.sum(0.5 + 0.5 * np.log(2 * np.pi) + log_std, axis=-1), rtol=1e-6)


def test_ppo_loss_combines_the_terms_with_the_configured_weights():
    config = compose(TINY + ["env=mountain_car", "ppo.ent_coef=0.03", "ppo.vf_coef=0.7"])
    networks = ppo.ppo_networks(2, [-1.0], [1.0], (8, 8))
    actor, critic = jax.jit(networks.init)(jax.random.PRNGKey(0))
    rng = np.random.default_rng(1)
    minibatch = {"obs": rng.normal(size=(6, 2)), "action": rng.normal(size=(6, 1)), "log_prob": rng.normal(size=6) - 1,
                 "advantage": rng.normal(size=6), "value": rng.normal(size=6), "return": rng.normal(size=6)}
    minibatch = {k: jnp.asarray(v, jnp.float32) for k, v in minibatch.items()}
    params = {"actor": actor["net"], "critic": critic}
    loss, metrics = jax.jit(ppo.make_ppo_loss(networks, config))(params, minibatch, jax.random.PRNGKey(0))

    @jax.jit
    def terms(minibatch):
        mean, log_std = networks.distribution(actor["net"], minibatch["obs"])
        new_lp = ppo.gaussian_log_prob(mean, log_std, minibatch["action"])
        pg, _ = ppo.policy_loss(new_lp, minibatch["log_prob"], minibatch["advantage"], 0.2, True)
        new_value = networks.critic.apply(critic, minibatch["obs"])
        v = ppo.value_loss(new_value, minibatch["value"], minibatch["return"], 0.2, True)
        return pg, v, ppo.gaussian_entropy(log_std)

    pg, v, entropies = terms(minibatch)
    entropy = np.mean(f64(entropies))
    np.testing.assert_allclose(float(loss), float(pg) - 0.03 * entropy + 0.7 * float(v), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["entropy_loss"]), entropy, rtol=1e-6)  # log-std 0: 0.5·(1 + log 2π)
    np.testing.assert_allclose(entropy, 0.5 * (1 + np.log(2 * np.pi)), rtol=1e-6)


def test_update_early_stops_at_target_kl_and_clips_the_global_norm():
    def loss_fn(params, minibatch, key):
        loss = 0.5 * jnp.sum((params["w"] - jnp.mean(minibatch["x"], axis=0)) ** 2)
        return loss, {"approx_kl": jnp.ones(()), "w_loss": loss}

    params = {"w": jnp.zeros(3)}
    batch = {"x": jnp.full((32, 3), 100.0)}  # a huge gradient: clipped to norm 0.5
    grads, norm = ppo.clip_by_global_norm({"w": jnp.full(3, 100.0)}, 0.5)
    np.testing.assert_allclose(float(norm), np.sqrt(3) * 100, rtol=1e-6)
    np.testing.assert_allclose(float(jnp.linalg.norm(grads["w"])), 0.5, rtol=1e-5)
    for target_kl, epochs in ((2.0, 3), (0.5, 1)):  # approx_kl is 1: above 0.5, below 2
        config = compose(["algo=ppo", "env=mountain_car", "num_envs=4", "ppo.num_steps=8", "ppo.num_minibatches=4",
                          "ppo.update_epochs=3", "chunk_steps=32", f"ppo.target_kl={target_kl}"])
        update = jax.jit(ppo.make_update(config, loss_fn))
        new, _, metrics = update(params, {"w": ppo._adam.init(params["w"])}, {"w": jnp.asarray(0.1)}, batch, jax.random.PRNGKey(0))
        assert float(metrics["epochs"]) == epochs and float(metrics["updates"]) == 4 * epochs
        # Adam's first steps move each coordinate by ~lr whatever the gradient's size
        np.testing.assert_allclose(f64(new["w"]), 0.1 * 4 * epochs, rtol=1e-3)


def test_learning_rate_anneals_linearly_to_zero_over_the_trained_iterations():
    config = compose(TINY + ["env=mountain_car"])  # 128 steps / 32 per iteration = 4 iterations
    fractions = [float(ppo.lr_fraction(config, jnp.asarray(i))) for i in range(4)]
    np.testing.assert_allclose(fractions, [1.0, 0.75, 0.5, 0.25])
    constant = config.replace(ppo=dataclasses.replace(config.ppo, anneal_lr=False))
    assert float(ppo.lr_fraction(constant, jnp.asarray(3))) == 1.0


# -- normalisers -----------------------------------------------------------------------------------
class NpRunningMeanStd:
    """gymnasium's RunningMeanStd, float64."""

    def __init__(self, shape=()):
        self.mean, self.var, self.count = np.zeros(shape), np.ones(shape), 1e-4

    def update(self, x):
        batch_mean, batch_var, n = x.mean(0), x.var(0), x.shape[0]
        delta, total = batch_mean - self.mean, self.count + n
        self.mean = self.mean + delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total
        self.count = total


def test_observation_normaliser_matches_a_numpy_running_computation():
    rng = np.random.default_rng(2)
    reference, stats = NpRunningMeanStd((3,)), ppo.running_stats((3,))
    update = jax.jit(ppo.update_stats)
    for _ in range(20):
        batch = rng.normal(loc=[5.0, -2.0, 0.0], scale=[3.0, 0.1, 50.0], size=(8, 3))
        reference.update(batch)
        stats = update(stats, jnp.asarray(batch, jnp.float32))
    np.testing.assert_allclose(f64(stats.mean), reference.mean, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(f64(stats.var), reference.var, rtol=1e-4)
    np.testing.assert_allclose(float(stats.count), reference.count, rtol=1e-6)
    obs = rng.normal(size=(4, 3)) * 200
    expected = np.clip((obs - reference.mean) / np.sqrt(reference.var + 1e-8), -10, 10)
    np.testing.assert_allclose(f64(ppo.normalize(stats, jnp.asarray(obs, jnp.float32), 10.0)), expected, rtol=1e-4, atol=1e-4)
    assert np.abs(expected).max() == 10.0  # the clip was exercised

    # the deterministic policy includes the normaliser stored in actor_params
    networks = ppo.ppo_networks(3, [-0.5] * 2, [0.5] * 2, (8,))
    actor, _ = jax.jit(networks.init)(jax.random.PRNGKey(0))
    actor = {**actor, "obs_norm": stats}
    mean, _ = jax.jit(networks.distribution)(actor["net"], jnp.asarray(expected, jnp.float32))
    mode = jax.jit(networks.mode)
    np.testing.assert_allclose(f64(mode(actor, jnp.asarray(obs, jnp.float32))), np.clip(f64(mean), -0.5, 0.5),
                               rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(f64(mode(actor, jnp.asarray(obs[0], jnp.float32))), np.clip(f64(mean[0]), -0.5, 0.5),
                               rtol=1e-4, atol=1e-6)  # one unbatched observation, as evaluation passes it


def test_reward_normaliser_matches_a_numpy_running_computation():
    rng = np.random.default_rng(3)
    gamma, num_envs = 0.9, 4
    reference, returns = NpRunningMeanStd(), np.zeros(num_envs)
    norm = ppo.reward_normalizer(num_envs)
    step = jax.jit(ppo.normalize_reward)
    for t in range(30):
        reward = rng.normal(loc=3.0, scale=20.0, size=num_envs) * (1 + 10 * (t == 0))
        terminated = (rng.uniform(size=num_envs) < 0.2).astype(np.float64)
        returns = returns * gamma * (1 - terminated) + reward
        reference.update(returns)
        expected = np.clip(reward / np.sqrt(reference.var + 1e-8), -10, 10)
        norm, scaled = step(norm, jnp.asarray(reward, jnp.float32), jnp.asarray(terminated, jnp.float32), gamma)
        np.testing.assert_allclose(f64(scaled), expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(f64(norm.returns), returns, rtol=1e-4)
    np.testing.assert_allclose(float(norm.stats.var), reference.var, rtol=1e-4)


# -- networks and the rollout on a probe task --------------------------------------------------------
def test_networks_use_cleanrl_initialisation():
    networks = ppo.ppo_networks(5, [-1.0] * 3, [1.0] * 3, (16, 16))
    actor, critic = jax.jit(networks.init)(jax.random.PRNGKey(0))
    layers = actor["net"]["params"]["mean"]
    first = np.asarray(layers["Dense_0"]["kernel"], np.float64)
    np.testing.assert_allclose(first.T @ first if first.shape[0] > first.shape[1] else first @ first.T,
                               2.0 * np.eye(min(first.shape)), atol=1e-5)  # orthogonal, gain sqrt(2)
    out = np.asarray(layers["Dense_2"]["kernel"], np.float64)
    np.testing.assert_allclose(out.T @ out, 0.01**2 * np.eye(3), atol=1e-8)  # output layer gain 0.01
    value_out = np.asarray(critic["params"]["TanhMLP_0"]["Dense_2"]["kernel"], np.float64)
    np.testing.assert_allclose(value_out.T @ value_out, np.eye(1), atol=1e-5)  # critic output gain 1
    np.testing.assert_array_equal(np.asarray(actor["net"]["params"]["log_std"]), np.zeros(3))
    assert not any(np.asarray(layer["bias"]).any() for layer in layers.values())


class CutOrEnd(ProbeTask):
    """obs = [kind, step]; kind 1 terminates after 2 steps, kind 0 runs to the time limit. Reward 1."""

    observation_size, bound = 2, 0.1

    def reset(self, rng):
        return self.start(jnp.stack([jax.random.bernoulli(rng, 0.5).astype(jnp.float32), jnp.zeros(())]))

    def step(self, state, action):
        obs = state.obs.at[1].add(1.0)
        done = (state.obs[0] * (obs[1] >= 2)).astype(jnp.float32)
        return state.replace(obs=obs, reward=jnp.ones(()), done=done)


def test_rollout_stores_unclipped_actions_and_the_final_observation_value():
    config = compose(TINY + ["env=mountain_car", "ppo.num_steps=10", "chunk_steps=40", "ppo.normalize_reward=false"])
    trainer = ppo.make_train(config, CutOrEnd(), 3)
    networks = trainer.policy_networks
    state = trainer.init(*run_keys(config))
    run = select_run(state.runs, 0)
    run = jax.tree.map(jnp.asarray, run)
    rollout = jax.jit(ppo.make_rollout(trainer.env, networks, config, keep_raw_obs=True))
    after, traj, last_value, stats = rollout(run)
    traj = jax.tree.map(np.asarray, traj)
    # the action is the unclipped Gaussian sample (std 1 >> the 0.1 bound) and its log-prob
    assert np.abs(traj["action"]).max() > 0.5
    log_prob = jax.jit(lambda net, obs, action: ppo.gaussian_log_prob(*networks.distribution(net, obs), action))
    np.testing.assert_allclose(traj["log_prob"], f64(log_prob(run.policy_agent.actor_params["net"], traj["obs"], traj["action"])),
                               rtol=1e-5)
    # both flags, from the probe's rules
    kind, step = traj["raw_obs"][..., 0], traj["raw_obs"][..., 1]
    np.testing.assert_array_equal(traj["terminated"], (kind == 1) & (step == 1))
    np.testing.assert_array_equal(traj["truncated"], (kind == 0) & (step == 2))
    # final_value: V at the true final observation, under the normaliser of that step
    truncated = traj["truncated"] > 0
    assert truncated.any() and np.all(traj["raw_next_obs"][truncated][:, 1] == 3)
    # the normaliser saw the reset batch and then every step's observations
    counts = float(after.policy_agent.actor_params["obs_norm"].count)
    np.testing.assert_allclose(counts, 1e-4 + config.num_envs * 11, rtol=1e-6)
    recomputed = replayed_final_values(networks, run, after, traj)
    np.testing.assert_allclose(traj["final_value"], recomputed, rtol=1e-4, atol=1e-5)
    assert np.isfinite(f64(last_value)).all()


def replayed_final_values(networks, run, after, traj):
    """Replays the normaliser over the observations each step left in the env state (the next
    stored one; after the last step, the rollout's final state) and evaluates V at each true
    final observation under the statistics of its step."""
    stats = run.policy_agent.actor_params["obs_norm"]
    left = np.concatenate([traj["raw_obs"][1:], np.asarray(after.env_state.obs)[None]])

    @jax.jit
    def step(stats, left, final_obs):
        stats = ppo.update_stats(stats, left)
        return stats, networks.critic.apply(run.policy_agent.critic_params, ppo.normalize(stats, final_obs, ppo.OBS_CLIP))

    out = []
    for t in range(left.shape[0]):
        stats, value = step(stats, jnp.asarray(left[t]), jnp.asarray(traj["raw_next_obs"][t]))
        out.append(np.asarray(value))
    return np.stack(out)


# -- tiny runs through the runner ------------------------------------------------------------------
@pytest.fixture(scope="module")
def mountain_car():
    config = compose(TINY + ["env=mountain_car", "seed=[0,1]", "ppo.learning_rate=[3e-4,1e-3]"])
    return two_chunks_then_runner(ppo.make_train(config), config)


def check_rows(rows, config):
    assert len(rows) == config.num_chunks * config.num_runs
    for row in rows:
        for key in ("policy_agent/policy_loss", "policy_agent/value_loss", "policy_agent/entropy_loss",
                    "policy_agent/approx_kl", "policy_agent/clipfrac", "policy_agent/explained_variance",
                    "policy_agent/learning_rate", "policy_agent/params_finite", "episode_return_mean", "env_reward_per_step"):
            assert key in row, key
        assert np.isfinite([row[k] for k in row if k.endswith("loss")]).all()
        assert row["policy_agent/params_finite"]
        assert row["policy_agent/updates"] == iterations(config) * config.ppo.update_epochs * config.ppo.num_minibatches


def iterations(config):
    return config.chunk_steps // (config.num_envs * config.ppo.num_steps)


def test_mountain_car_smoke_run(mountain_car):
    config, result = mountain_car["config"], mountain_car["result"]
    check_rows(result.rows, config)
    assert int(result.state.counters.iteration) == config.num_chunks * iterations(config)
    lrs = {(r["run"], r["chunk"]): r["policy_agent/learning_rate"] for r in result.rows}
    # run 1 sweeps lr 1e-3; annealed over 4 iterations: chunk 0 averages fractions 1 and 0.75
    np.testing.assert_allclose(lrs[(1, 0)], 1e-3 * 0.875, rtol=1e-5)
    np.testing.assert_allclose(lrs[(0, 1)], 3e-4 * 0.375, rtol=1e-5)
    assert mountain_car["trainer"].buffer_bytes() == 4 * 4 * 8 * 4 * (2 + 1 + 6)  # R·N·T·4 bytes·(obs, action, 6 scalars)


def test_ant_far_smoke_run():
    config = compose(["algo=ppo", "env=ant_far", "num_envs=2", "ppo.num_steps=4", "ppo.num_minibatches=2",
                      "ppo.update_epochs=1", "chunk_steps=8", "total_steps=16", "tensorboard=false", "progress=false"])
    result = runner.train(config, write=False)
    check_rows(result.rows, config)
    actor = select_run(result.state.runs.policy_agent.actor_params, 0)
    assert actor["obs_norm"].mean.shape == (result.state.runs.env_state.obs.shape[-1],)


def test_second_chunk_does_not_trace_again(mountain_car):
    assert mountain_car["traces_after_two"] == 1
    assert mountain_car["trainer"].traces["chunk"] == 1  # the runner's lowering reused the trace


def test_two_seeds_start_from_different_parameters(mountain_car):
    first = mountain_car["first"].policy_agent.actor_params  # runs: seed 0 (lr 3e-4, 1e-3), seed 1 (lr 3e-4, 1e-3)
    kernels = [layer["kernel"] for layer in first["net"]["params"]["mean"].values()]
    assert all(not np.allclose(k[0], k[2]) for k in kernels)
    assert not np.allclose(first["obs_norm"].mean[0], first["obs_norm"].mean[2])  # different reset observations
    # the same seed starts alike whatever its learning rate, and the learning rate then matters
    for leaf in jax.tree.leaves(first):
        np.testing.assert_array_equal(leaf[0], leaf[1])
    final = mountain_car["result"].state.runs.policy_agent.critic_params
    assert any(not np.allclose(np.asarray(k)[0], np.asarray(k)[1]) for k in jax.tree.leaves(final))


# -- learning (slow) -------------------------------------------------------------------------------
class PointToOrigin(ProbeTask):
    """A 2-D point, started uniformly in [-1, 1]², moves by 0.1·action (action in [-1, 1]²) and
    is rewarded -|position|; 30 steps. Random actions return about -20; heading straight for
    the origin returns about -2."""

    observation_size, action_size = 2, 2

    def reset(self, rng):
        return self.start(jax.random.uniform(rng, (2,), jnp.float32, -1.0, 1.0))

    def step(self, state, action):
        obs = jnp.clip(state.obs + 0.1 * action, -2.0, 2.0)
        distance = jnp.linalg.norm(obs)
        return state.replace(obs=obs, reward=-distance, done=jnp.zeros(()), info={**state.info, "success": (distance < 0.1).astype(jnp.float32)})


@pytest.mark.slow
def test_ppo_learns_to_reach_the_origin():
    """Measured on the 2-core CPU (3 seeds, 61,440 env steps, about 5 s of training after a
    30 s compile): training returns go from about -18..-24 in the first chunk to about -4.4
    in the last; the deterministic policy (`mode`, through `relara_jax.evaluate`) returns
    -3.0..-3.7, against -2.3 for the best straight-line controller (200k steps: -2.5)."""
    config = compose(["algo=ppo", "env=mountain_car", "seed=[0,1,2]", "num_envs=16", "ppo.num_steps=64",
                      "ppo.num_minibatches=8", "chunk_steps=10240", "total_steps=61440", "tensorboard=false", "progress=false"])
    trainer = ppo.make_train(config, PointToOrigin(), 30)
    result = runner.train(config, write=False, trainer=trainer)
    first = [r["episode_return_mean"] for r in result.rows[:3]]
    last = [r["episode_return_mean"] for r in result.rows[-3:]]
    setup = evaluation.EvalSetup(config, PointToOrigin(), trainer.policy_networks, None, 30)
    stats, _ = evaluation.evaluate_actors(setup, result.state.runs.policy_agent.actor_params, episodes=256)
    deterministic = stats["return"].mean(axis=1)
    print(f"PPO on PointToOrigin: first chunk returns {first}, last chunk returns {last}, deterministic policy "
          f"{deterministic}; train {result.train_seconds:.1f} s, compile {result.compile_seconds:.1f} s")
    assert all(r < -12 for r in first) and all(r > -6 for r in last), (first, last)
    assert np.all(deterministic > -4.5), deterministic


@pytest.mark.slow
def test_ppo_solves_mountain_car():
    """Measured on the 2-core CPU (2 seeds, 98,304 env steps, about 4 s of training after a
    10 s compile): success rate 0.5-0.8 in the first chunk (the unit-std Gaussian explores
    enough to reach the flag), then every episode reaches it, returns about 89-93 (the best
    is about 94)."""
    config = compose(["algo=ppo", "env=mountain_car", "seed=[0,1]", "num_envs=16", "ppo.num_steps=128",
                      "ppo.num_minibatches=8", "chunk_steps=32768", "total_steps=98304", "tensorboard=false",
                      "progress=false"])
    result = runner.train(config, write=False)
    last = [r for r in result.rows if r["chunk"] == config.num_chunks - 1]
    print("PPO on mountain_car, last chunk: returns", [r["episode_return_mean"] for r in last], "success",
          [r["success_rate"] for r in last], f"; train {result.train_seconds:.1f} s, compile {result.compile_seconds:.1f} s")
    assert all(r["episode_return_mean"] > 80 and r["success_rate"] > 0.95 for r in last), last
