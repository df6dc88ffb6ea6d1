"""experiments/bench_bounds.py: its variants really are the trainer with the named pieces swapped
out (same matmul shapes, no trunk biases, plain SGD steps), the swap is undone afterwards, bad
arguments fail with the valid choices, and (slow) the script times and reports on CPU."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _experiments import load

from relara_jax import networks, relara
from relara_jax.algos import make_train
from relara_jax.cli import compose
from relara_jax.relara import run_keys

TINY = ["env=mountain_car", "num_envs=4", "grad_steps=2", "chunk_steps=40", "policy_agent.batch_size=16",
        "reward_agent.batch_size=16", "policy_agent.buffer_size=400", "reward_agent.buffer_size=400",
        "progress=false", "tensorboard=false"]


def _leaves(tree, name):
    return [leaf for path, leaf in jax.tree_util.tree_leaves_with_path(tree) if path[-1].key == name]


def _agent_params(variant):
    bb = load("bench_bounds")
    config = compose(TINY)
    with bb.swapped(variant):
        trainer = make_train(config)
        state = trainer.init(*run_keys(config))
    return state.runs.policy_agent, state.runs.reward_agent


def test_matmul_only_trunks_keep_every_kernel_shape_and_drop_the_trunk_biases():
    real = _agent_params("real")
    swapped = _agent_params("matmul-only trunks")
    for real_agent, agent in zip(real, swapped, strict=True):
        for field in ("actor_params", "critic_params"):
            ours, theirs = getattr(agent, field), getattr(real_agent, field)
            assert sorted(k.shape for k in _leaves(ours, "kernel")) == sorted(k.shape for k in _leaves(theirs, "kernel"))
            # only the heads keep a bias: mean and log_std for an actor, the Q output (twin) for a critic
            assert len(_leaves(ours, "bias")) == (2 if field == "actor_params" else 1)
            assert len(_leaves(theirs, "bias")) > len(_leaves(ours, "bias"))
    # the swap is undone when the block closes
    assert networks.ResidualTrunk.__name__ == "ResidualTrunk" and networks.MLPTrunk.__name__ == "MLPTrunk"


def test_matmul_only_residual_trunk_is_the_product_of_its_kernels():
    bb = load("bench_bounds")
    _, residual = bb.matmul_only_modules()
    trunk = residual(width=8, blocks=2, out=4)
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 5))
    params = trunk.init(jax.random.PRNGKey(1), x)
    kernels = [params["params"][f"MatmulDense_{i}"]["kernel"] for i in range(6)]
    expected = x
    for k in kernels:
        expected = expected @ k
    np.testing.assert_allclose(trunk.apply(params, x), expected, rtol=1e-5, atol=1e-6)


def test_no_adam_steps_are_plain_sgd_and_are_undone_afterwards():
    bb = load("bench_bounds")
    real_step = relara._adam_step
    params, grads = {"w": jnp.array([1.0, -2.0])}, {"w": jnp.array([0.5, 4.0])}
    with bb.swapped("no Adam"):
        new, opt_state = relara._adam_step(params, "state", grads, 0.1)
    np.testing.assert_allclose(new["w"], [0.95, -2.4])
    assert opt_state == "state"
    assert relara._adam_step is real_step


def test_bad_arguments_name_the_valid_choices(capsys):
    bb = load("bench_bounds")
    with pytest.raises(SystemExit):
        bb.parse_args(["--variants", "real,fast"])
    err = capsys.readouterr().err
    assert "'fast'" in err and "valid choices: real, collection only" in err
    with pytest.raises(SystemExit):
        bb.parse_args(["--runs", "1"])
    assert "--runs must be at least 2" in capsys.readouterr().err
    for bad in ("8:2", "8:2:24", "0:2:64"):
        with pytest.raises(SystemExit):
            bb.parse_args(["--fused-config", bad])
        assert "--fused-config" in capsys.readouterr().err


@pytest.mark.slow
def test_quick_bounds_time_each_variant_at_one_and_all_runs(tmp_path):
    bb = load("bench_bounds")
    doc, out = tmp_path / "performance.md", tmp_path / "bounds.json"
    doc.write_text("# Performance\n\n<!-- BEGIN physics -->\nkept\n<!-- END physics -->\n")
    bb.main(["--quick", "--env", "mountain_car", "--runs", "2", "--variants", "real,matmul-only trunks and no Adam",
             "--repeats", "1", "--compile-workers", "2", "--doc", str(doc), "--json", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [(r["variant"], r["runs"]) for r in rows] == [
        ("real", 1), ("real", 2), ("matmul-only trunks and no Adam", 1), ("matmul-only trunks and no Adam", 2)]
    for r in rows:
        assert r["aggregate_steps_per_s"] > 0 and "error" not in r, r
    text = doc.read_text()
    assert "<!-- BEGIN physics -->\nkept\n<!-- END physics -->" in text
    assert "| real |" in text and "| matmul-only trunks and no Adam |" in text
    real_one = rows[0]["iteration_ms"]
    assert f"at most {2 / 8 * real_one:.1f} ms" in text


def test_fused_residual_blocks_train_the_reward_agent_with_stacked_block_weights(monkeypatch):
    """The candidate variant: the reward agent's trunks hold their blocks as two stacked
    parameters, the policy agent's are untouched, and a chunk trains with the kernels (in the
    interpreter on the CPU) to finite losses; the swap is undone afterwards."""
    bb = load("bench_bounds")
    tk = load("trunk_kernels")
    monkeypatch.setitem(tk.FUSED_CONFIG, "block_rows", 16)
    config = compose([*TINY, "reward_agent.burn_in=4", "policy_agent.burn_in=8"])
    with bb.swapped("fused residual blocks"):
        trainer = make_train(config)
        state = trainer.init(*run_keys(config))
        state, summary = trainer.chunk(state)
    assert networks.ResidualTrunk.__name__ == "ResidualTrunk"
    reward, policy = state.runs.reward_agent, state.runs.policy_agent
    assert [k.shape[-3:] for k in _leaves(reward.actor_params, "blocks_kernel")] == [(6, 256, 256)]
    assert [k.shape[-3:] for k in _leaves(reward.critic_params, "blocks_kernel")] == [(6, 256, 256)]
    assert not _leaves(policy.critic_params, "blocks_kernel")
    losses = {k: v for k, v in summary.items() if "loss" in k}
    assert losses and all(np.all(np.isfinite(np.asarray(v))) for v in losses.values())
    assert float(np.abs(np.asarray(summary["reward_agent/critic_loss"])).sum()) > 0
