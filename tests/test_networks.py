"""Network shapes and blocks as the paper's Appendix B describes them."""

import jax
import jax.numpy as jnp
import numpy as np

from relara_jax.networks import ResidualBlock, policy_agent_networks, reward_agent_networks


def shapes(params):
    return {
        "/".join(str(getattr(k, "key", k)) for k in path): tuple(x.shape)
        for path, x in jax.tree_util.tree_leaves_with_path(params)
    }


def test_policy_agent_is_a_256_256_mlp_with_twin_critics():
    nets = policy_agent_networks(29, -np.ones(8), np.ones(8))
    actor, critic = nets.init(jax.random.PRNGKey(0))
    kernels = sorted(s for n, s in shapes(actor).items() if n.endswith("kernel"))
    assert kernels == sorted([(29, 256), (256, 256), (256, 8), (256, 8)])
    critic_kernels = sorted(s for n, s in shapes(critic).items() if n.endswith("kernel"))
    assert critic_kernels == sorted([(2, 37, 256), (2, 256, 256), (2, 256, 1)])  # twin: leading axis 2
    q = nets.critic.apply(critic, jnp.ones((5, 29)), jnp.zeros((5, 8)))
    assert q.shape == (2, 5) and not np.allclose(q[0], q[1])  # two independently initialised critics


def test_reward_agent_has_three_residual_blocks_and_a_128_layer():
    nets = reward_agent_networks(29 + 8)
    actor, critic = nets.init(jax.random.PRNGKey(1))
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
