"""Random-policy calibration of the task suite, side by side with the authors' tasks.

For each task and physics setting (`--settings`, rows of SETTINGS), a vmapped batch of
`--episodes` environments in the training wrappers takes uniform random actions within the
task's action bounds until every environment has finished its first episode. Only each
environment's *first* episode is counted, so short episodes are not over-represented. Each row
gives the mean return, the mean episode length and the fraction of episodes with any reward
(any step with reward 1, or the goal reached for mountain car), beside the same figures of the
authors' tasks on gymnasium 0.29 (experiments/authors_tasks.py writes them to
experiments/results/authors_reference.json), and names the figures outside the calibration
goal: within 15% of the authors' figure, or within 0.03 where that figure is below 0.2.

    python -m experiments.calibrate_tasks                          # all tasks, writes docs/tasks.md
    python -m experiments.calibrate_tasks --tasks ant_far --settings default,rk4-2-4 --out none
    python -m experiments.calibrate_tasks --tasks ant_stand --sweep ant_stand:0.7,0.8,0.9
    python -m experiments.calibrate_tasks --tasks ant_stand --rest ant_stand  # zero-action torso heights

`--sweep` re-scores the same rollout at other thresholds: the threshold of a height, speed or
distance task enters neither the dynamics nor the termination, and the random actions do not
depend on the observation, so this is what a run with `--override task:threshold=value` gives.
Rollouts compile ahead in `--compile-workers` threads.

The figures go into docs/tasks.md between `<!-- SECTION:begin -->` and `<!-- SECTION:end -->`
markers (`--section`, default `calibration`); the rest of the file is left as it is.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import datetime
import functools
import itertools
import json
import os
import platform
import re
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from relara_jax.envs._physics import CANDIDATES, overrides_of

from experiments._bench_util import CompileAhead, card_name
from relara_jax import envs

REFERENCE = os.path.join(os.path.dirname(__file__), "results", "authors_reference.json")
# The Fetch tasks' figures (Gymnasium-Robotics), measured in an environment of their own.
FETCH_REFERENCE = os.path.join(os.path.dirname(__file__), "results", "authors_reference_fetch.json")
FETCH_TASKS = ("robot_reach", "robot_push")


def load_authors(path: str = REFERENCE) -> tuple[dict[str, tuple[float, float, float]], dict[str, float], str]:
    """The authors' tasks' random-policy figures (experiments/authors_tasks.py): per task the
    mean return, mean episode length and fraction of episodes with any reward; the standard
    error of each mean return; and the source."""
    with open(path) as f:
        ref = json.load(f)
    figures = {t: (r["mean_return"], r["mean_length"], r["any_reward"]) for t, r in ref["tasks"].items()}
    errors = {t: r["return_se"] for t, r in ref["tasks"].items()}
    episodes = min(r["episodes"] for r in ref["tasks"].values())
    return figures, errors, f"the authors' tasks on {ref['source']}, {episodes} episodes, measured {ref['date']}"


AUTHORS, AUTHORS_SE, AUTHORS_SOURCE = load_authors()
if os.path.exists(FETCH_REFERENCE):
    _fetch = load_authors(FETCH_REFERENCE)
    AUTHORS, AUTHORS_SE = {**AUTHORS, **_fetch[0]}, {**AUTHORS_SE, **_fetch[1]}
    FETCH_SOURCE = _fetch[2].replace("the authors' tasks", "the authors' Fetch tasks", 1)
else:
    FETCH_SOURCE = "not measured"

# The calibration goal: each figure within 15% of the authors', or within 0.03 where the
# authors' figure is near zero (below 0.2 in magnitude).
RELATIVE_GAP = 0.15
ABSOLUTE_GAP = 0.03
NEAR_ZERO = 0.2


def within(ours: float, theirs: float) -> bool:
    if abs(theirs) < NEAR_ZERO:
        return abs(ours - theirs) <= ABSOLUTE_GAP
    return abs(ours - theirs) <= RELATIVE_GAP * abs(theirs)


@dataclasses.dataclass
class Result:
    label: str
    task: str
    episodes: int
    mean_return: float
    mean_length: float
    any_reward: float
    seconds: float
    terminated: float  # fraction of first episodes that ended by termination (not the time limit)
    terminated_high: float  # fraction that terminated with the torso above the healthy range
    return_se: float = float("nan")  # standard error of the mean return
    sweep: dict[float, tuple[float, float]] = dataclasses.field(default_factory=dict)  # thr -> (return, any)
    measured_on: str = ""  # the device, jax, date and seed of the process that measured it ("" before it was kept)

    def misses(self) -> list[str]:
        """The figures outside the calibration goal (empty when all three are within it)."""
        if self.task not in AUTHORS:
            return []
        ours = (self.mean_return, self.mean_length, self.any_reward)
        names = ("return", "length", "any reward")
        return [n for n, o, t in zip(names, ours, AUTHORS[self.task], strict=True) if not within(o, t)]

    def flags(self) -> str:
        return ", ".join(self.misses()) or "within"


# Physics settings to calibrate: `default` is model=gymnasium solver=fast, `exact` and `brax`
# the two references, and the rest the candidates the fast setting was chosen from.
SETTINGS = {
    "default": {},
    "exact": {"solver": "exact"},
    "brax": {"model": "brax"},
    **{name: overrides_of(physics) for name, physics in CANDIDATES.items()},
}


def this_machine() -> str:
    """Where this process measures: the device (a CPU with its cores), jax and the date."""
    device = jax.devices()[0]
    name = (f"CPU ({platform.machine()}, {os.cpu_count()} cores)" if device.platform == "cpu"
            else f"{device.platform.upper()} {card_name()}")
    return f"{name}, jax {jax.__version__}, {datetime.date.today().isoformat()}"


def torso_height(env, data):
    """The torso's height above the floor (the walker's root joint is offset)."""
    return env.torso_height(data) if hasattr(env, "torso_height") else data.qpos[2]


def calibrate(task: str, env, episodes: int, seed: int, sweep: list[float], label: str, compiled=None,
              siblings: dict | None = None) -> list[Result]:
    """Runs the rollout (compiled by `compile_rollout` unless given) and summarises it: the
    task's row, then one row per sibling task (same physics and termination, another goal)."""
    siblings = siblings or {}
    if compiled is None:
        compiled = compile_rollout(env, episodes, seed, alternative_configs(env, sweep, siblings))
    start = time.time()
    out = jax.device_get(compiled(jax.random.PRNGKey(seed)))
    seconds = time.time() - start
    results = [summarize(task, env, sweep, label, out, seconds)]
    for i, (name, sibling_label) in enumerate(siblings.items(), start=len(sweep)):
        results.append(summarize(name, env, [], sibling_label, out, seconds, alt_index=i))
    return results


