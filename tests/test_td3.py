"""TD3: the losses against NumPy float64, target policy smoothing, the delayed update, smoke runs
through the runner on ant_far and mountain_car, the retrace guard, independent runs of the
seed × exploration_noise grid, and (slow) learning on probe tasks with known answers."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _probes import LinearTwinQ, ProbeTask, TwoStateProbe, f64, np_q

from relara_jax import algos, runner
from relara_jax.algos import run_keys
from relara_jax.baselines import td3
from relara_jax.cli import compose
from relara_jax.config import TrainConfig
from relara_jax.loop import select_run
from relara_jax.losses import discount_mask

B, OBS, ACT = 5, 3, 2
LOW, HIGH = np.array([-2.0, -0.5]), np.array([2.0, 1.5])
SCALE, BIAS = (HIGH - LOW) / 2, (HIGH + LOW) / 2


class LinearPreTanh(nn.Module):
    """μ(s) = tanh(s·W + b)·scale + bias once `TD3Networks.mode` applies its tanh."""

    @nn.compact
    def __call__(self, obs):
        return nn.Dense(ACT, name="mu")(obs)


def linear_networks():
    return td3.TD3Networks(LinearPreTanh(), LinearTwinQ(), LOW.astype(np.float32), HIGH.astype(np.float32), OBS)


def np_mode(params, obs):
    p = params["params"]["mu"]
    return np.tanh(obs @ np.asarray(p["kernel"], np.float64) + np.asarray(p["bias"], np.float64)) * SCALE + BIAS


@pytest.fixture(scope="module")
def setup():
    networks = linear_networks()
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    actor, critic = networks.init(keys[0])
    target_actor, target_critic = networks.init(keys[1])
    rng = np.random.default_rng(0)
    batch = {
        "obs": rng.normal(size=(B, OBS)).astype(np.float32),
        "action": rng.uniform(-0.5, 0.5, size=(B, ACT)).astype(np.float32),
        "reward": np.array([0.0, 1.0, 2.0, -1.0, 1.0], np.float32),
        "next_obs": rng.normal(size=(B, OBS)).astype(np.float32),
        "terminated": np.array([0.0, 0.0, 1.0, 0.0, 0.0], np.float32),  # row 2 terminated
        "truncated": np.array([0.0, 1.0, 0.0, 0.0, 1.0], np.float32),  # rows 1 and 4 truncated
    }
    return dict(networks=networks, actor=actor, critic=critic, target_actor=target_actor,
                target_critic=target_critic, batch=batch)


# -- losses by hand --------------------------------------------------------------------------------
def target_by_hand(s, key, gamma, mask, policy_noise, noise_clip):
    b = f64(s["batch"])
    eps = np.asarray(jax.random.normal(key, (B, ACT)), np.float64)
    noise = np.clip(eps * policy_noise, -noise_clip, noise_clip) * SCALE
    next_action = np.clip(np_mode(s["target_actor"], b["next_obs"]) + noise, LOW, HIGH)
    next_q = np.min(np_q(s["target_critic"], b["next_obs"], next_action), axis=0)
    return b["reward"] + gamma * mask * next_q


@pytest.mark.parametrize("bootstrap_truncation", [True, False])
def test_critic_target_and_loss_by_hand(setup, bootstrap_truncation):
    s, gamma, key = setup, 0.9, jax.random.PRNGKey(11)
    mask = discount_mask(s["batch"], bootstrap_truncation)
    target = td3.critic_target(s["networks"], s["target_actor"], s["target_critic"], s["batch"], key, gamma=gamma,
                               mask=mask, policy_noise=0.2, noise_clip=0.5)
    expected = target_by_hand(s, key, gamma, np.asarray(mask, np.float64), 0.2, 0.5)
    np.testing.assert_allclose(np.asarray(target), expected, rtol=1e-5, atol=1e-6)
    b = f64(s["batch"])
    assert float(target[2]) == pytest.approx(b["reward"][2])  # termination: no bootstrap
    truncated_bootstraps = abs(float(target[1]) - b["reward"][1]) > 1e-3
    assert truncated_bootstraps == bootstrap_truncation  # truncation: bootstraps unless time limits count as terminal

    loss, metrics = td3.critic_loss(s["networks"], s["critic"], s["batch"], target)
    q = np_q(s["critic"], b["obs"], b["action"])
    np.testing.assert_allclose(float(loss), np.sum(np.mean((q - expected) ** 2, axis=-1)), rtol=1e-5)
    np.testing.assert_allclose(float(metrics["q_mean"]), np.mean(q), rtol=1e-5, atol=1e-7)

    # the gradient of Q_1's kernel: (2/B)·Σ (Q_1 - y)·[s, a]; none reaches the target
    grads = jax.grad(lambda c: td3.critic_loss(s["networks"], c, s["batch"], target)[0])(s["critic"])
    x = np.concatenate([b["obs"], b["action"]], -1)
    np.testing.assert_allclose(np.asarray(grads["params"]["q1"]["kernel"])[:, 0], 2 / B * (q[0] - expected) @ x,
                               rtol=1e-4, atol=1e-6)
    target_grad = jax.grad(lambda y: td3.critic_loss(s["networks"], s["critic"], s["batch"], y)[0])(target)
    assert float(jnp.max(jnp.abs(target_grad))) == 0.0


def test_actor_loss_and_its_gradient_by_hand(setup):
    s = setup
    b = f64(s["batch"])
    loss, _ = td3.actor_loss(s["networks"], s["actor"], s["critic"], s["batch"]["obs"])
    action = np_mode(s["actor"], b["obs"])
    np.testing.assert_allclose(float(loss), -np.mean(np_q(s["critic"], b["obs"], action)[0]), rtol=1e-5)

    # dμ/dW through tanh and the scale, times ∂Q_1/∂a (the action rows of Q_1's linear kernel)
    grads = jax.grad(lambda p: td3.actor_loss(s["networks"], p, s["critic"], s["batch"]["obs"])[0])(s["actor"])
    p = f64(s["actor"])["params"]["mu"]
    pre = b["obs"] @ p["kernel"] + p["bias"]
    dq_da = np.asarray(s["critic"]["params"]["q1"]["kernel"], np.float64)[OBS:, 0]
    upstream = -(dq_da * SCALE * (1 - np.tanh(pre) ** 2)) / B  # [B, ACT]
    np.testing.assert_allclose(np.asarray(grads["params"]["mu"]["kernel"]), b["obs"].T @ upstream, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(np.asarray(grads["params"]["mu"]["bias"]), upstream.sum(0), rtol=1e-4, atol=1e-7)

    # only Q_1 drives the actor: changing Q_2 changes nothing
    critic = jax.tree.map(lambda x: x, s["critic"])
    critic["params"]["q2"] = jax.tree.map(lambda x: x + 5.0, critic["params"]["q2"])
    assert float(td3.actor_loss(s["networks"], s["actor"], critic, s["batch"]["obs"])[0]) == float(loss)


def test_target_policy_smoothing_noise_is_clipped(setup):
    s = setup
    networks = s["networks"]
    centred = jax.tree.map(jnp.zeros_like, s["target_actor"])  # μ'(s') = bias, away from the bounds
    next_obs = jnp.asarray(np.random.default_rng(1).normal(size=(4000, OBS)), jnp.float32)
    key = jax.random.PRNGKey(2)
    eps = np.asarray(jax.random.normal(key, (4000, ACT)), np.float64)

    wide = np.asarray(td3.smoothed_target_action(networks, centred, next_obs, key, 10.0, 0.3), np.float64) - BIAS
    np.testing.assert_allclose(wide, np.clip(eps * 10.0, -0.3, 0.3) * SCALE, rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(wide) <= 0.3 * SCALE + 1e-6)
    assert np.mean(np.isclose(np.abs(wide), 0.3 * SCALE)) > 0.9  # σ = 10: nearly every draw is clipped

    narrow = np.asarray(td3.smoothed_target_action(networks, centred, next_obs, key, 0.01, 0.3), np.float64) - BIAS
    np.testing.assert_allclose(narrow, eps * 0.01 * SCALE, rtol=1e-4, atol=1e-6)  # no clip: N(0, σ·scale)

    at_high = jax.tree.map(lambda x: x, centred)
    at_high["params"]["mu"]["bias"] = jnp.full((ACT,), 20.0)  # μ'(s') = high
    pushed = np.asarray(td3.smoothed_target_action(networks, at_high, next_obs, key, 0.2, 0.5))
    assert np.all(pushed <= HIGH) and np.mean(pushed == HIGH.astype(np.float32)) > 0.4  # clipped to the bounds


# -- the delayed update ------------------------------------------------------------------------------
def changed(a, b):
    return any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def test_actor_and_targets_update_exactly_every_policy_frequency_critic_updates(setup):
    s, frequency, tau = setup, 3, 0.5
    config = TrainConfig.from_dict(dict(algo="td3", env="mountain_car", gamma=0.9,
                                        td3=dict(policy_frequency=frequency, tau=tau, learning_rate=1e-2)))
    networks = s["networks"]
    update = td3.make_update(networks, config)
    agent = td3.init_agent(networks, jax.random.PRNGKey(5))
    step = jax.jit(update)
    for count in range(1, 3 * frequency + 1):
        before = agent
        agent, metrics = step(before, s["batch"], jax.random.PRNGKey(count), jnp.int32(count))
        delayed = count % frequency == 0
        assert changed(agent.critic_params, before.critic_params)
        assert float(metrics["actor_updated"]) == float(delayed), count
        for name in ("actor_params", "actor_opt_state", "target_actor_params", "target_critic_params"):
            assert changed(getattr(agent, name), getattr(before, name)) == delayed, (count, name)
        if delayed:  # Polyak towards the just-updated actor and critics
            for field, online in (("target_actor_params", "actor_params"), ("target_critic_params", "critic_params")):
                expected = jax.tree.map(lambda t, o: tau * o + (1 - tau) * t, getattr(before, field), getattr(agent, online))
                for x, y in zip(jax.tree.leaves(getattr(agent, field)), jax.tree.leaves(expected), strict=True):
                    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6)
    # vmapped over runs with the shared, unbatched counter it stays a real conditional
    runs = jax.tree.map(lambda x: jnp.stack([x, x]), (agent, s["batch"]))
    jaxpr = jax.make_jaxpr(jax.vmap(update, in_axes=(0, 0, 0, None)))(
        runs[0], runs[1], jax.random.split(jax.random.PRNGKey(0), 2), jnp.int32(1))
    assert "cond[" in str(jaxpr)


# -- smoke runs through the runner -------------------------------------------------------------------
TINY = ["algo=td3", "num_envs=4", "grad_steps=2", "chunk_steps=40", "total_steps=80", "td3.batch_size=8",
        "td3.buffer_size=400", "td3.learning_starts=8", "td3.hidden=[16,16]", "tensorboard=false", "progress=false"]
LOSSES = ("policy_agent/critic_loss", "policy_agent/actor_loss", "policy_agent/q_mean")


def smoke(overrides):
    config = compose(TINY + overrides)
    trainer = algos.make_train(config)
    assert "update" in trainer.parts and trainer.parts["update"] is not None  # `algo=td3` dispatches to td3.make_train
    state = trainer.init(*run_keys(config))
    state, _ = trainer.chunk(state)
    state, _ = trainer.chunk(state)
    traced_directly = trainer.traces["chunk"]
    result = runner.train(config, write=False, trainer=trainer)
    return config, trainer, result, traced_directly


@pytest.fixture(scope="module")
def mountain_car():
    # seed 0 twice (noise 0.1 and 0.5), then seed 1 twice
    return smoke(["env=mountain_car", "seed=[0,1]", "td3.exploration_noise=[0.1,0.5]"])


def check_rows(config, result):
    assert len(result.rows) == config.num_chunks * config.num_runs
    iterations = config.chunk_steps // config.num_envs
    started = sum((i + 1) * config.num_envs > config.td3.learning_starts for i in range(iterations))
    for row in result.rows:
        for key in LOSSES + ("episode_return_mean", "success_rate", "env_reward_per_step", "policy_agent/updates"):
            assert key in row, key
        assert all(np.isfinite(row[key]) for key in LOSSES) and row["policy_agent/params_finite"]
    first, last = result.rows[0], result.rows[-1]
    assert first["policy_agent/updates"] == started * config.grad_steps  # learning starts after learning_starts
    assert last["policy_agent/updates"] == iterations * config.grad_steps
    total = int(result.state.counters.critic_updates)
    assert total == (started + iterations * (config.num_chunks - 1)) * config.grad_steps
    actor_updates = sum(r["policy_agent/actor_updates"] for r in result.rows if r["run"] == 0)
    assert actor_updates == total // config.td3.policy_frequency
    assert result.state.runs.reward_agent is None


def test_smoke_run_on_mountain_car(mountain_car):
    config, trainer, result, _ = mountain_car
    check_rows(config, result)
    assert [r["exploration_noise"] for r in result.rows[:4]] == [0.1, 0.5, 0.1, 0.5]
    assert trainer.buffer_bytes() == 4 * 400 * 4 * (2 + 1 + 1 + 2 + 1 + 1)  # runs × rows × float32 × row size
    # the evaluation's deterministic action lies inside the bounds
    action = trainer.policy_networks.mode(select_run(result.state.runs.policy_agent.actor_params, 0), jnp.ones((3, 2)) * 5)
    assert action.shape == (3, 1) and np.all(np.abs(np.asarray(action)) <= 1.0)


def test_smoke_run_on_ant_far():
    config, trainer, result, traced = smoke(["env=ant_far", "num_envs=2", "chunk_steps=8", "total_steps=16",
                                              "td3.learning_starts=4", "td3.batch_size=4", "td3.buffer_size=40",
                                              "td3.hidden=[8]", "grad_steps=1"])
    check_rows(config, result)
    assert traced == 1 and trainer.traces["chunk"] == 1


def test_second_chunk_does_not_trace_again(mountain_car):
    _, trainer, result, traced_directly = mountain_car
    assert traced_directly == 1  # two direct chunk calls traced once
    assert len(result.rows) == 8 and trainer.traces["chunk"] == 1  # the runner's lowering reuses the trace


def test_two_seeds_start_from_different_parameters(mountain_car):
    config, trainer, _, _ = mountain_car
    state = trainer.init(*run_keys(config))
    np.testing.assert_allclose(np.asarray(state.runs.hyper.exploration_noise), [0.1, 0.5, 0.1, 0.5])
    for field in ("actor_params", "critic_params"):
        for leaf in jax.tree.leaves(getattr(state.runs.policy_agent, field)):
            assert not np.allclose(np.asarray(leaf[0]), np.asarray(leaf[2]))  # seed 0 vs seed 1
            np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(leaf[1]))  # seed 0 under both noises
    agent = state.runs.policy_agent
    assert not changed(agent.target_actor_params, agent.actor_params)  # targets start as copies
    assert not np.allclose(np.asarray(state.runs.env_state.obs[0]), np.asarray(state.runs.env_state.obs[2]))


def test_each_exploration_noise_gives_its_own_run(mountain_car):
    _, _, result, _ = mountain_car
    agent = result.state.runs.policy_agent
    for leaf in jax.tree.leaves(agent.actor_params):  # same seed, noise 0.1 vs 0.5: only the noise differs
        assert not np.allclose(np.asarray(leaf[0]), np.asarray(leaf[1]))
    noise_01, noise_05 = ([r["env_reward_per_step"] for r in result.rows if r["run"] == run] for run in (0, 1))
    # MountainCar charges 0.1·a² per step: the bigger noise pays more once the actor acts
    assert noise_05[-1] < noise_01[-1]


# -- learning (slow) ------------------------------------------------------------------------------------
class PointToOrigin(ProbeTask):
    """A point on a line: x' = clip(x + 0.25·a, ±2), reward -|x'|, start x ~ U(±1), 16 steps.

    The best policy drives to 0 at full speed and stays: a = clip(-4x, ±1). Its return and the
    random policy's are computed below by hand."""

    speed, limit = 0.25, 2.0

    def reset(self, rng):
        return self.start(jax.random.uniform(rng, (1,), jnp.float32, -1.0, 1.0))

    def step(self, state, action):
        x = jnp.clip(state.obs + self.speed * jnp.clip(action, -1.0, 1.0), -self.limit, self.limit)
        reward = -jnp.abs(x[0])
        return state.replace(obs=x, reward=reward, info={**state.info, "success": (jnp.abs(x[0]) < 0.05).astype(jnp.float32)})


