"""`variants`: runs that differ in β, the shaping, the truncation rule, the shaping window or
α's learning rate share one compiled program, and each run equals its variant trained alone."""

import numpy as np
import pytest
from test_trainer import FLOAT_TOL, max_diff, tiny, train_chunks

from relara_jax import runner
from relara_jax.cli import compose
from relara_jax.config import VARIANT_KEYS, ConfigError
from relara_jax.relara import run_hyper, select_run

# Short episodes, so that time limits happen (bootstrap_truncation has something to change);
# the policy agent's burn-in ends before the second half (second_half changes the run). One
# chunk of 30 iterations: CPU rounding differs between programs of 1 and of 5 runs, and Adam
# amplifies it over longer training, most in the reward agent's residual nets (a plain β grid
# of 5 runs shows the same: 3e-2 after 100 iterations).
SETTINGS = dict(env_overrides={"episode_length": 20}, total_steps=120, chunk_steps=120, policy_agent={"burn_in": 40})
REWARD_AGENT_TOL = 10 * FLOAT_TOL  # measured: at most 3.4e-4, against 1.3e-2 or more between variants
VARIANTS = [
    {},
    {"shaping": "batch_mean"},
    {"bootstrap_truncation": False},
    {"reward_agent": {"active": "second_half"}},
    {"policy_agent": {"alpha_lr": 3e-3}, "reward_agent": {"alpha_lr": 3e-3}, "beta": 0.5},
]


@pytest.fixture(scope="module")
def merged():
    config = tiny(variants=VARIANTS, **SETTINGS)
    return config, runner.train(config, write=False)


def test_variants_compose_into_a_grid_of_seeds_times_variants():
    config = compose(["env=mountain_car", "seed=[0,1]",
                      "variants=[{},{shaping:batch_mean},{reward_agent.active:first_half,beta:0.4}]"])
    assert config.num_runs == 6 and config.grid == [(0, 0.2), (0, 0.2), (0, 0.4), (1, 0.2), (1, 0.2), (1, 0.4)]
    assert [config.variant_label(i) for i in range(3)] == [
        "base", "shaping=batch_mean", "beta=0.4,reward_agent.active=first_half"]
    assert [config.run_variant(r) for r in range(6)] == [0, 1, 2, 0, 1, 2]
    alone = config.variant_config(2)
    assert alone.variants == () and alone.betas == (0.4,) and alone.reward_agent.active == "first_half"
    hyper = run_hyper(config)
    np.testing.assert_array_equal(hyper["batch_mean"], [0, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(hyper["shaping_until"], [2**31 - 1, 2**31 - 1, 500_000] * 2)
    np.testing.assert_allclose(hyper["beta"], [0.2, 0.2, 0.4] * 2)
    # the config round-trips through its dict (run directories and checkpoints store it)
    assert type(config).from_dict(config.to_dict()) == config


@pytest.mark.parametrize("overrides, message", [
    (["variants=[{policy_agent.hidden:[3]}]"], "cannot vary within one program; valid keys: " + ", ".join(VARIANT_KEYS)),
    (["variants=[{shaping:mean}]"], "variant 0 (shaping=mean): shaping must be one of per_sample, batch_mean"),
    (["variants=[{beta:1.5}]"], "variant 0 (beta=1.5): beta must lie in [0, 1]"),
    (["beta=[0.1,0.2]", "variants=[{shaping:batch_mean}]"], "give beta inside each variant"),
    (["variants=[{},{}]"], "repeated entries"),
    (["algo=td3", "variants=[{beta:0.1}]"], "variants are ReLara/SAC settings"),
    (["reward_agent=off", "variants=[{reward_agent.active:first_half}]"], "trains no reward agent"),
    (["variants=[3]"], "each entry of variants must be a mapping"),
])
def test_a_bad_variant_is_refused_before_anything_compiles(overrides, message):
    with pytest.raises(ConfigError) as error:
        compose(["env=mountain_car", *overrides])
    assert message in str(error.value)


def test_rows_name_their_variant(merged):
    config, result = merged
    labels = [config.variant_label(i) for i in range(len(VARIANTS))]
    last = result.rows[-config.num_runs:]
    assert [row["variant"] for row in last] == labels
    assert [row["beta"] for row in last] == [0.2, 0.2, 0.2, 0.2, 0.5]


@pytest.mark.parametrize("index", range(len(VARIANTS)))
def test_each_run_of_a_variants_program_equals_its_variant_trained_alone(merged, index):
    """The per-run switches are the settings: run i equals variant i's own program (the
    static path of every earlier test), and differs from the base run by far more."""
    config, result = merged
    _, alone, _ = train_chunks(config.variant_config(index))
    runs = result.state.runs
    same = max_diff(select_run(runs.policy_agent, index), select_run(alone.runs.policy_agent, 0))
    assert same < FLOAT_TOL
    assert max_diff(select_run(runs.reward_agent, index), select_run(alone.runs.reward_agent, 0)) < REWARD_AGENT_TOL
    if index:
        from_base = max_diff(select_run(runs.policy_agent, index), select_run(runs.policy_agent, 0))
        assert from_base > 20 * max(same, 1e-6), f"variant {config.variant_label(index)} changed nothing"