def alternative_configs(env, sweep: list[float], siblings: dict) -> list:
    """The configs whose success is also scored on the rollout: the task at each swept
    threshold, then each sibling task (a label per registered name)."""
    configs = [dataclasses.replace(env.config, threshold=t) for t in sweep]
    if not siblings:
        return configs
    physics = {f.name: getattr(env.config, f.name) for f in dataclasses.fields(envs.PhysicsConfig)}
    return configs + [envs.task_config(name, **physics) for name in siblings]


def compile_rollout(env, episodes: int, seed: int, alternatives: list):
    """The compiled rollout: `episodes` envs of `env` from its random starts, uniform random
    actions, until every env has ended its first episode (by termination or the time limit).
    An env that has ended is held where it ended. `alternatives` are configs of the same task
    class whose success is scored on the same steps (other thresholds or goals)."""
    episode_length = env.config.episode_length
    low, high = (jnp.asarray(b) for b in env.action_bounds)
    alt_envs = [type(env)(c) for c in alternatives]
    reset, step = jax.vmap(env.reset), jax.vmap(env.step)

    def alt_hits(before, after):
        return jnp.stack([jax.vmap(lambda b, a, e=e: e.success(e.goal_value(b, a)))(before, after) for e in alt_envs])

    def rollout(key):
        key_reset, key_steps = jax.random.split(key)
        state = reset(jax.random.split(key_reset, episodes))
        zeros = jnp.zeros((episodes,), jnp.float32)
        alt = jnp.zeros((len(alt_envs), episodes), jnp.float32)
        carry0 = (0, state, jnp.zeros((episodes,), bool), zeros, zeros, zeros, zeros, zeros, alt, alt)

        def body(carry):
            t, state, finished, ret, length, success, term, final_z, alt_ret, alt_any = carry
            action = jax.random.uniform(jax.random.fold_in(key_steps, t), (episodes, env.action_size),
                                        minval=low, maxval=high)
            new = step(state, action)
            live = (~finished).astype(jnp.float32)
            ret = ret + new.reward * live
            length = length + live
            success = jnp.maximum(success, new.info["success"] * live)
            if alt_envs:
                hit = alt_hits(state.pipeline_state, new.pipeline_state).astype(jnp.float32)
                alt_ret, alt_any = alt_ret + hit * live, jnp.maximum(alt_any, hit * live)
            ended = ~finished & ((new.done > 0) | (t + 1 >= episode_length))
            term = jnp.where(ended, new.done, term)
            # obs[0] is the torso height for the MJX tasks (the position for mountain car).
            final_z = jnp.where(ended, new.obs[:, 0], final_z)
            state = jax.tree.map(lambda o, n: jnp.where(finished.reshape(finished.shape + (1,) * (n.ndim - 1)), o, n),
                                 state, new)
            return (t + 1, state, finished | ended, ret, length, success, term, final_z, alt_ret, alt_any)

        def running(carry):
            return (carry[0] < episode_length) & ~jnp.all(carry[2])

        return jax.lax.while_loop(running, body, carry0)[2:]

    return jax.jit(rollout).lower(jax.random.PRNGKey(seed)).compile()


