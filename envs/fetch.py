"""RobotReach and RobotPush: Gymnasium-Robotics' Fetch arm, stepped with MJX.

The authors' tasks (`MyFetchRobot/Reach-Jnt-Sparse-v0`, `MyFetchRobot/Push-Jnt-Sparse-v0`)
run Gymnasium-Robotics' `fetch/reach.xml` and `fetch/push.xml` (vendored in `assets/fetch/`):
- **Action.** 4 numbers in [-1, 1]. The first three move the gripper: before each step the
  mocap body is put at the gripper's pose plus 0.05 m × (a0, a1, a2), with the fixed target
  orientation (gripper quaternion + (1, 0, 1, 0)), and the weld pulls the gripper after it.
  The fourth (the gripper command) does nothing: both tasks block the gripper, whose finger
  joints are set back to 0 after every step.
- **Step.** 20 substeps of 0.002 s (0.04 s per step); episodes are cut at 200 steps and
  never terminate.
- **Observation.** Gymnasium-Robotics' Fetch observation, the seven arm joints' positions
  and velocities (`use_joint_obs=True`), then the achieved and the desired goal (see
  `FetchTask.observe`; 30 numbers for reach, 45 for push).
- **Reward.** 1 when the gripper (reach) or the block (push) is within 0.05 m of the goal
  after the step, else 0: the authors' -(d > 0.05), plus 1.
- **Start.** Gymnasium-Robotics' `_env_setup`: the base slides to its start, the mocap
  moves the gripper above the table and 10 steps settle the arm (computed once, on CPU
  MuJoCo). Reach samples the goal at the start gripper position + U(±0.15 m) per axis. The
  authors' push is deterministic: the block starts at (1.2955, 0.7490) on the table and the
  goal is 0.1 m further along x from the start gripper position, at the block's height.
  `object_start=None` and `goal_offset=None` give Gymnasium-Robotics' random block start and
  goal instead.

MJX refuses the model file as it is: its arm meshes collide with a 1 mm margin, which MJX
has no mesh collisions for, and their convex hulls (hundreds of faces) make MJX's
convex-convex collisions slow to compile and to run. The task model keeps every mesh for
drawing and lets only what the tasks touch collide: the forearm, wrist, gripper and finger
links (the meshes replaced by boxes fitted to their bounding boxes) against the table, the
floor and the block, and the block against the table and the floor. The arm no longer
collides with the robot's own body, and the base no longer rests on the floor (its slide
joints carry 1e11 damping, so it stays put either way). tests/test_fetch.py and
docs/tasks.md measure what this changes against CPU MuJoCo on the file's own model.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import State
from etils import epath
from mujoco import mjx

from ._base import MjxEnv, f32
from ._physics import check_choice

FETCH_ASSETS = epath.Path(__file__).parent / "assets" / "fetch"
TASKS = ("reach", "push")
SOLVERS = ("fast", "exact")
COLLISIONS = ("task", "file")  # "task": the MJX collision model above; "file": the model file's own
# Newton iterations / line-search steps of solver="fast" (the file's own: 100 / 50).
FAST_ITERATIONS = (4, 8)

# Gymnasium-Robotics' start (`initial_qpos` of FetchReach / FetchPush and `_env_setup`).
_BASE_START = {"reach": {"robot0:slide0": 0.4049, "robot0:slide1": 0.48, "robot0:slide2": 0.0},
               "push": {"robot0:slide0": 0.405, "robot0:slide1": 0.48, "robot0:slide2": 0.0}}
_OBJECT_SETUP = (1.25, 0.53, 0.4, 1.0, 0.0, 0.0, 0.0)  # where push's block is put before settling
_GRIPPER_EXTRA_HEIGHT = {"reach": 0.2, "push": 0.0}
_GRIPPER_OFFSET = (-0.498, 0.005, -0.431)  # the mocap target at setup, from the grip site
_SETUP_STEPS = 10
_TARGET_QUAT_DELTA = (1.0, 0.0, 1.0, 0.0)  # added to the gripper quaternion each step
_FINGERS = ("robot0:r_gripper_finger_joint", "robot0:l_gripper_finger_joint")
_ARM_JOINTS = ("robot0:shoulder_pan_joint", "robot0:shoulder_lift_joint", "robot0:upperarm_roll_joint",
               "robot0:elbow_flex_joint", "robot0:forearm_roll_joint", "robot0:wrist_flex_joint",
               "robot0:wrist_roll_joint")
# The links that touch the table or the block under random actions (measured on CPU MuJoCo).
_TOUCHING_MESHES = ("forearm_roll_link", "wrist_flex_link", "wrist_roll_link", "gripper_link")
_TOUCHING_BODIES = (*_TOUCHING_MESHES, "r_gripper_finger_link", "l_gripper_finger_link")
# Collision bits of the task model: a pair collides when contype & conaffinity match either way.
_SCENE, _BLOCK, _ARM = 1, 2, 4


@dataclasses.dataclass(frozen=True)
class FetchConfig:
    solver: str = "fast"  # "fast": Newton with FAST_ITERATIONS; "exact": the file's Newton (100 / 50)
    solver_iterations: int | None = None  # Newton iterations; None: the solver setting's
    solver_ls_iterations: int | None = None  # line-search steps; None: the solver setting's
    collisions: str = "task"  # "task": the MJX collision model; "file": the file's own (CPU MuJoCo only)
    distance_threshold: float = 0.05  # reward 1 when the achieved goal is this close (m), inclusive
    action_scale: float = 0.05  # gripper displacement (m) per unit of action
    target_range: float = 0.15  # a random goal is the start gripper position + U(±range) per axis
    episode_length: int = 200
    n_substeps: int = 20  # 20 × 0.002 s = 0.04 s per step

    def __post_init__(self):
        check_choice("solver", self.solver, SOLVERS)
        check_choice("collisions", self.collisions, COLLISIONS)
        for name in ("solver_iterations", "solver_ls_iterations"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{name} must be a positive integer or None; got {value!r}")


@dataclasses.dataclass(frozen=True)
class FetchReachConfig(FetchConfig):
    pass


@dataclasses.dataclass(frozen=True)
class FetchPushConfig(FetchConfig):
    object_start: tuple[float, float] | None = (1.2955407, 0.74902433)  # block (x, y); None: random
    goal_offset: tuple[float, float] | None = (0.1, 0.0)  # goal - start gripper (x, y); None: random
    object_range: float = 0.15  # a random block start is the start gripper (x, y) + U(±range) ...
    object_min_distance: float = 0.1  # ... redrawn until it is this far from the gripper


# -- the model ----------------------------------------------------------------------------------


def load_model(task: str, collisions: str = "task") -> mujoco.MjModel:
    """The task's MjModel: the model file with Gymnasium-Robotics' weld reset (the gripper's
    pose relative to the mocap is the identity) and 3 numbers of `userdata` that hold the goal;
    `collisions="task"` applies the collision model of the module docstring."""
    check_choice("task", task, TASKS)
    check_choice("collisions", collisions, COLLISIONS)
    spec = mujoco.MjSpec.from_file(str(FETCH_ASSETS / f"{task}.xml"))
    spec.nuserdata = 3
    if collisions == "task":
        spec.compiler.fitaabb = True
        for name in _TOUCHING_MESHES:
            body = spec.body(f"robot0:{name}")
            box = body.add_geom()
            box.type = mujoco.mjtGeom.mjGEOM_BOX
            box.meshname = body.geoms[0].meshname  # fitted to the mesh's bounding box
            box.name = f"robot0:{name}_box"
            box.group = 3
            box.rgba = (0.0, 0.0, 0.0, 0.0)
    mj = spec.compile()
    # Gymnasium-Robotics' reset_mocap_welds: anchor and relative position 0, quaternion (1, ...).
    for i in range(mj.neq):
        if mj.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
            mj.eq_data[i, :7] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    if collisions == "task":
        table, block = (mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("table0", "object0"))
        arm = {mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, f"robot0:{n}") for n in _TOUCHING_BODIES}
        for g in range(mj.ngeom):
            b = int(mj.geom_bodyid[g])
            if b in (0, table):  # the floor (a world geom) and the table
                bits = (_SCENE, _BLOCK | _ARM)
            elif b == block:
                bits = (_BLOCK, _SCENE | _ARM)
            elif b in arm and mj.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
                bits = (_ARM, _SCENE | _BLOCK)
            else:
                bits = (0, 0)
            mj.geom_contype[g], mj.geom_conaffinity[g] = bits
    return mj


def _id(mj, kind, name: str) -> int:
    i = mujoco.mj_name2id(mj, kind, name)
    if i < 0:
        raise KeyError(name)
    return i


@dataclasses.dataclass(frozen=True)
class Layout:
    """Indices into the model that the task reads and writes."""

    gripper_body: int
    grip_site: int
    object_site: int | None
    finger_qpos: tuple[int, ...]
    finger_dof: tuple[int, ...]
    arm_qpos: tuple[int, ...]
    arm_dof: tuple[int, ...]
    object_qpos: int | None

    @classmethod
    def of(cls, mj: mujoco.MjModel) -> Layout:
        jnt = mujoco.mjtObj.mjOBJ_JOINT
        has_object = mujoco.mj_name2id(mj, jnt, "object0:joint") >= 0
        fingers = [_id(mj, jnt, n) for n in _FINGERS]
        arm = [_id(mj, jnt, n) for n in _ARM_JOINTS]
        return cls(
            gripper_body=_id(mj, mujoco.mjtObj.mjOBJ_BODY, "robot0:gripper_link"),
            grip_site=_id(mj, mujoco.mjtObj.mjOBJ_SITE, "robot0:grip"),
            object_site=_id(mj, mujoco.mjtObj.mjOBJ_SITE, "object0") if has_object else None,
            finger_qpos=tuple(int(mj.jnt_qposadr[j]) for j in fingers),
            finger_dof=tuple(int(mj.jnt_dofadr[j]) for j in fingers),
            arm_qpos=tuple(int(mj.jnt_qposadr[j]) for j in arm),
            arm_dof=tuple(int(mj.jnt_dofadr[j]) for j in arm),
            object_qpos=int(mj.jnt_qposadr[_id(mj, jnt, "object0:joint")]) if has_object else None,
        )


# -- CPU MuJoCo: the start, and the authors' step -------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Start:
    """The settled start of Gymnasium-Robotics' `_env_setup` (float64)."""

    qpos: np.ndarray
    qvel: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    grip_pos: np.ndarray  # `initial_gripper_xpos`: the grip site after settling
    object_height: float | None  # `height_offset`: the block's settled height (push)


