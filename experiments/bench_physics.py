"""Physics speed of every MuJoCo task under each physics setting, and the trainer's iteration.

One table, measured in one run on one card:
- rows: each robot's task under `model=brax`, `solver=fast` (the default) and `solver=exact`,
  in the configuration the trainer runs (`envs.wrap_for_training`, vmapped), at each
  `--batches` size; the candidates the fast setting was chosen from at the first batch;
- the baseline: stock Brax's env (`brax.envs.get_environment(name, backend="mjx")`, raw
  `env.step`, no wrappers) at the same batches;
- the default preset's time per training iteration with each model (`--trainer-tasks`).

Each physics row is a jitted `lax.scan` of 10 vmapped steps under uniform random actions,
warmed up twice, then called back to back with the state carried until `--seconds` have
passed (at least 3 calls); the figure is the median call. Every program compiles ahead in
`--compile-workers` threads. Writes JSON rows as they come (a run cut off keeps them) and
the `physics` section of `--doc`.

    python -m experiments.bench_physics --json <dir>/bench_physics.json --doc <dir>/performance.md
    python -m experiments.bench_physics --quick          # CPU smoke run: tiny batches
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time

from relara_jax.envs import _physics
from relara_jax.envs._physics import overrides_of

from experiments import _bench_util as bu

# One task per robot; the ant's four tasks share its physics.
TASKS = {"ant": "ant_far", "walker2d": "walker_keep", "humanoidstandup": "humanoid_keep", "humanoid": "humanoid_stand",
         "fetch_reach": "robot_reach", "fetch_push": "robot_push"}
# Robots that neither Brax nor the fast-setting candidates have: their fast and exact rows only.
FAST_AND_EXACT_ONLY = {"fetch_reach", "fetch_push"}
SETTINGS = {
    "brax": {"model": "brax"},
    "fast": {},
    "exact": {"solver": "exact"},
}
# The candidates for `solver=fast`, timed at the first batch (calibrate_tasks.py has their calibration).
CANDIDATES = {name: overrides_of(physics) for name, physics in _physics.CANDIDATES.items()}
SCAN = 10


def _names(text):
    return [x for x in text.split(",") if x]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=_names, default=",".join(TASKS), help=f"choices: {', '.join(TASKS)}")
    p.add_argument("--batches", type=lambda t: [int(x) for x in _names(t)], default="2048,16384")
    p.add_argument("--candidates", type=_names, default=",".join(CANDIDATES), help="fast-setting candidates to time")
    p.add_argument("--trainer-tasks", type=_names, default="ant_far,humanoid_keep",
                   help="tasks whose default-preset iteration is timed with each model ('' for none)")
    p.add_argument("--seconds", type=float, default=1.0, help="timed seconds per physics row (at least 3 calls)")
    p.add_argument("--compile-workers", type=int, default=8)
    p.add_argument("--time-budget", type=float, default=480.0, help="seconds; later rows are skipped past it")
    p.add_argument("--json", default=None)
    p.add_argument("--doc", default=None, help="Markdown file whose `--section` section is written")
    p.add_argument("--section", default="physics", help="the name of the section of --doc (default: physics)")
    p.add_argument("--quick", action="store_true", help="CPU smoke run: batch 4, one robot, no candidates")
    p.add_argument("--from-json", default=None, metavar="PATH",
                   help="measure nothing: write the `physics` section of --doc from a saved --json file")
    args = p.parse_args(argv)
    unknown = sorted(set(args.robots) - set(TASKS)) + sorted(set(args.candidates) - set(CANDIDATES))
    if unknown:
        p.error(f"unknown robot(s) or candidate(s) {unknown}; robots: {', '.join(TASKS)}; "
                f"candidates: {', '.join(CANDIDATES)}")
    if args.quick:
        args.robots, args.batches, args.candidates, args.seconds = args.robots[:1], [4], [], 0.0
    return args


def physics_program(kind: str, name: str, batch: int, overrides: dict):
    """(jitted scan of SCAN steps, initial state) of a task in the training wrappers, or of a
    stock Brax env, with its first call compiled."""
    import jax
    import jax.numpy as jnp

    if kind == "stock":
        from brax import envs as brax_envs

        env = brax_envs.get_environment(name, backend="mjx")
        low, high = -jnp.ones(env.action_size), jnp.ones(env.action_size)
        state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
        step = jax.vmap(env.step)
    else:
        from relara_jax import envs

        task = envs.make(name, **overrides)
        env = envs.wrap_for_training(task, task.config.episode_length, batch)
        low, high = (jnp.asarray(b) for b in task.action_bounds)
        state = jax.jit(env.reset)(jax.random.PRNGKey(0))
        step = env.step
    # Brax's reset returns strong-typed leaves where step returns weak ones: cast once.
    state = bu.strong_types(state)

    def rollout(state, key):
        def body(s, k):
            action = jax.random.uniform(k, (batch, env.action_size), minval=low, maxval=high)
            return bu.strong_types(step(s, action)), None

        return jax.lax.scan(body, state, jax.random.split(key, SCAN))[0], jax.random.fold_in(key, 1)

    key = jax.random.PRNGKey(1)
    compiled = jax.jit(rollout).lower(state, key).compile()
    return compiled, (state, key)


def time_physics(compiled, args_, seconds: float) -> dict:
    timing, _ = bu.time_calls(compiled, *args_, warmup=2, repeats=3, carry=True)
    calls = [*timing.times_s]
    state = args_
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        t0 = time.perf_counter()
        state = bu.block(compiled(*state))
        calls.append(time.perf_counter() - t0)
    import statistics

    return {"ms_per_step": statistics.median(calls) / SCAN * 1e3, "calls": len(calls)}


def trainer_program(task: str, model: str, quick: bool):
    from relara_jax.cli import compose

    items = [f"env={task}", "preset=parallel", "progress=false", "tensorboard=false", f"env.overrides.model={model}"]
    config = compose(items + (bu.QUICK_SIZES if quick else []))
    return (config, *bu.compile_trainer(config))


def main(argv=None):
    args = parse_args(argv)
    if args.from_json:
        with open(args.from_json) as f:
            results = json.load(f)
        if args.doc:
            bu.write_section(args.doc, args.section,
                             render(results, results.get("command") or "python -m experiments.bench_physics"))
        return results
    start = time.perf_counter()
    command = bu.display_command("experiments/bench_physics.py", argv if argv is not None else sys.argv[1:], os.getcwd())
    results: dict = {"card": bu.card_name(), "date": bu.utc_now(), "versions": bu.versions(), "command": command,
                     "rows": []}

    plan = []  # (row, compile job)
    for robot in args.robots:
        task = TASKS[robot]
        for batch in args.batches:
            stock = "humanoidstandup" if robot == "humanoidstandup" else robot
            if robot not in FAST_AND_EXACT_ONLY:
                plan.append(({"robot": robot, "setting": "stock Brax", "env": stock, "batch": batch},
                             functools.partial(physics_program, "stock", stock, batch, {})))
            for label, overrides in SETTINGS.items():
                if robot in FAST_AND_EXACT_ONLY and label == "brax":
                    continue
                plan.append(({"robot": robot, "setting": label, "env": task, "batch": batch},
                             functools.partial(physics_program, "task", task, batch, overrides)))
            if batch == args.batches[0] and robot not in FAST_AND_EXACT_ONLY:
                for label in args.candidates:
                    plan.append(({"robot": robot, "setting": label, "env": task, "batch": batch},
                                 functools.partial(physics_program, "task", task, batch, CANDIDATES[label])))
    for task in args.trainer_tasks:
        for model in ("gymnasium", "brax"):
            plan.append(({"trainer": task, "model": model}, functools.partial(trainer_program, task, model, args.quick)))

    ahead = bu.CompileAhead([job for _, job in plan], workers=args.compile_workers)
    for index, (row, _) in enumerate(plan):
        if time.perf_counter() - start > args.time_budget:
            row["error"] = "skipped: time budget"
            bu.record_row(results, row, args.json)
            continue
        try:
            value, compile_s = ahead.get(index)
            row["compile_s"] = compile_s
            if "trainer" in row:
                config, trainer, compiled, _ = value
                from relara_jax.algos import run_keys

                state = trainer.init(*run_keys(config))
                timing, _ = bu.time_calls(lambda s, *_, fn=compiled: fn(s), state, warmup=1, repeats=3, carry=True)
                row["iteration_ms"] = timing.median_s / config.iterations_per_chunk * 1e3
                row["steps_per_s"] = config.chunk_steps / timing.median_s
                row["num_envs"], row["grad_steps"] = config.num_envs, config.grad_steps
            else:
                row.update(time_physics(*value, args.seconds))
                row["steps_per_s"] = row["batch"] / row["ms_per_step"] * 1e3
        except Exception as error:  # one failing row must not end the benchmark
            row["error"] = bu.error_text(error)
        bu.record_row(results, row, args.json)
    ahead.close(wait=False)
    if args.doc:
        bu.write_section(args.doc, args.section, render(results, command))
    return results


def render(results: dict, command: str) -> str:
    """The `physics` section of docs/performance.md from the rows of one run."""
    skipped = [r for r in results["rows"] if str(r.get("error", "")).startswith("skipped")]
    rows = [r for r in results["rows"] if "robot" in r and r not in skipped]
    stock = {(r["robot"], r["batch"]): r for r in rows if r["setting"] == "stock Brax"}
    table = []
    for r in rows:
        base = stock.get((r["robot"], r["batch"]), {})
        ratio = (f"{r['ms_per_step'] / base['ms_per_step']:.2f}"
                 if "ms_per_step" in r and "ms_per_step" in base and r is not base else "–")
        table.append([r["env"], r["setting"], f"{r['batch']:,}",
                      r.get("error") or bu.fmt_ms(r["ms_per_step"] / 1e3), bu.fmt_rate(r.get("steps_per_s")), ratio,
                      f"{r['compile_s']:.0f}" if "compile_s" in r else "–"])
    out = [
        "## Physics speed of each setting (experiments/bench_physics.py)",
        "",
        bu.run_header(results["card"], command, date=results["date"], package_versions=results["versions"]),
        "",
        "ms per env step of the batch: a jitted scan of 10 vmapped steps with uniform random actions, "
        "warmed up twice, median call. Tasks run in the training wrappers (time limit, metrics, "
        "auto-reset); stock Brax is the raw `env.step`. Ratio: ms per step over stock Brax's at the same batch.",
        "",
        bu.markdown_table(["task", "setting", "batch", "ms per step", "env steps/s", "vs stock Brax", "compile s"], table),
    ]
    if skipped:
        names = [f"{r['env']} {r['setting']} at {r['batch']:,}" if "robot" in r else f"the trainer on {r['trainer']} "
                 f"({r['model']})" for r in skipped]
        count = f"{len(skipped)} row{'s' if len(skipped) > 1 else ''}"
        out += ["", f"Not measured in this run ({skipped[0]['error'].removeprefix('skipped: ')}): {count}: "
                + "; ".join(names) + "."]
    trainers = [r for r in results["rows"] if "trainer" in r and r not in skipped]
    if trainers:
        brax = {r["trainer"]: r for r in trainers if r["model"] == "brax"}
        lines = []
        for r in trainers:
            base = brax.get(r["trainer"], {})
            ratio = (f"{r['iteration_ms'] / base['iteration_ms']:.2f}"
                     if "iteration_ms" in r and "iteration_ms" in base else "–")
            lines.append([r["trainer"], r["model"], r.get("error") or f"{r['iteration_ms']:.2f}",
                          bu.fmt_rate(r.get("steps_per_s")), ratio])
        out += ["", "The default preset (`preset=parallel`, one run), time per training iteration with each model "
                "(solver=fast):", "",
                bu.markdown_table(["task", "model", "ms per iteration", "env steps/s", "vs model=brax"], lines)]
    return "\n".join(out)


if __name__ == "__main__":
    main()
