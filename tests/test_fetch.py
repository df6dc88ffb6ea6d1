"""RobotReach and RobotPush against CPU MuJoCo on the model file's own collision model.

CPU MuJoCo (float64) steps Gymnasium-Robotics' model file as the authors' tasks do
(`fetch.cpu_step`); the MJX task steps its own collision model from the same state with the
same actions. The chaos baseline is two CPU rollouts whose starts differ by a 1e-6
perturbation of qpos. Rewards are checked on hand-built states around the 0.05 m threshold,
and the goal and block starts against their ranges.

MJX compiles the Fetch step slowly on CPU, so the default run compiles one reach step and
reuses it; the push rollout is slow. That step keeps XLA's optimisations, which the default run
otherwise turns off (tests/conftest.py): without them one step runs for 3.1 s on a 2-core CPU,
with them 0.02 s, for 9 s more of compiling.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from _env_fixtures import OPTIMIZED, aval_differences, avals
from relara_jax.envs import fetch

from relara_jax import envs

F32 = np.float32
TASK = {"reach": "robot_reach", "push": "robot_push"}


@functools.cache
def task_env(task: str, **overrides):
    return envs.make(TASK[task], **overrides)


@functools.cache
def file_model(task: str) -> mujoco.MjModel:
    return fetch.load_model(task, "file")


@functools.cache
def jitted(task: str, **overrides):
    env = task_env(task, **overrides)
    return jax.jit(env.reset), jax.jit(env.step, compiler_options=OPTIMIZED)


@functools.cache
def reset_batch(task: str, n: int = 512, **overrides):
    env = task_env(task, **overrides)
    return jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), n))


# -- the CPU reference ----------------------------------------------------------------------


def mat2euler(mat: np.ndarray) -> np.ndarray:
    """Gymnasium-Robotics' `rotations.mat2euler` (its non-degenerate branch)."""
    cy = np.hypot(mat[2, 2], mat[1, 2])
    return np.array([-np.arctan2(mat[1, 2], mat[2, 2]), -np.arctan2(-mat[0, 2], cy), -np.arctan2(mat[0, 1], mat[0, 0])])


def cpu_observation(task: str, m: mujoco.MjModel, d: mujoco.MjData, goal: np.ndarray) -> np.ndarray:
    """The authors' observation read from CPU MuJoCo as their environment reads it."""
    lay = fetch.Layout.of(m)
    dt = 20 * m.opt.timestep
    grip = d.site_xpos[lay.grip_site].copy()
    grip_velp = fetch.cpu_site_velocity(m, d, lay.grip_site)[0] * dt
    robot = [j for j in range(m.njnt) if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j).startswith("robot")]
    robot_q = np.array([d.qpos[m.jnt_qposadr[j]] for j in robot])
    robot_v = np.array([d.qvel[m.jnt_dofadr[j]] for j in robot])
    parts = [grip]
    if task == "push":
        pos = d.site_xpos[lay.object_site].copy()
        velp, velr = fetch.cpu_site_velocity(m, d, lay.object_site)
        parts += [pos, pos - grip, robot_q[-2:], mat2euler(d.site_xmat[lay.object_site].reshape(3, 3)),
                  velp * dt - grip_velp, velr * dt]
        achieved = pos
    else:
        parts += [robot_q[-2:]]
        achieved = grip
    parts += [grip_velp, robot_v[-2:] * dt, robot_q[6:-2], robot_v[6:-2], achieved, goal]
    return np.concatenate(parts)


def cpu_data(m: mujoco.MjModel, qpos, qvel) -> mujoco.MjData:
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
    mujoco.mj_forward(m, d)
    return d


def cpu_rollout(task: str, m: mujoco.MjModel, qpos, qvel, actions) -> np.ndarray:
    """Grip (and block) positions after each step of the authors' step on CPU MuJoCo."""
    d, lay, out = cpu_data(m, qpos, qvel), fetch.Layout.of(m), []
    for action in actions:
        fetch.cpu_step(m, d, action)
        out.append(np.concatenate([d.site_xpos[s] for s in (lay.grip_site, lay.object_site) if s is not None]))
    return np.stack(out)


def mjx_rollout(task: str, state, actions) -> np.ndarray:
    _, step = jitted(task)
    lay, out = task_env(task).layout, []
    for action in actions:
        state = step(state, jnp.asarray(action))
        out.append(np.concatenate([np.asarray(state.pipeline_state.site_xpos[s], np.float64)
                                   for s in (lay.grip_site, lay.object_site) if s is not None]))
    return np.stack(out)


