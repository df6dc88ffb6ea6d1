"""experiments/flops_train.py: the split of a compiled chunk's FLOPs into env step and gradient steps."""

import pytest
from _experiments import load

TINY = ["num_envs=16", "grad_steps=3", "chunk_steps=32", "total_steps=64", "policy_agent.buffer_size=256",
        "reward_agent.buffer_size=256"]


def _split_with(probe, batch, more):
    ft = load("flops_train")
    extra = TINY + [f"policy_agent.batch_size={batch}", f"reward_agent.batch_size={batch}", *more]
    return ft.split(ft.parse_args(["--env", "mountain_car", "--probe-envs", str(probe), "--extra", *extra]))


def _split(probe, batch):
    return _split_with(probe, batch, [])


def test_the_split_does_not_depend_on_the_probe():
    a, b = _split(4, 16), _split(8, 16)
    for key in ("env_step", "grad", "policy_grad", "reward_grad"):
        assert a[key] > 0
        assert a[key] == pytest.approx(b[key], rel=0.02), key  # the env share is linear in the env count
    assert a["iteration"] == pytest.approx(a["env_step"] + 3 * a["grad"])


@pytest.mark.slow
def test_a_gradient_step_scales_with_the_batch():
    # A gradient step's matmuls are linear in the batch: twice the batch, about twice the FLOPs.
    a, double = _split(4, 16), _split(4, 32)
    assert double["grad"] / a["grad"] == pytest.approx(2.0, rel=0.05)
    assert double["env_step"] == pytest.approx(a["env_step"], rel=0.02)


def test_a_probe_outside_the_env_count_is_refused():
    with pytest.raises(SystemExit, match="--probe-envs must be between 1 and num_envs - 1"):
        _split(16, 16)


def test_the_actors_round_is_counted_once_per_gradient_step_whatever_the_policy_frequency():
    # The cost analysis counts the actors' branch (policy_frequency rounds) at every step ...
    ft = load("flops_train")
    base = ["env=mountain_car", *TINY, "policy_agent.batch_size=16", "reward_agent.batch_size=16"]
    assert ft.chunk_flops(base + ["reward_agent.policy_frequency=2"]) > ft.chunk_flops(base + ["reward_agent.policy_frequency=1"])
    # ... but it runs every policy_frequency-th step: one round per step on average, for any k.
    assert _split(4, 16)["grad"] == pytest.approx(_split_with(4, 16, ["reward_agent.policy_frequency=3"])["grad"])