def settle(mj: mujoco.MjModel, task: str) -> Start:
    """Gymnasium-Robotics' `_env_setup` on CPU MuJoCo: the base joints at their start (and
    push's block above the table), the mocap at the grip site + (-0.498, 0.005, -0.431 +
    extra height) with the target orientation, then 10 steps of 20 substeps."""
    d = mujoco.MjData(mj)
    jnt = mujoco.mjtObj.mjOBJ_JOINT
    for name, value in _BASE_START[task].items():
        d.qpos[mj.jnt_qposadr[_id(mj, jnt, name)]] = value
    layout = Layout.of(mj)
    if layout.object_qpos is not None:
        d.qpos[layout.object_qpos:layout.object_qpos + 7] = _OBJECT_SETUP
    mujoco.mj_forward(mj, d)
    offset = np.array(_GRIPPER_OFFSET) + (0.0, 0.0, _GRIPPER_EXTRA_HEIGHT[task])
    d.mocap_pos[0] = offset + d.site_xpos[layout.grip_site]
    d.mocap_quat[0] = _TARGET_QUAT_DELTA
    for _ in range(_SETUP_STEPS):
        mujoco.mj_step(mj, d, nstep=20)
    height = None if layout.object_site is None else float(d.site_xpos[layout.object_site][2])
    return Start(d.qpos.copy(), d.qvel.copy(), d.mocap_pos.copy(), d.mocap_quat.copy(),
                 d.site_xpos[layout.grip_site].copy(), height)


