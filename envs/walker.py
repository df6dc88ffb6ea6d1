"""WalkerKeep: keep the walker's torso at or above 1.3 m.

Terminates when the torso height leaves (0.8, 2.0) or its angle leaves (-1, 1), as
gymnasium's Walker2d-v4. The observation is gymnasium's (qpos without x, with the absolute
torso height; then qvel clipped to ±10), then the achieved and desired torso height.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from ._base import MjxTask, PhysicsConfig, f32


@dataclasses.dataclass(frozen=True)
class WalkerConfig(PhysicsConfig):
    threshold: float = 1.3  # torso z (m)
    healthy_z_range: tuple[float, float] = (0.8, 2.0)  # exclusive
    healthy_angle_range: tuple[float, float] = (-1.0, 1.0)  # exclusive
    reset_noise_scale: float = 5e-3  # uniform on qpos and qvel
    episode_length: int = 200
    n_frames: int = 4  # 4 × 0.002 s = 0.008 s per step
    velocity_clip: float = 10.0  # the observation clips qvel to ±this, as gymnasium's Walker2d-v4


class WalkerKeep(MjxTask):
    def __init__(self, config: WalkerConfig = WalkerConfig()):
        self.config = config
        super().__init__("walker2d", config)
        # Gymnasium's rootz joint has ref 1.25, so its qpos[1] is the torso height; Brax's has
        # no reference, so its qpos[1] is the height *change* from the torso's 1.25 m.
        self._torso_offset = float(self.mj_model.body_pos[1][2] - self.mj_model.qpos0[1])

    def torso_height(self, data):
        return data.qpos[1] + self._torso_offset

    def goal_value(self, data_before, data_after):
        return self.torso_height(data_after)

    def success(self, goal_value):
        return goal_value >= self.config.threshold

    def terminated(self, data):
        z, angle = self.torso_height(data), data.qpos[2]
        (z_low, z_high), (a_low, a_high) = self.config.healthy_z_range, self.config.healthy_angle_range
        return ~((z > z_low) & (z < z_high) & (angle > a_low) & (angle < a_high))

    def observe(self, data, goal_value):
        return f32(
            jnp.concatenate(
                [
                    self.torso_height(data)[None],
                    data.qpos[2:],
                    jnp.clip(data.qvel, -self.config.velocity_clip, self.config.velocity_clip),
                    jnp.stack([goal_value, f32(self.config.threshold)]),
                ]
            )
        )
