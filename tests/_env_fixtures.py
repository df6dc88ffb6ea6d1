"""Compiled task functions shared by the env tests.

MJX compiles slowly on CPU, so every env is built once per test session and its jitted
functions are reused for all tests. States and hand-built data are always passed as
arguments (never closed over), so nothing retraces.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from relara_jax import envs

MJX_TASKS = [n for n in envs.names() if n != "mountain_car"]
# XLA's optimisations for one jitted function, where the default run turns them off for all
# (tests/conftest.py): for a program that runs much longer than it compiles.
OPTIMIZED = {"xla_backend_optimization_level": 3, "xla_llvm_disable_expensive_passes": False}


class Compiled:
    """One env and its jitted functions."""

    def __init__(self, name: str, **overrides):
        self.name = name
        self.env = envs.make(name, **overrides)
        self.reset = jax.jit(self.env.reset)
        self.step = jax.jit(self.env.step)
        if isinstance(self.env, envs.MjxTask):
            env = self.env
            # Hand-built data: batches of qpos/qvel, without any physics.
            self.terminated = jax.jit(jax.vmap(lambda q, v: env.terminated(env.init_data(q, v))))
            # The reward of a step from `qpos_before` to `qpos_after` (the goals read only qpos).
            self.reward = jax.jit(jax.vmap(lambda qb, qa: _reward(env, env.init_data(qb, _qvel0(env)), env.init_data(qa, _qvel0(env)))))
            self.success = jax.jit(jax.vmap(env.success))

    def data(self, qpos, qvel=None) -> mjx.Data:
        """An mjx.Data (float32) with the given qpos/qvel written into the env's template."""
        env = self.env
        qvel = np.zeros(env.sys.nv, np.float32) if qvel is None else qvel
        return env.init_data(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))

    def state_with(self, state, qpos=None, qvel=None):
        """`state` with its pipeline qpos/qvel replaced (as numpy arrays)."""
        d = state.pipeline_state
        qpos = d.qpos if qpos is None else jnp.asarray(qpos, jnp.float32)
        qvel = d.qvel if qvel is None else jnp.asarray(qvel, jnp.float32)
        return state.replace(pipeline_state=d.replace(qpos=qpos, qvel=qvel))


def _qvel0(env):
    return jnp.zeros((env.sys.nv,), jnp.float32)


def _reward(env, before, after):
    return env.success(env.goal_value(before, after)).astype(jnp.float32)


@functools.cache
def compiled(name: str, **overrides) -> Compiled:
    return Compiled(name, **overrides)


@functools.cache
def wrapped(name: str, episode_length: int | None = None, **overrides):
    """The task inside the training wrappers, with jitted reset and step."""
    env = envs.make(name, **overrides)
    env_w = envs.wrap_for_training(env, episode_length or env.config.episode_length)
    return env_w, jax.jit(env_w.reset), jax.jit(env_w.step)


def uniform_actions(env, rng: np.random.Generator, n: int) -> np.ndarray:
    low, high = env.action_bounds
    return rng.uniform(low, high, size=(n, len(low))).astype(np.float32)


def avals(tree):
    """(treedef, [(shape, dtype, weak_type) per leaf]) of a pytree of arrays or ShapeDtypeStructs."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    out = []
    for leaf in leaves:
        if isinstance(leaf, jax.ShapeDtypeStruct):
            out.append((tuple(leaf.shape), leaf.dtype, bool(leaf.weak_type)))
        else:
            aval = jax.typeof(leaf)
            out.append((tuple(aval.shape), aval.dtype, bool(aval.weak_type)))
    return treedef, out


def aval_differences(a, b) -> list[str]:
    """Human-readable differences between the avals of two pytrees (empty when identical)."""
    treedef_a, leaves_a = avals(a)
    treedef_b, leaves_b = avals(b)
    if treedef_a != treedef_b:
        return [f"tree structure differs:\n{treedef_a}\n{treedef_b}"]
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(a)[0]]
    return [f"{p}: {x} vs {y}" for p, x, y in zip(paths, leaves_a, leaves_b, strict=True) if x != y]


@functools.cache
def forward(name: str):
    """jitted mjx.forward for the task's model (data passed as an argument)."""
    sys = compiled(name).env.sys
    return jax.jit(lambda d: mjx.forward(sys, d))


@functools.cache
def kinematics(name: str):
    """jitted mjx.kinematics (body positions from qpos; much cheaper to compile than forward)."""
    return kinematics_of(compiled(name))


@functools.cache
def kinematics_of(c: Compiled):
    """jitted mjx.kinematics of a compiled env."""
    sys = c.env.sys
    return jax.jit(lambda d: mjx.kinematics(sys, d))


def body_id(env, name: str) -> int:
    import mujoco

    return mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