def cpu_step(mj: mujoco.MjModel, d: mujoco.MjData, action, n_substeps: int = 20, action_scale: float = 0.05) -> None:
    """One step of the authors' task on CPU MuJoCo, in place: the mocap at the gripper's pose
    plus the displacement, the substeps, the fingers set back to 0, then `mj_forward`."""
    layout = Layout.of(mj)
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    d.mocap_pos[0] = d.xpos[layout.gripper_body] + action_scale * a[:3]
    d.mocap_quat[0] = d.xquat[layout.gripper_body] + _TARGET_QUAT_DELTA
    mujoco.mj_step(mj, d, nstep=n_substeps)
    d.qpos[list(layout.finger_qpos)] = 0.0
    mujoco.mj_forward(mj, d)


def cpu_site_velocity(mj: mujoco.MjModel, d: mujoco.MjData, site: int) -> tuple[np.ndarray, np.ndarray]:
    """(linear, angular) world velocity of a site, as Gymnasium-Robotics reads it (Jacobian · qvel)."""
    jacp, jacr = np.zeros((3, mj.nv)), np.zeros((3, mj.nv))
    mujoco.mj_jacSite(mj, d, jacp, jacr, site)
    return jacp @ d.qvel, jacr @ d.qvel


# -- the tasks ------------------------------------------------------------------------------------


