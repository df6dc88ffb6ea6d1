"""Network shapes and blocks as the paper's Appendix B describes them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _probes import f64

from relara_jax.networks import ResidualBlock, policy_agent_networks, reward_agent_networks


def shapes(params):
    return {
        "/".join(str(getattr(k, "key", k)) for k in path): tuple(x.shape)
        for path, x in jax.tree_util.tree_leaves_with_path(params)
    }


@pytest.fixture(scope="module")
def pa():  # initialising is the slow part (seconds): done once for the shape and forward tests
    nets = policy_agent_networks(29, -np.ones(8), np.ones(8))
    return (nets, *nets.init(jax.random.PRNGKey(0)))


@pytest.fixture(scope="module")
def ra():
    nets = reward_agent_networks(29 + 8)
    return (nets, *nets.init(jax.random.PRNGKey(1)))


def test_policy_agent_is_a_256_256_mlp_with_twin_critics(pa):
    nets, actor, critic = pa
    kernels = sorted(s for n, s in shapes(actor).items() if n.endswith("kernel"))
    assert kernels == sorted([(29, 256), (256, 256), (256, 8), (256, 8)])
    critic_kernels = sorted(s for n, s in shapes(critic).items() if n.endswith("kernel"))
    assert critic_kernels == sorted([(2, 37, 256), (2, 256, 256), (2, 256, 1)])  # twin: leading axis 2
    q = nets.critic.apply(critic, jnp.ones((5, 29)), jnp.zeros((5, 8)))
    assert q.shape == (2, 5) and not np.allclose(q[0], q[1])  # two independently initialised critics


def test_reward_agent_has_three_residual_blocks_and_a_128_layer(ra):
    nets, actor, critic = ra
    kernels = [s for n, s in shapes(actor).items() if n.endswith("kernel")]
    assert sorted(kernels) == sorted([(37, 256)] + [(256, 256)] * 6 + [(256, 128), (128, 1), (128, 1)])
    critic_kernels = [s for n, s in shapes(critic).items() if n.endswith("kernel")]
    assert sorted(critic_kernels) == sorted([(2, 38, 256)] + [(2, 256, 256)] * 6 + [(2, 256, 128), (2, 128, 1)])
    suggestion, _ = nets.sample(actor, jnp.ones((64, 37)) * 3, jax.random.PRNGKey(2))
    assert suggestion.shape == (64, 1) and float(jnp.max(jnp.abs(suggestion))) <= 1.0


def test_residual_block_computes_relu_of_fc2_relu_fc1_plus_input():
    block = ResidualBlock(4)
    x = jax.random.normal(jax.random.PRNGKey(3), (6, 4))
    params = block.init(jax.random.PRNGKey(4), x)
    p = params["params"]
    fc1, fc2 = p["fc1"], p["fc2"]
    h = np.maximum(np.asarray(x) @ np.asarray(fc1["kernel"]) + np.asarray(fc1["bias"]), 0)
    expected = np.maximum(h @ np.asarray(fc2["kernel"]) + np.asarray(fc2["bias"]) + np.asarray(x), 0)
    np.testing.assert_allclose(np.asarray(block.apply(params, x)), expected, rtol=1e-5, atol=1e-6)


def test_initialisation_follows_pytorch_linear_default():
    nets = policy_agent_networks(29, -np.ones(8), np.ones(8))
    actor, _ = nets.init(jax.random.PRNGKey(5))
    first = actor["params"]["trunk"]["TorchDense_0"]
    bound = 1 / np.sqrt(29)
    for leaf in (first["kernel"], first["bias"]):
        leaf = np.asarray(leaf)
        assert np.max(np.abs(leaf)) <= bound and np.max(np.abs(leaf)) > 0.9 * bound
    assert np.std(np.asarray(first["bias"])) > 0  # biases are not zero-initialised, as in torch


def _jaxpr_dtypes(fn, *args):
    """The dtypes of every intermediate value of `fn(*args)`, from its jaxpr."""
    jaxpr = jax.make_jaxpr(fn)(*args).jaxpr
    return {str(v.aval.dtype) for eqn in jaxpr.eqns for v in eqn.outvars}


def test_bfloat16_compute_keeps_float32_params_and_outputs_and_tracks_float32():
    obs, action = jax.random.normal(jax.random.PRNGKey(6), (32, 37)), jnp.zeros((32, 1))
    f32, b16 = reward_agent_networks(37), reward_agent_networks(37, dtype=jnp.bfloat16)
    actor, critic = f32.init(jax.random.PRNGKey(7))
    actor_b, critic_b = b16.init(jax.random.PRNGKey(7))
    # the same float32 parameters, whatever the compute dtype
    assert jax.tree.all(
        jax.tree.map(
            lambda a, b: a.dtype == b.dtype == jnp.float32 and bool(jnp.all(a == b)),
            (actor, critic),
            (actor_b, critic_b),
        )
    )
    q32, q16 = f32.critic.apply(critic, obs, action), b16.critic.apply(critic, obs, action)
    (mean32, log_std32), (mean16, log_std16) = f32.actor.apply(actor, obs), b16.actor.apply(actor, obs)
    for a, b in ((q32, q16), (mean32, mean16), (log_std32, log_std16)):
        assert b.dtype == jnp.float32  # outputs are cast back before any loss
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0.05, atol=0.02)  # bfloat16 has 8 bits
        assert not np.array_equal(np.asarray(a), np.asarray(b))  # but the computation did change dtype
    # the activations themselves are bfloat16 (what saves memory traffic), the float32 graph has none
    assert "bfloat16" in _jaxpr_dtypes(lambda p: b16.critic.apply(p, obs, action), critic)
    assert "bfloat16" not in _jaxpr_dtypes(lambda p: f32.critic.apply(p, obs, action), critic)
    grads = jax.grad(lambda p: jnp.sum(b16.critic.apply(p, obs, action)))(critic)
    assert jax.tree.all(jax.tree.map(lambda g: g.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(g))), grads))


def test_policy_agent_bfloat16_outputs_are_float32():
    nets = policy_agent_networks(29, -np.ones(8), np.ones(8), dtype=jnp.bfloat16)
    actor, critic = nets.init(jax.random.PRNGKey(8))
    action, log_prob = nets.sample(actor, jnp.ones((4, 29)), jax.random.PRNGKey(9))
    assert action.dtype == log_prob.dtype == jnp.float32
    assert nets.critic.apply(critic, jnp.ones((4, 29)), action).dtype == jnp.float32


def test_critics_trace_without_making_module_classes_so_threads_can_trace_at_once():
    # `nn.vmap` of a class makes a subclass, and flax edits the base class's dataclass fields while
    # it does; made per trace, two compile threads raced on them (KeyError: 'parent').
    from concurrent.futures import ThreadPoolExecutor

    from relara_jax.networks import QNetwork

    nets = reward_agent_networks(6)
    nets.init(jax.random.PRNGKey(0))
    classes = set(QNetwork.__subclasses__())  # strong references: none of these can be collected

    def trace(seed):
        jax.eval_shape(nets.init, jax.random.PRNGKey(seed))
        return seed

    with ThreadPoolExecutor(8) as pool:
        assert sorted(pool.map(trace, range(32))) == list(range(32))
    assert set(QNetwork.__subclasses__()) <= classes  # no class made while tracing


# -- whole forward passes against NumPy float64 (spec "Two agents") ----------------------------
def _dense(p, x):
    return x @ p["kernel"] + p["bias"]


def _relu(x):
    return np.maximum(x, 0.0)


def np_residual_trunk(p, x, relu_first=False, skip=True, relu_last=True):
    """Linear(in, 256) with no activation, 3 blocks y = relu(fc2(relu(fc1(x))) + x), Linear(256, 128) + ReLU.
    The switches write out the plausible mistakes, to check that the comparison can tell them apart."""
    x = _dense(p["TorchDense_0"], x)
    x = _relu(x) if relu_first else x
    for i in range(3):
        block = p[f"ResidualBlock_{i}"]
        x = _relu(_dense(block["fc2"], _relu(_dense(block["fc1"], x))) + (x if skip else 0.0))
    x = _dense(p["TorchDense_1"], x)
    return _relu(x) if relu_last else x


def np_mlp_trunk(p, x, layers=2):
    for i in range(layers):
        x = _relu(_dense(p[f"TorchDense_{i}"], x))
    return x


def np_heads(p, h):
    mean, raw = _dense(p["mean"], h), _dense(p["log_std"], h)
    return mean, -5.0 + 0.5 * (2.0 - (-5.0)) * (np.tanh(raw) + 1.0)


def np_twin_q(p, trunk_name, trunk, obs, action):
    x = np.concatenate([obs, action], -1)
    one = lambda k: jax.tree.map(lambda leaf: leaf[k], p)  # noqa: E731 -- critic k of the vmapped pair
    return np.stack([_dense(one(k)["VmapQNetwork_0"]["TorchDense_0"], trunk(one(k)[trunk_name], x))[:, 0] for k in (0, 1)])


TOL = dict(rtol=1e-4, atol=1e-5)


def assert_forward_matches(nets, actor, critic, obs, second_input, trunk, trunk_name):
    """The actor's mean and squashed log-std and the twin critics on (obs, second_input) equal the
    NumPy float64 forward with `trunk`; returns the expected mean and the critics' output."""
    a, c = f64(actor)["params"], f64(critic)["params"]
    mean, log_std = nets.actor.apply(actor, jnp.asarray(obs, jnp.float32))
    expected_mean, expected_log_std = np_heads(a, trunk(a["trunk"], obs))
    np.testing.assert_allclose(np.asarray(mean), expected_mean, **TOL)
    np.testing.assert_allclose(np.asarray(log_std), expected_log_std, **TOL)
    q = nets.critic.apply(critic, jnp.asarray(obs, jnp.float32), jnp.asarray(second_input, jnp.float32))
    np.testing.assert_allclose(np.asarray(q), np_twin_q(c, trunk_name, trunk, obs, second_input), **TOL)
    return expected_mean, np.asarray(q)


