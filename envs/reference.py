"""A task's physics replayed on CPU MuJoCo (float64), for checking the MJX tasks against it.

`cpu_rollout` steps a MuJoCo model as gymnasium's `MujocoEnv` does (`mj_step` with the
frame skip, then `mj_rnePostConstraint`) and `task_rollout` steps the MJX task the same way
from the same state with the same actions. Both return qpos, qvel and the observation arrays
that gymnasium's v4 environments read, per env step, so the two can be compared entry by entry.
`divergence` gives the largest qpos difference per step; against the divergence of two CPU
rollouts whose starts differ by a tiny perturbation it tells how long a chaotic system lets
two correct simulators agree.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ._base import MjxTask, impl

FIELDS = ("qpos", "qvel", "cinert", "cvel", "qfrc_actuator", "cfrc_ext")


def gymnasium_model(robot: str, solver: str = "model") -> mujoco.MjModel:
    """The vendored gymnasium model file as CPU MuJoCo loads it; `solver="newton"` replaces
    the file's solver by Newton (the solver MJX has) and keeps the rest."""
    from ._physics import _GYMNASIUM_ASSETS

    mj = mujoco.MjModel.from_xml_path(str(_GYMNASIUM_ASSETS / f"{robot}.xml"))
    if solver == "newton":
        mj.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    return mj


def cpu_rollout(mj: mujoco.MjModel, qpos, qvel, actions, n_frames: int) -> dict[str, np.ndarray]:
    """Each field after each of `len(actions)` env steps, stepped as gymnasium does."""
    d = mujoco.MjData(mj)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(mj, d)
    out = {f: [] for f in FIELDS}
    for action in actions:
        d.ctrl[:] = action
        mujoco.mj_step(mj, d, nstep=n_frames)
        mujoco.mj_rnePostConstraint(mj, d)
        for f in FIELDS:
            out[f].append(np.array(getattr(d, f), np.float64).ravel())
    return {f: np.stack(v) for f, v in out.items()}


def task_step_fn(task: MjxTask):
    """A jitted (data, action) -> (data, fields) of one env step of the task's physics,
    with `cfrc_ext` computed after the last substep as gymnasium does."""

    def step(data, action):
        data = task.physics_step(data, action)
        with_forces = mujoco.mjx.rne_postconstraint(task.sys, data)
        fields = {f: jnp.ravel(getattr(impl(with_forces), f) if f in ("cinert", "cfrc_ext") else getattr(with_forces, f))
                  for f in FIELDS}
        return data, fields

    return jax.jit(step)


def task_rollout(task: MjxTask, step_fn, qpos, qvel, actions) -> dict[str, np.ndarray]:
    """The MJX task's fields after each env step, from the same start and actions."""
    data = task.init_data(jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))
    out = {f: [] for f in FIELDS}
    for action in actions:
        data, fields = step_fn(data, jnp.asarray(action, jnp.float32))
        for f in FIELDS:
            out[f].append(np.asarray(fields[f], np.float64))
    return {f: np.stack(v) for f, v in out.items()}


def divergence(a: dict, b: dict) -> np.ndarray:
    """The largest absolute qpos difference after each step."""
    return np.abs(a["qpos"] - b["qpos"]).max(axis=1)


def start_and_actions(task: MjxTask, steps: int, seed: int = 0):
    """A start drawn as the task's reset draws it (float64 copy) and uniform random actions."""
    qpos, qvel = jax.jit(task._noisy_start)(jax.random.PRNGKey(seed))
    low, high = task.action_bounds
    actions = np.random.default_rng(seed).uniform(low, high, size=(steps, len(low)))
    return np.asarray(qpos, np.float64), np.asarray(qvel, np.float64), actions.astype(np.float32)