def _mat2euler(mat: jax.Array) -> jax.Array:
    """Gymnasium-Robotics' `rotations.mat2euler` of one rotation matrix."""
    cy = jnp.sqrt(mat[2, 2] ** 2 + mat[1, 2] ** 2)
    regular = cy > 4 * np.finfo(np.float64).eps
    z = jnp.where(regular, -jnp.arctan2(mat[0, 1], mat[0, 0]), -jnp.arctan2(-mat[1, 0], mat[1, 1]))
    y = -jnp.arctan2(-mat[0, 2], cy)
    x = jnp.where(regular, -jnp.arctan2(mat[1, 2], mat[2, 2]), 0.0)
    return jnp.stack([x, y, z])


class FetchTask(MjxEnv):
    """One Fetch task; `pipeline_state` is an `mjx.Data` whose `userdata` holds the goal and
    whose body frames and velocities are those of its qpos and qvel (what `mj_forward`
    leaves after the authors' step), so the next step reads the gripper's pose from it."""

    task: str

    def __init__(self, config: FetchConfig):
        if config.collisions != "task":
            raise ValueError("collisions='file' is the model file's own collision model, which MJX cannot step "
                             "(meshes with a margin); valid choice for an MJX task: task")
        self.config = config
        self.mj_model = load_model(self.task, config.collisions)
        iterations, ls_iterations = FAST_ITERATIONS if config.solver == "fast" else (None, None)
        iterations = config.solver_iterations or iterations
        ls_iterations = config.solver_ls_iterations or ls_iterations
        if iterations is not None:
            self.mj_model.opt.iterations = iterations
        if ls_iterations is not None:
            self.mj_model.opt.ls_iterations = ls_iterations
        self.sys = mjx.put_model(self.mj_model)
        self._n_frames = config.n_substeps
        self.layout = Layout.of(self.mj_model)
        self.start = settle(self.mj_model, self.task)
        self._template = mjx.make_data(self.sys)
        self._start_data = self._template.replace(
            qpos=f32(self.start.qpos), qvel=f32(self.start.qvel),
            mocap_pos=f32(self.start.mocap_pos), mocap_quat=f32(self.start.mocap_quat))

    # -- Brax Env API (the rest is MjxEnv's) ---------------------------------------------
    @property
    def action_size(self) -> int:
        return 4

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.full((4,), -1.0, np.float32), np.full((4,), 1.0, np.float32)

    # -- physics --------------------------------------------------------------------------
    def forward_kinematics(self, data: mjx.Data) -> mjx.Data:
        """Body frames, site frames and velocities of `data`'s qpos and qvel (the part of
        `mj_forward` that the observation and the next step read)."""
        data = mjx.kinematics(self.sys, data)
        data = mjx.com_pos(self.sys, data)
        return mjx.com_vel(self.sys, data)

    def init_data(self, qpos: jax.Array, qvel: jax.Array, goal: jax.Array) -> mjx.Data:
        data = self._start_data.replace(qpos=f32(qpos), qvel=f32(qvel), userdata=f32(goal))
        return self.forward_kinematics(data)

    def physics_step(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        a = jnp.clip(action, -1.0, 1.0)
        gripper = self.layout.gripper_body
        mocap_pos = data.xpos[gripper] + self.config.action_scale * a[:3]
        mocap_quat = data.xquat[gripper] + jnp.asarray(_TARGET_QUAT_DELTA, jnp.float32)
        data = data.replace(mocap_pos=f32(mocap_pos[None]), mocap_quat=f32(mocap_quat[None]))
        data = self.substeps(data)
        data = data.replace(qpos=data.qpos.at[jnp.asarray(self.layout.finger_qpos)].set(0.0))
        return self.forward_kinematics(data)

    def site_velocity(self, data: mjx.Data, site: int) -> tuple[jax.Array, jax.Array]:
        """(linear, angular) world velocity of a site, from its body's com-based velocity."""
        body = int(self.mj_model.site_bodyid[site])
        root = int(self.mj_model.body_rootid[body])
        angular, linear = data.cvel[body, :3], data.cvel[body, 3:]
        offset = data.site_xpos[site] - data.subtree_com[root]
        return linear + jnp.cross(angular, offset), angular

    # -- the task ---------------------------------------------------------------------------
    def achieved_goal(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def sample_goal(self, key: jax.Array) -> jax.Array:
        raise NotImplementedError

    def start_qpos(self, key: jax.Array) -> jax.Array:
        return f32(self.start.qpos)

    def goal_distance(self, data: mjx.Data) -> jax.Array:
        return jnp.linalg.norm(self.achieved_goal(data) - data.userdata)

    def success(self, distance: jax.Array) -> jax.Array:
        return distance <= jnp.float32(self.config.distance_threshold)

    def observe(self, data: mjx.Data) -> jax.Array:
        """Gymnasium-Robotics' Fetch observation (grip position; for push the block's position,
        its position relative to the grip, the finger positions, the block's Euler angles,
        its linear velocity relative to the grip's and its angular velocity; the grip's
        velocity and the finger velocities, velocities times dt), then the arm's joint
        positions and velocities, the achieved goal and the desired goal."""
        dt, lay = self.dt, self.layout
        grip_pos = data.site_xpos[lay.grip_site]
        grip_velp = self.site_velocity(data, lay.grip_site)[0] * dt
        fingers_q = data.qpos[jnp.asarray(lay.finger_qpos)]
        fingers_v = data.qvel[jnp.asarray(lay.finger_dof)] * dt
        parts = [grip_pos]
        if lay.object_site is not None:
            object_pos = data.site_xpos[lay.object_site]
            velp, velr = self.site_velocity(data, lay.object_site)
            parts += [object_pos, object_pos - grip_pos, fingers_q, _mat2euler(data.site_xmat[lay.object_site]),
                      velp * dt - grip_velp, velr * dt]
        else:
            parts += [fingers_q]
        parts += [grip_velp, fingers_v, data.qpos[jnp.asarray(lay.arm_qpos)], data.qvel[jnp.asarray(lay.arm_dof)],
                  self.achieved_goal(data), data.userdata]
        return f32(jnp.concatenate(parts))

    def reset(self, rng: jax.Array) -> State:
        key_start, key_goal = jax.random.split(rng)
        data = self.init_data(self.start_qpos(key_start), f32(self.start.qvel), self.sample_goal(key_goal))
        return State(
            pipeline_state=data,
            obs=self.observe(data),
            reward=f32(0.0),
            done=f32(0.0),
            metrics={"goal_value": f32(self.goal_distance(data))},
            info={"success": f32(0.0)},
        )

    def step(self, state: State, action: jax.Array) -> State:
        data = self.physics_step(state.pipeline_state, action)
        distance = self.goal_distance(data)
        success = self.success(distance)
        return state.replace(
            pipeline_state=data,
            obs=self.observe(data),
            reward=f32(success),
            done=f32(0.0),
            metrics={**state.metrics, "goal_value": f32(distance)},
            info={**state.info, "success": f32(success)},
        )


class FetchReach(FetchTask):
    """RobotReach: the grip site to a goal in the air; the goal is the start grip position +
    U(±target_range) per axis."""

    task = "reach"

    def __init__(self, config: FetchReachConfig = FetchReachConfig()):
        super().__init__(config)

    def achieved_goal(self, data):
        return data.site_xpos[self.layout.grip_site]

    def sample_goal(self, key):
        r = self.config.target_range
        return f32(self.start.grip_pos + jax.random.uniform(key, (3,), minval=-r, maxval=r))


class FetchPush(FetchTask):
    """RobotPush: the block to a goal on the table, pushed with the closed gripper."""

    task = "push"

    def __init__(self, config: FetchPushConfig = FetchPushConfig()):
        super().__init__(config)

    def achieved_goal(self, data):
        return data.site_xpos[self.layout.object_site]

    def sample_goal(self, key):
        c = self.config
        if c.goal_offset is None:
            xy = self.start.grip_pos[:2] + jax.random.uniform(key, (2,), minval=-c.target_range, maxval=c.target_range)
        else:
            xy = jnp.asarray(self.start.grip_pos[:2] + np.asarray(c.goal_offset))
        return f32(jnp.concatenate([xy, jnp.full((1,), self.start.object_height)]))

    def start_qpos(self, key):
        c = self.config
        grip_xy = jnp.asarray(self.start.grip_pos[:2], jnp.float32)
        if c.object_start is None:
            # Gymnasium-Robotics' rejection sampling: redrawn until far enough from the gripper.
            def draw(carry):
                k, _ = carry
                k, sub = jax.random.split(k)
                return k, grip_xy + jax.random.uniform(sub, (2,), minval=-c.object_range, maxval=c.object_range)

            def too_close(carry):
                return jnp.linalg.norm(carry[1] - grip_xy) < c.object_min_distance

            xy = jax.lax.while_loop(too_close, draw, (key, grip_xy))[1]
        else:
            xy = jnp.asarray(c.object_start, jnp.float32)
        i = self.layout.object_qpos
        return f32(jnp.asarray(self.start.qpos, jnp.float32).at[i:i + 2].set(xy))