# -- the model and the start ----------------------------------------------------------------


@pytest.mark.parametrize("task", ["reach", "push"])
def test_task_model_keeps_the_files_bodies_joints_and_meshes(task):
    ours, theirs = task_env(task).mj_model, file_model(task)
    assert (ours.nbody, ours.nq, ours.nv, ours.nmesh, ours.nmocap) == (
        theirs.nbody, theirs.nq, theirs.nv, theirs.nmesh, theirs.nmocap)
    assert ours.opt.timestep == theirs.opt.timestep == 0.002
    assert ours.opt.integrator == theirs.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    np.testing.assert_array_equal(ours.body_mass, theirs.body_mass)
    np.testing.assert_array_equal(ours.dof_damping, theirs.dof_damping)
    # Every mesh is still drawn; none collides (MJX has no mesh margin); boxes fitted to four of them do.
    meshes = ours.geom_type == mujoco.mjtGeom.mjGEOM_MESH
    assert meshes.sum() == (theirs.geom_type == mujoco.mjtGeom.mjGEOM_MESH).sum()
    assert not (ours.geom_contype[meshes] | ours.geom_conaffinity[meshes]).any()
    assert ours.ngeom == theirs.ngeom + 4
    # The weld holds the gripper at the mocap's pose (Gymnasium-Robotics' reset_mocap_welds).
    np.testing.assert_array_equal(ours.eq_data[0, :7], [0, 0, 0, 0, 0, 0, 1])


def colliding_bodies(m: mujoco.MjModel) -> set[tuple[str, str]]:
    from mujoco.mjx._src import collision_driver

    def body(g):
        return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) or "world"

    return {tuple(sorted((body(a), body(b)))) for a, b, _ in collision_driver.geom_pairs(m)}


def test_push_collides_arm_with_table_block_and_floor_and_nothing_else():
    pairs = colliding_bodies(task_env("push").mj_model)
    arm = [f"robot0:{n}" for n in fetch._TOUCHING_BODIES]
    expected = {tuple(sorted((a, other))) for a in arm for other in ("world", "table0", "object0")}
    expected |= {("object0", "table0"), ("object0", "world")}
    assert pairs == expected
    # The file lets the arm touch the robot's own body too (MJX cannot take it: mesh margins).
    assert ("robot0:shoulder_lift_link", "robot0:torso_lift_link") in colliding_bodies(file_model("push"))


@pytest.mark.parametrize("task", ["reach", "push"])
def test_start_is_gymnasium_robotics_setup_on_either_collision_model(task):
    ours = task_env(task).start
    theirs = fetch.settle(file_model(task), task)
    np.testing.assert_allclose(ours.grip_pos, theirs.grip_pos, atol=2e-3)
    np.testing.assert_allclose(ours.qpos, theirs.qpos, atol=2e-3)
    # The setup's mocap target: the grip site before the setup + (-0.498, 0.005, -0.431 + extra height).
    target = ours.mocap_pos[0]
    if task == "reach":  # in the air: the weld brings the gripper there, the grip site 0.02 m below it
        np.testing.assert_allclose(ours.grip_pos, target - (0.0, 0.0, 0.02), atol=2e-3)
    else:  # the fingers rest on the table (top at 0.4 m) above the target, and the block on it
        assert target[2] < 0.4 < ours.grip_pos[2] < 0.42
        assert ours.object_height == pytest.approx(0.425, abs=1e-3)
        assert theirs.object_height == pytest.approx(0.425, abs=1e-3)


# -- rewards on hand-built states ------------------------------------------------------------


@functools.cache
def reward_at():
    """(qpos, goal) -> (grip position, distance, reward) of reach on hand-built data, jitted."""
    env = task_env("reach")
    qvel = jnp.zeros((env.sys.nv,), jnp.float32)

    def reward(qpos, goal):
        data = env.init_data(qpos, qvel, goal)
        distance = env.goal_distance(data)
        return data.site_xpos[env.layout.grip_site], distance, env.success(distance).astype(jnp.float32)

    return jax.jit(jax.vmap(reward))