def rollout_return(policy, x0, steps=16):
    x, total = x0.copy(), np.zeros_like(x0)
    for _ in range(steps):
        x = np.clip(x + 0.25 * np.clip(policy(x), -1, 1), -2, 2)
        total -= np.abs(x)
    return total


@pytest.mark.slow
def test_td3_solves_the_point_probe():
    config = TrainConfig.from_dict(dict(
        algo="td3", env="mountain_car", seeds=(0, 1, 2), num_envs=4, grad_steps=2, chunk_steps=4000, total_steps=12000,
        progress=False, tensorboard=False,
        td3=dict(batch_size=64, buffer_size=12000, learning_starts=500, hidden=(64, 64), learning_rate=1e-3),
    ))
    trainer = td3.make_train(config, PointToOrigin(), 16)
    result = runner.train(config, write=False, trainer=trainer)
    x0 = np.linspace(-1, 1, 41)
    best = np.mean(rollout_return(lambda x: -4 * x, x0))
    rng = np.random.default_rng(0)
    uniform = np.mean(rollout_return(lambda x: rng.uniform(-1, 1, x.shape), x0))
    returns = []
    for run in range(config.num_runs):
        actor = select_run(result.state.runs.policy_agent.actor_params, run)
        mode = jax.jit(lambda obs, actor=actor: trainer.policy_networks.mode(actor, obs))
        returns.append(float(np.mean(rollout_return(lambda x, mode=mode: np.asarray(mode(x[:, None]))[:, 0], x0))))
    print(f"point probe: TD3 returns {returns}; best {best:.3f}; uniform {uniform:.3f}; "
          f"train {result.train_seconds:.1f} s, compile {result.compile_seconds:.1f} s")
    for value in returns:  # closes at least 90% of the gap from random to the best policy
        assert value > best - 0.1 * (best - uniform), (returns, best, uniform)


