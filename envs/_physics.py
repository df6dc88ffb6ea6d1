"""Which model a MuJoCo task runs, and with which integrator and constraint solver.

Every MuJoCo task has two settings:
- `model`: `gymnasium` loads gymnasium 0.29's `*-v4` model files (vendored in
  `assets/gymnasium/`), on which the authors' tasks run. `brax` loads Brax's versions of
  the same robots, which differ in integrator, contacts and solver.
- `solver`: `exact` keeps the model file's own integrator and solver settings (MJX has no
  PGS, so a model that asks for PGS gets Newton, which converges to the same solution).
  `fast` is the cheapest setting per robot whose random-policy calibration still matches
  the authors' tasks (`FAST` below; docs/performance.md gives the measurements behind it).

The task config can override each part (`integrator`, `solver_iterations`,
`solver_ls_iterations`, `contacts`); None takes the value of the chosen setting.
"""

from __future__ import annotations

import dataclasses

import mujoco
from brax.io import mjcf
from etils import epath

MODELS = ("gymnasium", "brax")
SOLVERS = ("fast", "exact")
INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}
CONTACTS = ("model", "floor")

_GYMNASIUM_ASSETS = epath.Path(__file__).parent / "assets" / "gymnasium"
_BRAX_ASSETS = epath.resource_path("brax") / "envs" / "assets"


@dataclasses.dataclass(frozen=True)
class Physics:
    """Integrator and solver settings applied to a loaded model; None keeps the file's value.

    `contacts="floor"` keeps only the pairs of a robot geom and the floor (no self-collision);
    `"model"` keeps the file's collision filter.
    """

    integrator: str | None = None
    iterations: int | None = None
    ls_iterations: int | None = None
    disable_euler_damp: bool = False
    contacts: str = "model"


# Brax's own settings for its models (brax/envs/{ant,humanoid}.py set Newton, 1 iteration,
# 4 line-search steps and disable Euler damping; walker2d and humanoidstandup keep the file's).
_BRAX_FAST = {
    "ant": Physics(iterations=1, ls_iterations=4, disable_euler_damp=True),
    "walker2d": Physics(),
    "humanoid": Physics(iterations=1, ls_iterations=4, disable_euler_damp=True),
    "humanoidstandup": Physics(),
}

# The fast setting on gymnasium's models, chosen per robot from the solver grid of
# experiments/bench_physics.py and the calibration of experiments/calibrate_tasks.py.
FAST = {
    "ant": Physics(integrator="rk4", iterations=2, ls_iterations=4),
    "walker2d": Physics(integrator="rk4", iterations=1, ls_iterations=4),
    "humanoid": Physics(integrator="rk4", iterations=1, ls_iterations=4, contacts="floor"),
    "humanoidstandup": Physics(integrator="rk4", iterations=1, ls_iterations=4, contacts="floor"),
}


# The candidates for the fast setting: the grid it was chosen from (calibrated by
# experiments/calibrate_tasks.py, timed by experiments/bench_physics.py). Keys: integrator,
# Newton iterations / line-search steps, and "self" where the humanoids keep self-collision.
CANDIDATES = {
    f"{integrator}-{it}-{ls}{'-self' if contacts == 'model' else ''}": Physics(integrator, it, ls, contacts=contacts)
    for integrator, it, ls, contacts in [
        ("rk4", 1, 4, "model"), ("rk4", 1, 4, "floor"), ("rk4", 2, 4, "floor"), ("rk4", 4, 8, "floor"),
        ("implicitfast", 2, 4, "floor"), ("implicitfast", 4, 8, "floor"), ("euler", 1, 4, "floor"),
        ("euler", 4, 8, "floor"),
    ]
}


def overrides_of(physics: Physics) -> dict:
    """`physics` as task-config overrides."""
    return {"integrator": physics.integrator, "solver_iterations": physics.iterations,
            "solver_ls_iterations": physics.ls_iterations, "contacts": physics.contacts}


def check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(str, choices))}; got {value!r}")


def check_settings(model: str, solver: str, integrator=None, iterations=None, ls_iterations=None,
                   contacts=None) -> None:
    """Refuses a value that is not one of its choices, in one line that names them."""
    check_choice("model", model, MODELS)
    check_choice("solver", solver, SOLVERS)
    if integrator is not None:
        check_choice("integrator", integrator, tuple(INTEGRATORS))
    if contacts is not None:
        check_choice("contacts", contacts, CONTACTS)
    for name, value in (("iterations", iterations), ("ls_iterations", ls_iterations)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"solver_{name} must be a positive integer or None; got {value!r}")


def physics_for(robot: str, model: str, solver: str, **overrides) -> Physics:
    """The setting for `robot` under `model` and `solver`, with non-None `overrides` applied."""
    check_settings(model, solver, **overrides)
    if solver == "exact":
        base = Physics()
    else:
        base = (FAST if model == "gymnasium" else _BRAX_FAST)[robot]
    return dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})


def load_mj_model(robot: str, model: str, physics: Physics) -> mujoco.MjModel:
    """The robot's MjModel from the chosen model file, with `physics` applied."""
    if model == "gymnasium":
        mj = mujoco.MjModel.from_xml_path(str(_GYMNASIUM_ASSETS / f"{robot}.xml"))
    else:
        mj = mjcf.load_mjmodel(_BRAX_ASSETS / f"{robot}.xml")
    # MJX has no PGS; Newton converges to the same constrained solution.
    mj.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    if physics.integrator is not None:
        mj.opt.integrator = INTEGRATORS[physics.integrator]
    if physics.iterations is not None:
        mj.opt.iterations = physics.iterations
    if physics.ls_iterations is not None:
        mj.opt.ls_iterations = physics.ls_iterations
    if physics.disable_euler_damp:
        mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    if physics.contacts == "floor":
        floor = mj.geom_bodyid == 0
        collides = (mj.geom_contype | mj.geom_conaffinity) != 0
        # A pair collides when (contype_a & conaffinity_b) | (contype_b & conaffinity_a).
        mj.geom_contype[:] = (collides & ~floor).astype(mj.geom_contype.dtype)
        mj.geom_conaffinity[:] = (collides & floor).astype(mj.geom_conaffinity.dtype)
    return mj


def describe(mj: mujoco.MjModel) -> str:
    """One line naming the model's integrator and solver settings."""
    integrator = {v: k for k, v in INTEGRATORS.items()}.get(mj.opt.integrator, str(mj.opt.integrator))
    return f"{integrator}, Newton {mj.opt.iterations} iterations / {mj.opt.ls_iterations} line-search steps"
