"""Shared pieces of the task suite: the MJX task base class and dtype helpers.

Every task follows the Brax `Env` API (`reset(key) -> State`, `step(state, action) -> State`).
Reset and step return identical avals: every leaf is a strong-typed float32/int32 array,
so a jitted rollout that starts from a reset state never retraces on its second call.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from ._physics import check_settings, load_mj_model, physics_for


def f32(x) -> jax.Array:
    """A strong-typed float32 array (Brax's own envs return weak-typed scalars)."""
    return jnp.asarray(x, dtype=jnp.float32)


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """The physics fields every MuJoCo task config starts with (see `_physics.py`)."""

    model: str = "gymnasium"  # "gymnasium": the authors' model files; "brax": Brax's versions
    solver: str = "fast"  # "fast": the calibrated cheap setting; "exact": the model file's own
    integrator: str | None = None  # "euler" | "rk4" | "implicitfast"; None: the setting's
    solver_iterations: int | None = None  # Newton iterations; None: the setting's
    solver_ls_iterations: int | None = None  # line-search steps; None: the setting's
    contacts: str | None = None  # "model" | "floor" (robot-floor pairs only); None: the setting's

    def __post_init__(self):
        # Refused when the config is made, before any model loads or anything compiles.
        check_settings(self.model, self.solver, **physics_fields(self))


# Physics fields of `physics_for` and the task-config fields that override them.
_OVERRIDE_FIELDS = (("integrator", "integrator"), ("iterations", "solver_iterations"),
                    ("ls_iterations", "solver_ls_iterations"), ("contacts", "contacts"))


def physics_fields(config) -> dict[str, Any]:
    """The physics overrides of a task config, as keyword arguments of `physics_for`."""
    return {name: getattr(config, field) for name, field in _OVERRIDE_FIELDS}


def impl(data: mjx.Data):
    """The fields MJX keeps on its JAX implementation (cinert, cfrc_ext, contacts)."""
    return getattr(data, "_impl", data)


class MjxEnv(Env):
    """What every task on `mujoco.mjx` shares: the Brax `Env` API over the model `self.sys`,
    `self._n_frames` substeps of `mjx.step` per env step."""

    sys: mjx.Model
    _n_frames: int

    @functools.cached_property
    def observation_size(self) -> int:  # traces reset: once per env
        return int(jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.shape[-1])

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return float(self.sys.opt.timestep) * self._n_frames

    def substeps(self, data: mjx.Data) -> mjx.Data:
        """`self._n_frames` steps of `mjx.step`, in one scan."""
        def substep(d, _):
            return mjx.step(self.sys, d), None

        return jax.lax.scan(substep, data, None, length=self._n_frames)[0]


class MjxTask(MjxEnv):
    """A sparse-reward task on a MuJoCo model, stepped with `mujoco.mjx` directly.

    `robot` names the model file (`ant`, `walker2d`, `humanoid`, `humanoidstandup`), `model`
    and `solver` choose its source and physics settings (see `_physics.py`), and the config's
    `integrator`, `solver_iterations`, `solver_ls_iterations` and `contacts` override parts
    of the setting. `pipeline_state` is an `mjx.Data`.

    Reset builds the start state from a template `mjx.Data` with the noisy `qpos`/`qvel`
    written in, without a `mjx.forward` pass: `mjx.step` recomputes every derived quantity
    from `qpos`/`qvel`, and the observation needs only `qpos`/`qvel`. That keeps auto-reset
    nearly free. The one thing `mjx.forward` would change is the free joint's quaternion,
    which it normalises (the reset noise leaves it unnormalised, as gymnasium does); `mjx.step`
    normalises it too, so the two starts differ by float32 rounding only. The tests check that
    the template start steps bit for bit like `mjx.forward`'s output.
    """

    def __init__(self, robot: str, config):
        self.physics = physics_for(robot, config.model, config.solver, **physics_fields(config))
        self.mj_model = load_mj_model(robot, config.model, self.physics)
        self.sys = mjx.put_model(self.mj_model)
        self._n_frames = config.n_frames
        self._reset_noise_scale = config.reset_noise_scale
        self._template = mjx.make_data(self.sys)
        ctrl_range = np.asarray(self.mj_model.actuator_ctrlrange, dtype=np.float32)
        self._action_low, self._action_high = ctrl_range[:, 0], ctrl_range[:, 1]

    # -- Brax Env API -------------------------------------------------------------------
    @property
    def action_size(self) -> int:
        return int(self.sys.nu)

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The actuator control range; actions outside it are clipped by MuJoCo."""
        return self._action_low, self._action_high

    # -- physics --------------------------------------------------------------------------
    def init_data(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        return self._template.replace(qpos=qpos, qvel=qvel)

    def physics_step(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        return self.substeps(data.replace(ctrl=action))

    def _noisy_start(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Uniform noise on qpos and qvel (walker and humanoids); the ant overrides qvel."""
        key_q, key_v = jax.random.split(key)
        s = self._reset_noise_scale
        qpos = self.sys.qpos0 + jax.random.uniform(key_q, (self.sys.nq,), minval=-s, maxval=s)
        qvel = jax.random.uniform(key_v, (self.sys.nv,), minval=-s, maxval=s)
        return f32(qpos), f32(qvel)

    # -- the task ---------------------------------------------------------------------------
    def observe(self, data: mjx.Data, goal_value: jax.Array) -> jax.Array:
        raise NotImplementedError

    def goal_value(self, data_before: mjx.Data, data_after: mjx.Data) -> jax.Array:
        """The achieved value of the task's goal quantity (height, speed or distance)."""
        raise NotImplementedError

    def success(self, goal_value: jax.Array) -> jax.Array:
        raise NotImplementedError

    def terminated(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def reset(self, rng: jax.Array) -> State:
        qpos, qvel = self._noisy_start(rng)
        data = self.init_data(qpos, qvel)
        goal_value = self.goal_value(data, data)
        return State(
            pipeline_state=data,
            obs=self.observe(data, goal_value),
            reward=f32(0.0),
            done=f32(0.0),
            metrics={"goal_value": f32(goal_value)},
            info={"success": f32(0.0)},
        )

    def step(self, state: State, action: jax.Array) -> State:
        data = self.physics_step(state.pipeline_state, action)
        goal_value = self.goal_value(state.pipeline_state, data)
        success = self.success(goal_value)
        return state.replace(
            pipeline_state=data,
            obs=self.observe(data, goal_value),
            reward=f32(success),
            done=f32(self.terminated(data)),
            metrics={**state.metrics, "goal_value": f32(goal_value)},
            info={**state.info, "success": f32(success)},
        )
