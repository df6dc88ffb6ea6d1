"""Offscreen rendering on CPU: frames of an ant_far episode through MuJoCo's OSMesa backend.

MUJOCO_GL is read when mujoco is first imported, and this test session has imported it
already, so the frames are drawn in a subprocess with MUJOCO_GL unset: importing the
package must choose the backend itself (OSMesa without a GPU). The episode is the
evaluation's own (`evaluation.evaluate_actors` with `record=True`: qpos from the MJX rollout)
of a freshly initialised policy, cut to 6 steps, so only a short MJX rollout compiles."""

from __future__ import annotations

import ctypes.util
import os
import platform
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from relara_jax import render

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r"""
import sys
import jax
import numpy as np
jax.config.update("jax_compilation_cache_dir", sys.argv[3])
from relara_jax import evaluation, render
from relara_jax.config import TrainConfig

config = TrainConfig.from_dict(dict(env="ant_far", env_overrides={"episode_length": 6}, seed=[0, 1], beta=[0.2]))
s = evaluation.setup(config)
actors = jax.vmap(lambda k: s.policy.init(k)[0])(jax.random.split(jax.random.PRNGKey(0), 2))
stats, frames = evaluation.evaluate_actors(s, actors, episodes=1, record=True)
count = int(frames["live"][1].sum())
import os
assert os.environ["MUJOCO_GL"] == "osmesa", os.environ["MUJOCO_GL"]
images = render.render_qpos(s.task.mj_model, frames["qpos"][1][:count], width=160, height=120)
np.save(sys.argv[1], images)
render.write_video(sys.argv[2], images, fps=1.0 / s.task.dt)
"""


@pytest.mark.skipif(platform.system() != "Linux", reason="the CPU rendering backend (OSMesa) is set up on Linux")
def test_ant_far_frames_render_offscreen_with_no_gl_variable_set(tmp_path):
    if ctypes.util.find_library("OSMesa") is None:
        pytest.fail("libOSMesa is missing: `make install` installs it with apt-get (apt-get install libosmesa6)")
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("PYOPENGL_PLATFORM", None)
    env.pop("MUJOCO_GL", None)
    npy, gif = tmp_path / "frames.npy", tmp_path / "ant_far.gif"
    cache = os.path.join(REPO, ".jax_cache")
    result = subprocess.run([sys.executable, "-c", SCRIPT, str(npy), str(gif), cache], env=env, cwd=REPO,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    frames = np.load(npy)
    assert frames.shape == (7, 120, 160, 3) and frames.dtype == np.uint8  # the start state, then 6 steps
    assert not render.is_blank(frames)
    for frame in frames:  # every frame shows a scene: many colours, real contrast
        assert frame.std() > 10 and len(np.unique(frame.reshape(-1, 3), axis=0)) > 50
    assert all(np.abs(frames[i].astype(int) - frames[i + 1]).mean() > 1 for i in range(len(frames) - 1))  # it moves
    assert iio.imread(gif, index=None).shape == frames.shape


def test_blank_frames_are_detected():
    assert render.is_blank(np.zeros((3, 20, 20, 3), np.uint8))
    assert render.is_blank(np.full((3, 20, 20, 3), 200, np.uint8))
    noisy = np.random.default_rng(0).integers(0, 255, (3, 20, 20, 3), dtype=np.uint8)
    assert not render.is_blank(noisy)


def test_subsample_keeps_the_first_and_last_frame():
    np.testing.assert_array_equal(render.subsample(5, 10), np.arange(5))
    idx = render.subsample(999, 100)
    assert idx[0] == 0 and idx[-1] == 998 and len(idx) <= 101 and np.all(np.diff(idx) > 0)
