"""How closely each MJX task with `solver=exact` follows CPU MuJoCo on gymnasium's model.

For each robot, from a start drawn as the task draws it and under one sequence of uniform
random actions:
- **first step:** the largest difference of each array gymnasium's observations read
  (qpos, qvel, cinert, cvel, qfrc_actuator, cfrc_ext) after one env step, over its largest
  magnitude;
- **rollout:** the largest qpos difference after each env step between MJX (float32) and CPU
  MuJoCo (float64, Newton), beside the *chaos baseline*: two CPU rollouts whose starts differ
  by a 1e-6 perturbation of qpos. Two correct simulators cannot agree better than that;
- **one step from the CPU's states:** MJX stepped once from each state of the CPU rollout,
  so that errors do not compound: the median and largest qpos difference per step;
- **PGS and Newton:** the humanoids' files ask for PGS, which MJX lacks; CPU MuJoCo with the
  file's PGS against CPU MuJoCo with Newton.

    python -m experiments.physics_agreement --steps 100 --out docs/tasks.md
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys

import jax
import jax.numpy as jnp
import numpy as np
from relara_jax.envs import reference as ref

from relara_jax import envs

ROBOT_TASK = {"ant": "ant_far", "walker2d": "walker_keep", "humanoid": "humanoid_stand", "humanoidstandup": "humanoid_keep"}
REPORT = (1, 2, 3, 5, 10, 20, 30, 50, 100, 200)


def first_over(gap: np.ndarray, level: float) -> str:
    above = np.nonzero(gap > level)[0]
    return str(int(above[0]) + 1) if len(above) else f"> {len(gap)}"


def measure(robot: str, steps: int, seed: int) -> dict:
    task = envs.make(ROBOT_TASK[robot], solver="exact")
    step_fn = ref.task_step_fn(task)
    qpos, qvel, actions = ref.start_and_actions(task, steps, seed)
    newton = ref.gymnasium_model(robot, solver="newton")
    mjx_out = ref.task_rollout(task, step_fn, qpos, qvel, actions)
    cpu = ref.cpu_rollout(newton, qpos, qvel, actions, task._n_frames)
    perturbed = qpos + 1e-6 * np.random.default_rng(seed + 1).standard_normal(qpos.shape)
    chaos = ref.cpu_rollout(newton, perturbed, qvel, actions, task._n_frames)
    pgs = ref.cpu_rollout(ref.gymnasium_model(robot), qpos, qvel, actions, task._n_frames)
    # One MJX step from each CPU state (the state before step k is the CPU's state after k - 1).
    starts_q = np.concatenate([qpos[None], cpu["qpos"][:-1]])
    starts_v = np.concatenate([qvel[None], cpu["qvel"][:-1]])
    one_step = []
    for k in range(steps):
        data = task.init_data(jnp.asarray(starts_q[k], jnp.float32), jnp.asarray(starts_v[k], jnp.float32))
        after, _ = step_fn(data, jnp.asarray(actions[k]))
        one_step.append(float(np.abs(np.asarray(after.qpos, np.float64) - cpu["qpos"][k]).max()))
    first = {f: float(np.abs(mjx_out[f][0] - cpu[f][0]).max() / max(1e-12, np.abs(cpu[f][0]).max()))
             for f in ref.FIELDS if np.abs(cpu[f][0]).max() > 0}
    return {
        "robot": robot, "task": ROBOT_TASK[robot], "steps": steps, "first_step_relative": first,
        "mjx": ref.divergence(mjx_out, cpu), "chaos": ref.divergence(chaos, cpu), "pgs": ref.divergence(pgs, cpu),
        "one_step": np.asarray(one_step),
    }


def section(rows: list[dict], command: str) -> str:
    reported = [s for s in REPORT if s <= rows[0]["steps"]]
    lines = [
        f"Produced by `{command}` on {datetime.date.today().isoformat()}, CPU ({platform.machine()}), "
        f"jax {jax.__version__}: `solver=exact` against CPU MuJoCo (float64, Newton) on gymnasium's model file, "
        "from the same start and actions.",
        "",
        "| robot (task) | first step: largest difference / largest value | steps until MJX differs by > 1e-4 (> 1e-2) | "
        "steps until the chaos baseline does | one MJX step from the CPU's state: median (largest) | PGS against Newton, largest |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        first = ", ".join(f"{f} {v:.0e}" for f, v in r["first_step_relative"].items())
        lines.append(
            f"| {r['robot']} (`{r['task']}`) | {first} | {first_over(r['mjx'], 1e-4)} ({first_over(r['mjx'], 1e-2)}) "
            f"| {first_over(r['chaos'], 1e-4)} ({first_over(r['chaos'], 1e-2)}) "
            f"| {np.median(r['one_step']):.0e} ({r['one_step'].max():.0e}) | {r['pgs'].max():.0e} |"
        )
    lines += ["", "Largest qpos difference after each env step (MJX / chaos baseline):", "",
              "| robot | " + " | ".join(f"step {s}" for s in reported) + " |", "|---|" + "---|" * len(reported)]
    for r in rows:
        cells = [f"{r['mjx'][s - 1]:.0e} / {r['chaos'][s - 1]:.0e}" for s in reported]
        lines.append(f"| {r['robot']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", default=",".join(ROBOT_TASK))
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="docs/tasks.md", help="markdown file whose 'agreement' section is written, or 'none'")
    args = parser.parse_args(argv)
    robots = args.robots.split(",")
    unknown = sorted(set(robots) - set(ROBOT_TASK))
    if unknown:
        raise SystemExit(f"unknown robot(s) {unknown}; valid: {', '.join(ROBOT_TASK)}")
    rows = []
    for robot in robots:
        rows.append(measure(robot, args.steps, args.seed))
        r = rows[-1]
        print(f"{robot}: first step {r['first_step_relative']}; MJX > 1e-4 after {first_over(r['mjx'], 1e-4)} steps, "
              f"chaos after {first_over(r['chaos'], 1e-4)}; one step median {np.median(r['one_step']):.1e}", flush=True)
    command = "python -m experiments.physics_agreement " + " ".join(argv if argv is not None else sys.argv[1:])
    body = section(rows, command.strip())
    print(body)
    if args.out != "none":
        from experiments.calibrate_tasks import write_section

        write_section(args.out, "agreement", body)
        print(f"wrote the 'agreement' section of {args.out}")


if __name__ == "__main__":
    main()
