"""Shared test set-up: CPU only, a persistent compilation cache, and no silent empty runs.

A selection without slow tests (the default `make test`) compiles with XLA's backend
optimisations off (`jax_disable_most_optimizations`, inherited by the CLI subprocesses through
the environment). On a 2-core CPU a ReLara chunk of ant_far then compiles in about 22 s instead
of 40 s, its init in 7 s instead of 20 s. The programs are tiny, so they lose less in run time
than they save in compile time: the tests that train longest got slower (the studies' merged
variants, 104 s to 136 s), and the whole default run with an empty cache fell from 1573 s to
1103 s (2026-12-14). The same code is traced either way; only XLA's optimisation passes differ,
and the slow tests (learning, benchmarks) keep them, as every training run does.
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

_CACHE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
# In the environment too: the train command run in-process (`cli.setup_compilation_cache`) and
# the CLI subprocesses keep this cache instead of the user's.
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


# The files that take longest in the default run (by `--durations`) start first: `make test`
# hands whole files (or groups of files, below) to its two workers, so a long one started last
# would leave one worker idle.
LONGEST_FIRST = ("test_envs.py", "test_trainer.py", "test_sac_settings.py", "test_variants.py", "test_checkpoint.py",
                 "test_signal.py", "test_cli.py", "test_ppo.py", "test_fetch.py", "test_rnd.py", "test_rosa.py", "test_explors.py",
                 "test_wrappers.py", "test_td3.py", "test_collection.py")


# Files whose tests share compiled functions within one process (`_env_fixtures`' cached envs;
# test_checkpoint's micro sweep, which test_signal, test_evaluate and test_hardware reuse) form one
# xdist group: `make test` (`--dist loadgroup`) runs a group on one worker, every other file alone.
GROUPS = {"test_envs.py": "mjx_envs", "test_env_tasks.py": "mjx_envs", "test_wrappers.py": "mjx_envs",
          "test_mountain_car.py": "mjx_envs", "test_checkpoint.py": "micro_sweep", "test_signal.py": "micro_sweep",
          "test_evaluate.py": "micro_sweep", "test_hardware.py": "micro_sweep"}


def group_of(item) -> str:
    return GROUPS.get(item.path.name, item.path.name)


class _Groups:
    @pytest.hookimpl(tryfirst=True)  # before xdist reads the groups
    def pytest_collection_modifyitems(self, items):
        for item in items:
            item.add_marker(pytest.mark.xdist_group(group_of(item)))


def pytest_configure(config):
    config.pluginmanager.register(_Groups(), "relara-xdist-groups")


@pytest.hookimpl(trylast=True)  # after `-m`/`-k` deselection
def pytest_collection_modifyitems(session, config, items):
    if not items:
        raise pytest.UsageError("no tests were selected: an empty test run must not pass")
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    def file_rank(item):
        return rank.get(item.path.name, len(rank))

    group_rank = {}  # a group starts where its longest file would
    for item in items:
        group = group_of(item)
        group_rank[group] = min(group_rank.get(group, len(rank)), file_rank(item))
    # stable: each group keeps its files together, each file its order
    items.sort(key=lambda item: (group_rank[group_of(item)], file_rank(item)))
    if not any(item.get_closest_marker("slow") for item in items):
        os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
        jax.config.update("jax_disable_most_optimizations", True)
