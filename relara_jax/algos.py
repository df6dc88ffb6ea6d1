"""The algorithms behind `algo=`: one `make_train(config)` for all of them.

- `relara` (default): ReLara, `relara_jax.relara`; `sac` is the same trainer without its
  reward agent (`reward_agent=off`), the paper's SAC baseline.
- `td3`, `ppo`, `rnd` (RND on PPO): `relara_jax.baselines`, one file each.

Every trainer has the same face (`init`, a jitted `chunk`, `buffer_bytes`, `traces`, `env`,
`policy_networks`), so the runner, checkpoints, evaluation and the CLI drive them alike.
"""

from __future__ import annotations

import importlib

from relara_jax.config import ALGOS, ConfigError, TrainConfig

MODULES = {"relara": "relara_jax.relara", "sac": "relara_jax.relara", "td3": "relara_jax.baselines.td3",
           "ppo": "relara_jax.baselines.ppo", "rnd": "relara_jax.baselines.rnd"}
assert set(MODULES) == set(ALGOS)


def module_of(config: TrainConfig):
    if config.algo not in MODULES:
        raise ConfigError(f"unknown algo {config.algo!r}; valid choices: {', '.join(MODULES)}")
    return importlib.import_module(MODULES[config.algo])


def make_train(config: TrainConfig, task=None, episode_length: int | None = None):
    """The trainer of `config.algo` (see each module for its algorithm and defaults)."""
    return module_of(config).make_train(config, task=task, episode_length=episode_length)


def run_keys(config: TrainConfig):
    """What `trainer.init` takes: one PRNG key per run of the grid (`config.grid` order), and
    the runs' hyperparameters (`run_values` of the algorithm's module: ReLara's `Hyper` fields,
    a baseline's swept value)."""
    from relara_jax import loop

    return loop.seed_keys(config), module_of(config).run_values(config)