@pytest.mark.slow
@pytest.mark.parametrize("bootstrap_truncation", [True, False])
def test_probe_q_values_bootstrap_through_truncation_and_stop_at_termination(bootstrap_truncation):
    gamma, limit = 0.5, 10
    config = TrainConfig.from_dict(dict(
        algo="td3", env="mountain_car", num_envs=8, grad_steps=4, chunk_steps=4000, total_steps=4000, gamma=gamma,
        bootstrap_truncation=bootstrap_truncation, progress=False, tensorboard=False,
        td3=dict(batch_size=64, buffer_size=4000, learning_starts=200, tau=0.05, hidden=(32, 32), policy_frequency=1),
    ))
    trainer = td3.make_train(config, TwoStateProbe(), limit)
    state = trainer.init(*run_keys(config))
    state, _ = trainer.chunk(state)
    critic = select_run(state.runs.policy_agent.critic_params, 0)
    q = np.asarray(trainer.policy_networks.critic.apply(critic, jnp.array([[0.0], [1.0]]), jnp.zeros((2, 1))))
    q_continuing = 1 / (1 - gamma) if bootstrap_truncation else 1 / (1 - gamma * (1 - 1 / limit))
    np.testing.assert_allclose(q[:, 0], q_continuing, atol=0.06)  # Q(s=[0]): runs until the time limit
    np.testing.assert_allclose(q[:, 1], 1.0, atol=0.06)  # Q(s=[1]): terminates every step