# With an empty compilation cache this program compiles for about 10 minutes on 2 CPU cores
# (580 s in a `make test` of a fresh clone), against 7 s for the same kinematics returning the
# grip position alone; the cause is not found yet.
@pytest.mark.slow
def test_reward_is_one_within_the_threshold_and_zero_outside():
    env = task_env("reach")
    fn = reward_at()
    q0 = np.asarray(env.start.qpos, np.float32)
    site = np.asarray(fn(q0[None], np.zeros((1, 3), np.float32))[0][0])
    np.testing.assert_allclose(site, env.start.grip_pos, atol=1e-5)  # the kinematics of the start
    # Goals at ±(0.05 ± 1e-4), 0 and 0.2 m from the grip along each axis.
    offsets, expected = [], []
    for axis in range(3):
        for sign in (-1, 1):
            for r, hit in ((0.0499, 1), (0.0501, 0), (0.0, 1), (0.2, 0)):
                offsets.append(np.eye(3)[axis] * sign * r)
                expected.append(hit)
    offsets.append(np.full(3, 0.04))  # a diagonal offset counts by its length (0.069), not per axis
    expected.append(0)
    goals = (site + np.array(offsets)).astype(np.float32)
    _, distance, reward = fn(np.tile(q0, (len(goals), 1)), goals)
    np.testing.assert_allclose(distance, np.linalg.norm(offsets, axis=1), atol=2e-6)
    np.testing.assert_array_equal(reward, expected)
    # The hand-built grip moves with qpos: the shoulder turned, the same goal is missed.
    turned = q0.copy()
    turned[env.layout.arm_qpos[0]] += 0.3
    _, distance, reward = fn(turned[None], goals[2:3])
    assert float(distance[0]) > 0.05 and float(reward[0]) == 0.0


def test_success_is_inclusive_at_the_float32_threshold():
    env = task_env("reach")
    t = F32(0.05)
    d = np.array([np.nextafter(t, F32(0)), t, np.nextafter(t, F32(1)), 0.0, 1.0], np.float32)
    np.testing.assert_array_equal(jax.vmap(env.success)(jnp.asarray(d)), [1, 1, 0, 1, 0])


# -- goals and block starts --------------------------------------------------------------------


def test_reach_goal_is_uniform_within_the_target_range_around_the_start_grip():
    states = reset_batch("reach")
    env = task_env("reach")
    goal = np.asarray(states.pipeline_state.userdata)
    offset = goal - env.start.grip_pos
    assert np.all(np.abs(offset) <= 0.15 + 1e-6)
    assert np.all(offset.min(axis=0) < -0.14) and np.all(offset.max(axis=0) > 0.14)  # the whole range is used
    assert np.all(np.abs(offset.mean(axis=0)) < 0.02)
    np.testing.assert_array_equal(np.asarray(states.obs)[:, -3:], goal)  # the desired goal is observed
    assert len(np.unique(goal[:, 0])) == len(goal)


def test_push_goal_and_block_start_are_the_authors_fixed_ones():
    states = reset_batch("push", 4)
    env = task_env("push")
    goal = np.asarray(states.pipeline_state.userdata)
    expected = [env.start.grip_pos[0] + 0.1, env.start.grip_pos[1], env.start.object_height]
    np.testing.assert_allclose(goal, np.tile(expected, (4, 1)), atol=1e-6)
    block = np.asarray(states.pipeline_state.qpos)[:, env.layout.object_qpos:env.layout.object_qpos + 3]
    np.testing.assert_allclose(block[:, :2], np.tile([1.2955407, 0.74902433], (4, 1)), atol=1e-6)
    # The goal follows the settled start grip, which MuJoCo's version moves: the block starts
    # 0.153 m from the goal under the authors' MuJoCo 2.3.7 and 0.168 m under this one, outside
    # the 0.05 m goal radius either way.
    assert 0.15 < np.linalg.norm(goal[0, :2] - block[0, :2]) < 0.17


@pytest.mark.slow
def test_push_random_goal_and_block_start_follow_gymnasium_robotics():
    env = task_env("push", object_start=None, goal_offset=None)
    states = reset_batch("push", 512, object_start=None, goal_offset=None)
    grip = env.start.grip_pos
    goal = np.asarray(states.pipeline_state.userdata)
    assert np.all(np.abs(goal[:, :2] - grip[:2]) <= 0.15 + 1e-6)
    np.testing.assert_allclose(goal[:, 2], env.start.object_height, atol=1e-6)
    block = np.asarray(states.pipeline_state.qpos)[:, env.layout.object_qpos:env.layout.object_qpos + 2]
    away = np.linalg.norm(block - grip[:2], axis=1)
    assert np.all(np.abs(block - grip[:2]) <= 0.15 + 1e-6) and np.all(away >= 0.1)
    assert away.min() < 0.11  # the rejection keeps draws right at the bound