def summarize(task: str, env, sweep: list[float], label: str, out, seconds: float, alt_index: int | None = None) -> Result:
    finished, ret, length, success, term, final_z, alt_ret, alt_any = out
    # The time limit ends every first episode within episode_length steps.
    assert finished.all(), f"{task}: {int((~finished).sum())} envs did not finish an episode"
    if alt_index is not None:
        ret, success = alt_ret[alt_index], alt_any[alt_index]
    if task == "mountain_car":
        any_reward = float(np.mean(success))  # the goal is the only positive reward
    else:
        any_reward = float(np.mean(ret > 0))
        assert np.array_equal(ret > 0, success > 0)
    z_range = getattr(getattr(env, "config", None), "healthy_z_range", None)
    high = float(np.mean((term > 0) & (final_z > z_range[1]))) if z_range else 0.0
    result = Result(label, task, len(ret), float(ret.mean()), float(length.mean()), any_reward, seconds,
                    float(term.mean()), high, float(ret.std(ddof=1) / np.sqrt(len(ret))))
    for i, t in enumerate(sweep):
        result.sweep[t] = (float(alt_ret[i].mean()), float((alt_any[i] > 0).mean()))
    return result


def rest_heights(task: str, env, episodes: int, seed: int, steps: int = 400) -> str:
    """Torso height of a batch of MJX tasks under zero actions (no termination applied)."""
    def rollout(key):
        state = jax.vmap(env.reset)(jax.random.split(key, episodes))
        z0 = jax.vmap(lambda d: torso_height(env, d))(state.pipeline_state)

        def body(state, _):
            state = jax.vmap(env.step)(state, jnp.zeros((episodes, env.action_size)))
            z = jax.vmap(lambda d: torso_height(env, d))(state.pipeline_state)
            return state, (z, state.done)

        _, (z, done) = jax.lax.scan(body, state, None, length=steps)
        return z0, z, done

    z0, z, done = jax.device_get(jax.jit(rollout)(jax.random.PRNGKey(seed)))
    ever_done = done.max(axis=0) > 0
    step_min = int(np.argmin(z.mean(axis=1)))
    return (
        f"{task}: zero actions, {episodes} envs, {steps} steps: start z {z0.mean():.3f} "
        f"(min {z0.min():.3f}, max {z0.max():.3f}); lowest mean z {z.mean(axis=1).min():.3f} at step "
        f"{step_min + 1}; z after 200 steps {z[199].mean():.3f} ± {z[199].std():.3f}, after {steps} steps "
        f"{z[-1].mean():.3f} ± {z[-1].std():.3f}; "
        f"max z over the rollout {z.max():.3f}; fraction that would terminate {ever_done.mean():.2f}"
    )


def parse_overrides(items: list[str]) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for item in items:
        m = re.fullmatch(r"([a-z_]+):([a-z_]+)=(.+)", item)
        if not m:
            raise SystemExit(f"--override wants task:key=value, got {item!r}")
        task, key, value = m.groups()
        try:
            parsed = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            parsed = value
        out.setdefault(task, {})[key] = parsed
    return out