def test_reward_agent_forward_matches_numpy_float64(ra):
    nets, actor, critic = ra
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(12), (16, 37)), np.float64) * 2.0
    suggestion = np.linspace(-1.0, 1.0, 16)[:, None]
    a, c = f64(actor)["params"], f64(critic)["params"]
    expected_mean, q = assert_forward_matches(nets, actor, critic, obs, suggestion, np_residual_trunk, "ResidualTrunk_0")

    # the comparison can tell the architecture from its plausible mistakes (far beyond the tolerance)
    for mistake in (dict(relu_first=True), dict(skip=False), dict(relu_last=False)):
        wrong_mean, _ = np_heads(a, np_residual_trunk(a["trunk"], obs, **mistake))
        wrong_q = np_twin_q(c, "ResidualTrunk_0", lambda p, x, m=mistake: np_residual_trunk(p, x, **m), obs, suggestion)
        assert np.max(np.abs(wrong_mean - expected_mean)) > 1e-3, mistake
        assert np.max(np.abs(wrong_q - np.asarray(q))) > 1e-3, mistake


def test_policy_agent_forward_matches_numpy_float64(pa):
    nets, actor, critic = pa
    low, high = -np.ones(8), np.ones(8)
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(14), (16, 29)), np.float64) * 2.0
    action = np.asarray(jax.random.uniform(jax.random.PRNGKey(15), (16, 8), minval=-1.0, maxval=1.0), np.float64)
    expected_mean, _ = assert_forward_matches(nets, actor, critic, obs, action, np_mlp_trunk, "MLPTrunk_0")
    # and the deterministic action is tanh(mean) rescaled to the bounds
    np.testing.assert_allclose(np.asarray(nets.mode(actor, jnp.asarray(obs, jnp.float32))),
                               np.tanh(expected_mean) * (high - low) / 2 + (high + low) / 2, **TOL)
