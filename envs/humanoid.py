"""The two humanoid tasks, with the authors' crossed names.

- HumanKeep (`humanoid_keep`) uses the humanoidstandup model: the robot starts lying down
  and must lift its torso to 0.2 m. It never terminates.
- HumanStand (`humanoid_stand`) uses the humanoid model: the robot starts upright and must
  keep its torso at or above 1.3 m. It terminates when the torso leaves (1.0, 2.0).

The observation is that of gymnasium's Humanoid-v4 and HumanoidStandup-v4, which the
authors' tasks use unchanged (376 numbers on gymnasium's model): qpos without x, y; qvel;
`cinert`, `cvel`, `qfrc_actuator` and `cfrc_ext`, each flattened over all bodies or dofs.
Gymnasium computes `cfrc_ext` with `mj_rnePostConstraint` after the last substep of a step,
and the start state comes from `mj_forward` (so `cfrc_ext` is zero there); the task does the
same with MJX. `observation="positions"` keeps qpos[2:] and qvel alone (45 numbers).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from mujoco import mjx

from ._base import MjxTask, PhysicsConfig, f32, impl

ROBOTS = ("humanoid", "humanoidstandup")
OBSERVATIONS = ("full", "positions")


@dataclasses.dataclass(frozen=True)
class HumanoidConfig(PhysicsConfig):
    robot: str = "humanoid"  # or "humanoidstandup"
    threshold: float = 1.3  # torso z (m)
    healthy_z_range: tuple[float, float] | None = (1.0, 2.0)  # exclusive; None: never terminates
    reset_noise_scale: float = 1e-2  # uniform on qpos and qvel
    episode_length: int = 200
    n_frames: int = 5  # 5 × 0.003 s = 0.015 s per step
    observation: str = "full"  # "full": gymnasium's v4 observation; "positions": qpos[2:] and qvel


class HumanoidHeight(MjxTask):
    def __init__(self, config: HumanoidConfig = HumanoidConfig()):
        if config.robot not in ROBOTS:
            raise ValueError(f"robot must be one of {', '.join(ROBOTS)}; got {config.robot!r}")
        if config.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {', '.join(OBSERVATIONS)}; got {config.observation!r}")
        self.config = config
        super().__init__(config.robot, config)

    def init_data(self, qpos, qvel):
        data = super().init_data(qpos, qvel)
        if self.config.observation == "positions":
            return data
        # What gymnasium's mj_forward at reset gives the observation: body frames, then the
        # com-based inertias and velocities. Actuator and contact forces are zero at the start.
        data = mjx.kinematics(self.sys, data)
        data = mjx.com_pos(self.sys, data)
        return mjx.com_vel(self.sys, data)

    def physics_step(self, data, action):
        data = super().physics_step(data, action)
        if self.config.observation == "positions":
            return data
        return mjx.rne_postconstraint(self.sys, data)

    def goal_value(self, data_before, data_after):
        return data_after.qpos[2]

    def success(self, goal_value):
        return goal_value >= self.config.threshold

    def terminated(self, data):
        if self.config.healthy_z_range is None:
            return jnp.zeros((), dtype=bool)
        low, high = self.config.healthy_z_range
        z = data.qpos[2]
        return ~((z > low) & (z < high))

    def observe(self, data, goal_value):
        parts = [data.qpos[2:], data.qvel]
        if self.config.observation == "full":
            parts += [impl(data).cinert.ravel(), data.cvel.ravel(), data.qfrc_actuator, impl(data).cfrc_ext.ravel()]
        return f32(jnp.concatenate(parts))
