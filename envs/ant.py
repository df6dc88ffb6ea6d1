"""The four ant tasks: AntStand, AntSpeed, AntFar and AntVeryFar.

Reward 1 when the goal condition holds after the step, else 0. Terminates when the torso
height leaves [0.2, 1.0] or the state is not finite. The observation is Brax's ant
observation (qpos without x, y; then qvel) followed by the achieved and the desired value
of the goal quantity.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ._base import MjxTask, PhysicsConfig, f32


@dataclasses.dataclass(frozen=True)
class AntConfig(PhysicsConfig):
    goal: str = "distance"  # "height" | "speed" | "distance"
    threshold: float = 3.0  # torso z (m), |x-velocity| (m/s) or planar distance (m)
    healthy_z_range: tuple[float, float] = (0.2, 1.0)  # inclusive, as gymnasium's Ant-v4
    reset_noise_scale: float = 0.1  # qpos ~ U(±scale), qvel ~ N(0, scale)
    episode_length: int = 200
    n_frames: int = 5  # 5 × 0.01 s = 0.05 s per step


class AntGoal(MjxTask):
    def __init__(self, config: AntConfig = AntConfig()):
        if config.goal not in ("height", "speed", "distance"):
            raise ValueError(f"goal must be one of height, speed, distance; got {config.goal!r}")
        self.config = config
        super().__init__("ant", config)

    def _noisy_start(self, key):
        key_q, key_v = jax.random.split(key)
        s = self._reset_noise_scale
        qpos = self.sys.qpos0 + jax.random.uniform(key_q, (self.sys.nq,), minval=-s, maxval=s)
        qvel = s * jax.random.normal(key_v, (self.sys.nv,))
        return f32(qpos), f32(qvel)

    def goal_value(self, data_before, data_after):
        goal = self.config.goal
        if goal == "height":
            return data_after.qpos[2]
        if goal == "speed":
            # The torso is the free-joint root, so its frame position is qpos[:3].
            return (data_after.qpos[0] - data_before.qpos[0]) / self.dt
        return jnp.linalg.norm(data_after.qpos[:2])

    def success(self, goal_value):
        if self.config.goal == "speed":
            return jnp.abs(goal_value) > self.config.threshold
        return goal_value >= self.config.threshold

    def terminated(self, data):
        z = data.qpos[2]
        low, high = self.config.healthy_z_range
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        return ~(finite & (z >= low) & (z <= high))

    def observe(self, data, goal_value):
        return f32(
            jnp.concatenate([data.qpos[2:], data.qvel, jnp.stack([goal_value, f32(self.config.threshold)])])
        )