# -- observation, avals and physics ------------------------------------------------------------


@pytest.mark.parametrize("task", ["reach", "push"])
def test_start_observation_is_the_authors_observation(task):
    env = task_env(task)
    state = reset_batch(task, 4)
    qpos, qvel = np.asarray(state.pipeline_state.qpos[0]), np.asarray(state.pipeline_state.qvel[0])
    goal = np.asarray(state.pipeline_state.userdata[0])
    expected = cpu_observation(task, env.mj_model, cpu_data(env.mj_model, qpos, qvel), goal)
    assert env.observation_size == {"reach": 30, "push": 45}[task] == len(expected)
    np.testing.assert_allclose(state.obs[0], expected, atol=2e-6)
    assert np.abs(qvel).max() > 1e-3  # the settled start still moves, so the velocities are checked


@pytest.fixture(scope="module")
def reach_start():
    reset, step = jitted("reach")
    return reset(jax.random.PRNGKey(0))


def test_reset_and_step_have_identical_strong_avals(reach_start):
    _, step = jitted("reach")
    stepped = step(reach_start, jnp.zeros(4, jnp.float32))
    assert not aval_differences(reach_start, stepped)
    assert not [leaf for leaf in avals(reach_start)[1] if leaf[2]], "weak-typed leaves"
    assert stepped.obs.dtype == stepped.reward.dtype == stepped.done.dtype == jnp.float32
    assert float(stepped.done) == 0.0


# Over these steps MJX follows CPU MuJoCo on the file's model within these bounds (m, grip and
# block positions): docs/tasks.md gives the figures.
AGREE_STEPS, AGREE_TOL = 10, {"reach": 5e-3, "push": 5e-3}


def agreement(task: str, state, steps: int, seed: int = 0):
    """(MJX, CPU on the file's model, CPU from a start perturbed by 1e-6) position rollouts."""
    qpos, qvel = np.asarray(state.pipeline_state.qpos, np.float64), np.asarray(state.pipeline_state.qvel, np.float64)
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, 4)).astype(np.float32)
    cpu = cpu_rollout(task, file_model(task), qpos, qvel, actions)
    chaos = cpu_rollout(task, file_model(task), qpos + 1e-6 * np.random.default_rng(seed + 1).standard_normal(qpos.shape),
                        qvel, actions)
    return mjx_rollout(task, state, actions), cpu, chaos


def test_reach_follows_cpu_mujoco(reach_start):
    ours, cpu, chaos = agreement("reach", reach_start, AGREE_STEPS)
    gap = np.abs(ours - cpu).max(axis=1)
    assert gap.max() < AGREE_TOL["reach"]
    assert np.abs(chaos - cpu).max() < 1e-5  # without contacts the arm is not chaotic
    # The gripper really moved: the agreement is not that of a resting arm.
    assert np.abs(cpu[-1] - cpu[0]).max() > 0.05


@pytest.mark.slow
def test_push_follows_cpu_mujoco():
    reset, _ = jitted("push")
    ours, cpu, chaos = agreement("push", reset(jax.random.PRNGKey(0)), AGREE_STEPS)
    assert np.abs(ours - cpu).max() < AGREE_TOL["push"]


# -- configuration -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "override, words",
    [({"solver": "slow"}, ["solver", "fast", "exact"]), ({"collisions": "none"}, ["collisions", "task", "file"]),
     ({"collisions": "file"}, ["collisions", "MJX", "task"]), ({"solver_iterations": 0}, ["solver_iterations"])],
)
def test_bad_settings_name_the_choices(override, words):
    with pytest.raises(ValueError) as err:
        envs.make("robot_reach", **override)
    assert "\n" not in str(err.value)
    for word in words:
        assert word in str(err.value)


def test_solver_settings():
    assert (task_env("reach").mj_model.opt.iterations, task_env("reach").mj_model.opt.ls_iterations) == fetch.FAST_ITERATIONS
    exact = fetch.load_model("reach")
    assert (exact.opt.iterations, exact.opt.ls_iterations) == (100, 50)
    assert envs.make("robot_reach", solver="exact").mj_model.opt.iterations == 100
    assert envs.make("robot_reach", solver_iterations=7).mj_model.opt.iterations == 7
    assert task_env("reach").dt == pytest.approx(0.04)
    assert task_env("reach").config.episode_length == 200