def parse_sweeps(items: list[str]) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for item in items:
        task, _, values = item.partition(":")
        if not values:
            raise SystemExit(f"--sweep wants task:t1,t2,..., got {item!r}")
        out.setdefault(task, []).extend(float(v) for v in values.split(","))
    return out


def fmt(x: float) -> str:
    return f"{x:.2f}"


def table(results: list[Result]) -> str:
    lines = [
        "| task | episodes | mean return ± s.e. (ours / authors') | mean episode length (ours / authors') "
        "| episodes with any reward (ours / authors') | terminated (above the z range) | outside the goal |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        a = AUTHORS.get(r.task)
        theirs = [f"{fmt(a[0])} ± {fmt(AUTHORS_SE[r.task])}", f"{a[1]:.1f}", fmt(a[2])] if a else ["–"] * 3
        lines.append(
            f"| `{r.label}` | {r.episodes} | {fmt(r.mean_return)} ± {fmt(r.return_se)} / {theirs[0]} | {r.mean_length:.1f} / {theirs[1]} "
            f"| {fmt(r.any_reward)} / {theirs[2]} | {fmt(r.terminated)} ({fmt(r.terminated_high)}) "
            f"| {r.flags()} |"
        )
    return "\n".join(lines)


def sweep_table(results: list[Result]) -> str:
    rows = [(r, t, v) for r in results for t, v in r.sweep.items()]
    if not rows:
        return ""
    lines = [
        "| task | threshold | mean return | episodes with any reward | authors' any-reward at their threshold |",
        "|---|---|---|---|---|",
    ]
    for r, t, (ret, any_reward) in rows:
        a = AUTHORS.get(r.task)
        lines.append(f"| `{r.label}` | {t:g} | {fmt(ret)} | {fmt(any_reward)} | {fmt(a[2]) if a else '–'} |")
    return "\n".join(lines)


def write_section(path: str, section: str, body: str) -> None:
    begin, end = f"<!-- {section}:begin -->", f"<!-- {section}:end -->"
    block = f"{begin}\n{body.rstrip()}\n{end}"
    text = open(path).read() if os.path.exists(path) else "# Tasks\n"
    if begin in text and end in text:
        text = text[: text.index(begin)] + block + text[text.index(end) + len(end):]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    with open(path, "w") as f:
        f.write(text)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=256, help="environments in the batch = episodes counted")
    parser.add_argument("--tasks", default="all", help="comma-separated task names, 'all', or 'none' (with --merge)")
    parser.add_argument("--out", default="docs/tasks.md", help="markdown file to update, or 'none'")
    parser.add_argument("--section", default="calibration", help="marker name of the section written in --out")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--override", action="append", default=[], metavar="TASK:KEY=VALUE",
                        help="config override for one task (repeatable); the row is labelled with it")
    parser.add_argument("--sweep", action="append", default=[], metavar="TASK:T1,T2,...",
                        help="also score the same rollout at these thresholds (MJX tasks)")
    parser.add_argument("--rest", default="", metavar="TASKS",
                        help="comma-separated tasks whose torso height under zero actions is also reported")
    parser.add_argument("--json", default=None, help="also write every row to this JSON file as it is measured")
    parser.add_argument("--merge", default="", metavar="FILES",
                        help="comma-separated JSON files of earlier runs (--json) whose rows are added to the table")
    parser.add_argument("--compile-workers", type=int, default=1, help="threads that compile rollouts ahead")
    parser.add_argument("--settings", default="default,exact,brax",
                        help=f"comma-separated physics settings, each a row per task; choices: {', '.join(SETTINGS)}")
    args = parser.parse_args(argv)

    tasks = envs.names() if args.tasks == "all" else [] if args.tasks == "none" else args.tasks.split(",")
    settings = args.settings.split(",")
    unknown = sorted(set(settings) - set(SETTINGS)) + sorted(set(tasks) - set(envs.names()))
    if unknown:
        raise SystemExit(f"unknown setting(s) or task(s) {unknown}; settings: {', '.join(SETTINGS)}; "
                         f"tasks: {', '.join(envs.names())}")
    overrides, sweeps = parse_overrides(args.override), parse_sweeps(args.sweep)
    for task in list(overrides) + list(sweeps):
        if task not in tasks:
            raise SystemExit(f"{task!r} is overridden or swept but not in --tasks")

    results, rest_lines, rested = [], [], set()
    rest_tasks = set(filter(None, args.rest.split(",")))
    rows = []  # (task, label, env, siblings): siblings share the row's rollout (same physics, other goal)
    bases = {}  # (setting, env class) -> the row whose rollout the ant's other tasks share
    for task, setting in itertools.product(tasks, settings):
        if task == "mountain_car" and setting != settings[0]:
            continue  # no physics settings
        if set(SETTINGS[setting]) - {f.name for f in dataclasses.fields(envs.spec(task).config_class)}:
            continue  # a setting the task does not have (the Fetch tasks have no Brax model)
        physics = {} if task == "mountain_car" else SETTINGS[setting]
        label = task + ("" if task == "mountain_car" else f" ({setting})")
        label += "".join(f", {k}={v}" for k, v in overrides.get(task, {}).items())
        shared = envs.spec(task).env_class is envs.AntGoal and task not in overrides and task not in sweeps
        base = bases.get((setting, envs.spec(task).env_class)) if shared else None
        if base is not None:  # the ant's tasks differ only in the goal: score it on the base's rollout
            base[3][task] = label
            continue
        rows.append((task, label, envs.make(task, **physics, **overrides.get(task, {})), {}))
        if shared:
            bases[(setting, envs.spec(task).env_class)] = rows[-1]
    ahead = CompileAhead([functools.partial(compile_rollout, env, args.episodes, args.seed,
                                            alternative_configs(env, sweeps.get(task, []), siblings))
                          for task, _, env, siblings in rows], workers=args.compile_workers)
    done = []
    for index, (task, label, env, siblings) in enumerate(rows):
        compiled, compile_s = ahead.get(index)
        for result in calibrate(task, env, args.episodes, args.seed, sweeps.get(task, []), label, compiled, siblings):
            result.seconds += compile_s
            result.measured_on = f"{this_machine()}, seed {args.seed}"
            done.append((task, env, result))
            print(f"{result.label}: return {result.mean_return:.2f}, length {result.mean_length:.1f}, "
                  f"any reward {result.any_reward:.2f}; terminated {result.terminated:.2f} "
                  f"(above the healthy range {result.terminated_high:.2f})  ({result.seconds:.0f} s with compile)",
                  flush=True)
            if args.json:
                with open(args.json, "w") as f:
                    json.dump([dataclasses.asdict(r) for _, _, r in done], f, indent=1)
    for path in filter(None, args.merge.split(",")):
        with open(path) as f:
            done += [(row["task"], None, Result(**row)) for row in json.load(f)]
        tasks = tasks + [r.task for _, _, r in done if r.task not in tasks]
    order = {name: i for i, name in enumerate(envs.names())}
    for task, env, result in sorted(done, key=lambda item: order[item[2].task]):
        results.append(result)
        for t, (ret, any_reward) in result.sweep.items():
            print(f"  threshold {t:g}: return {ret:.2f}, any reward {any_reward:.2f}", flush=True)
        if env is None:  # a merged row
            continue
        model = (type(env).__name__, getattr(env.config, "model", None), tuple(sorted(overrides.get(task, {}).items())))
        if task in rest_tasks and isinstance(env, envs.MjxTask) and model not in rested:
            rested.add(model)
            rest_lines.append(rest_heights(task, env, args.episodes, args.seed))
            print("  " + rest_lines[-1], flush=True)

    main_table = table(results)
    print()
    print(main_table)
    extra = sweep_table(results)
    if extra:
        print()
        print(extra)

    if args.out != "none":
        command = "python -m experiments.calibrate_tasks " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
        # A merged row kept before rows recorded their machine was measured by the process that merged it.
        machines = sorted({r.measured_on or f"{this_machine()}, seed {args.seed}" for r in results})
        body = [
            f"Produced by `{command.strip()}`; rows measured on {'; '.join(machines)}. "
            "Each row: as many environments as its episodes, uniform random actions, the first episode of "
            "each environment counted. "
            + f"Authors' figures: {FETCH_SOURCE if tasks and set(tasks) <= set(FETCH_TASKS) else AUTHORS_SOURCE}.",
            "",
            main_table,
        ]
        if extra:
            body += ["", extra]
        if rest_lines:
            body += [""] + [f"- {line}" for line in rest_lines]
        write_section(args.out, args.section, "\n".join(body))
        print(f"\nwrote the {args.section!r} section of {args.out}")


if __name__ == "__main__":
    main()
