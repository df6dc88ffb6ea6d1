"""The paper-reproduction studies: one command per study, one compiled program per variant.

    python experiments/studies.py table1  [--tasks ant_far mountain_car] [--seeds 5] [--total-steps 1e6] [--variants relara sac td3 ppo rnd]
    python experiments/studies.py table2  # reward_agent.input = sa vs s
    python experiments/studies.py table3  # reward_agent.active = always / first_half / second_half
    python experiments/studies.py table4  # beta = 0.1 ... 0.5, one vmapped program (seeds x betas) per task
    python experiments/studies.py quirks  # shaping=batch_mean and bootstrap_truncation=false vs the default
    python experiments/studies.py presets --tasks mountain_car ant_far --total-steps 102400  # preset=parallel vs preset=paper
    python experiments/studies.py alpha    # alpha_lr 3e-3 instead of 1e-4 for the SAC-family agents (not in the paper)
    python experiments/studies.py figure4  # mountain_car: the suggested reward over the car position, every chunk
    python experiments/studies.py table2 table3 table4 quirks  # several studies, one compile-ahead queue, task by task

Every variant is composed with `relara_jax.cli.compose` (the same overrides as
`python -m relara_jax.train`), trained once with all its seeds vmapped, and its metric rows
(one per chunk per run) go to `<out>/<study>/<task>__<variant>.csv`, with a sidecar
`<task>__<variant>.json` (card, date, versions, overrides, compile and train seconds).

A variant whose CSV exists is skipped unless `--force`, so a study can be continued in a later
session; rows are written to `<name>.csv.partial` while a variant trains and renamed at the end,
so an interrupted variant is re-run from the start. A variant whose composed config equals
another study's variant (`ALIASES`: the R(s, a), "always" and default-quirks columns are Table 1's
ReLara runs) is not trained again; `report.py` reads the other study's CSV, and the config is
compared at run time, so a drifting alias runs instead of being reused. `--budget-min` stops before starting a
variant once that many minutes have passed. `--extra key=value ...` is appended to every
variant's overrides (it wins over the study's own settings). `experiments/report.py` turns the
CSVs into docs/results.md.
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import os
import sys
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _bench_util as bu  # noqa: E402

TASKS = ("ant_stand", "ant_speed", "ant_far", "ant_very_far", "walker_keep", "humanoid_keep", "humanoid_stand",
         "mountain_car")
BETAS = (0.1, 0.2, 0.3, 0.4, 0.5)

# study -> list of (variant, overrides). `preset` is filled in per variant (the presets study sets its own).
STUDIES: dict[str, list[tuple[str, list[str]]]] = {
    "table1": [("relara", ["beta=0.2"]), ("sac", ["reward_agent=off"]), ("td3", ["algo=td3"]), ("ppo", ["algo=ppo"]),
               ("rnd", ["algo=rnd"])],
    "table2": [("sa", ["beta=0.2", "reward_agent.input=sa"]), ("s", ["beta=0.2", "reward_agent.input=s"])],
    "table3": [(a, ["beta=0.2", f"reward_agent.active={a}"]) for a in ("always", "first_half", "second_half")],
    "table4": [("beta_sweep", ["beta=[" + ",".join(str(b) for b in BETAS) + "]"])],
    "quirks": [
        ("default", ["beta=0.2", "shaping=per_sample", "bootstrap_truncation=true"]),
        ("batch_mean", ["beta=0.2", "shaping=batch_mean", "bootstrap_truncation=true"]),
        ("no_bootstrap", ["beta=0.2", "shaping=per_sample", "bootstrap_truncation=false"]),
    ],
    # chunk_steps=10240 for the paper preset: with a total that is a multiple of 102400 (the parallel
    # preset's chunk) both presets train exactly the same env steps; the chunk size changes no maths.
    "presets": [("parallel", ["beta=0.2", "preset=parallel"]), ("paper", ["beta=0.2", "preset=paper", "chunk_steps=10240"])],
    # Not in the paper: the default preset makes ~5,950 gradient steps per agent in 1M env steps, in
    # which Adam at alpha_lr 1e-4 can lower alpha only from 1 to about 0.55. Table 1's SAC-family
    # columns against the same runs with a faster alpha (and the paper's reward agent, no entropy term).
    "alpha": [("sac", ["reward_agent=off", "policy_agent.alpha_lr=3e-3"]),
              ("relara", ["beta=0.2", "policy_agent.alpha_lr=3e-3", "reward_agent.alpha_lr=3e-3"]),
              ("relara_ra_no_entropy", ["beta=0.2", "policy_agent.alpha_lr=3e-3", "reward_agent.entropy=off"])],
    # Figure 4: chunks of 10 iterations, so the suggestion field is recorded at 50 stages of 1M steps.
    "figure4": [("relara", ["beta=0.2", "chunk_steps=20480"])],
}
# Studies that only make sense on some tasks (the default of --tasks for them).
STUDY_TASKS = {"figure4": ("mountain_car",)}
# (study, variant) -> (study, variant) whose runs it reuses when both compose to the same config.
ALIASES = {("table2", "sa"): ("table1", "relara"), ("table3", "always"): ("table1", "relara"),
           ("quirks", "default"): ("table1", "relara")}
# Figure 4's grid: car positions over the whole track; velocity and action input 0.
FIELD_POSITIONS = tuple(round(-1.2 + 0.05 * i, 4) for i in range(37))
FIELD_QUANTILES = (0.1, 0.9)
FIELD_SAMPLES = 256
FIELD_COLUMNS = ("variant", "task", "run", "seed", "beta", "chunk", "env_steps", "position", "mode", "mean", "q10",
                 "q90")

COLUMNS = ("variant", "task", "run", "seed", "beta", "chunk", "env_steps", "wall_time", "steps_per_s",
           "aggregate_steps_per_s", "episode_return_mean", "episode_return_std", "success_rate", "episodes",
           "episode_length_mean", "env_reward_per_step", "compile_s",
           "preset", "card", "date",
           # SAC-family diagnostics (empty for the other algorithms): α and entropy of each agent,
           # and the suggested reward collected in the chunk.
           "policy_agent/alpha", "policy_agent/entropy", "reward_agent/alpha", "reward_agent/entropy",
           "collected_suggestion_mean", "collected_suggestion_std")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", nargs="+", choices=sorted(STUDIES), help="one or more studies, trained task by task")
    p.add_argument("--tasks", nargs="+", default=None, choices=TASKS,
                   help="default: every task (a study bound to some tasks, figure4, keeps only those)")
    p.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1, vmapped in one program")
    p.add_argument("--total-steps", type=float, default=1e6, help="env steps per run")
    p.add_argument("--preset", default="parallel", choices=("parallel", "paper"),
                   help="preset of every variant (the presets study runs both)")
    p.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE", help="overrides appended to every variant")
    p.add_argument("--variants", nargs="*", default=None, help="only these variants of the study")
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    p.add_argument("--force", action="store_true", help="re-run variants whose CSV exists")
    p.add_argument("--budget-min", type=float, default=None, help="start no variant after this many minutes")
    p.add_argument("--dry-run", action="store_true", help="print the overrides of each variant and stop")
    p.add_argument("--compile-workers", type=int, default=3,
                   help="variants compiled ahead in threads while one trains (0: compile each when it starts)")
    return p.parse_args(argv)


def overrides_for(args, task: str, variant_overrides: list[str]) -> list[str]:
    has_preset = any(o.startswith("preset=") for o in variant_overrides)
    base = [f"env={task}"]
    if not has_preset:
        base.append(f"preset={args.preset}")
    base += variant_overrides
    base += [
        "seed=[" + ",".join(str(s) for s in range(args.seeds)) + "]",
        f"total_steps={int(args.total_steps)}",
        "progress=false",
        "tensorboard=false",
    ]
    return base + list(args.extra)


def _clean(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return ""
    return value


def csv_path(args, study: str, task: str, variant: str) -> str:
    return os.path.join(args.out, study, f"{task}__{variant}.csv")


def make_field_probe(trainer):
    """Figure 4: `probe(state) -> {name: [R, P]}`, the reward agent's suggestion at each of
    `FIELD_POSITIONS` (velocity 0, action input 0): its mode (tanh of the Gaussian mean), and
    the mean and the 10%/90% quantiles of `FIELD_SAMPLES` draws from its policy."""
    import jax
    import jax.numpy as jnp

    from relara_jax.losses import reward_agent_obs

    networks = trainer.reward_networks
    if networks is None or trainer.config.env != "mountain_car":
        raise ValueError("the suggestion field needs a reward agent on mountain_car")
    positions = jnp.asarray(FIELD_POSITIONS, jnp.float32)
    obs = jnp.stack([positions, jnp.zeros_like(positions)], axis=-1)  # (x, v = 0)
    inputs = reward_agent_obs(obs, jnp.zeros((len(FIELD_POSITIONS), 1), jnp.float32),
                              trainer.config.reward_agent.input == "sa")

    def one_run(actor_params, key):
        mode = networks.mode(actor_params, inputs)[:, 0]
        keys = jax.random.split(key, FIELD_SAMPLES)
        draws = jax.vmap(lambda k: networks.sample(actor_params, inputs, k)[0][:, 0])(keys)  # [S, P]
        q = jnp.quantile(draws, jnp.asarray(FIELD_QUANTILES), axis=0)
        return {"mode": mode, "mean": draws.mean(0), "q10": q[0], "q90": q[1]}

    @jax.jit
    def probe(state):
        params = state.runs.reward_agent.actor_params
        num_runs = jax.tree.leaves(params)[0].shape[0]
        keys = jax.random.split(jax.random.key(12345), num_runs)
        return jax.vmap(one_run)(params, keys)

    return probe


def run_variant(args, study: str, task: str, variant: str, overrides: list[str], card: str,
                prepared=None) -> dict[str, Any] | None:
    """Trains one variant; `prepared` is (config, *`_bench_util.compile_trainer(config)`), compiled ahead."""
    import numpy as np

    from relara_jax import runner
    from relara_jax.algos import make_train
    from relara_jax.cli import compose

    path = csv_path(args, study, task, variant)
    stem = path[: -len(".csv")]
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if os.path.exists(path) and not args.force:
        print(f"[{study}] {task} {variant}: skipped ({path} exists; --force re-runs it)", flush=True)
        return None
    if prepared is not None:
        config, trainer, compiled, compile_s = prepared
    else:
        config, trainer, compiled, compile_s = compose(overrides), None, None, None
    probe, field_rows = None, []
    if study == "figure4":
        trainer = trainer or make_train(config)
        probe = make_field_probe(trainer)
    date = bu.utc_now()
    partial = path + ".partial"
    handle = open(partial, "w", newline="")
    writer = csv.DictWriter(handle, fieldnames=COLUMNS, extrasaction="ignore")
    writer.writeheader()

    def on_chunk(_index, state, rows):
        for row in rows:
            writer.writerow({**{k: _clean(v) for k, v in row.items()}, "variant": variant, "task": task,
                             "compile_s": "", "preset": config.preset, "card": card, "date": date})
        handle.flush()
        if probe is not None:
            field = {k: np.asarray(v) for k, v in probe(state).items()}
            for row in rows:
                for p, position in enumerate(FIELD_POSITIONS):
                    field_rows.append({"variant": variant, "task": task, "run": row["run"], "seed": row["seed"],
                                       "beta": row["beta"], "chunk": row["chunk"], "env_steps": row["env_steps"],
                                       "position": position,
                                       **{k: round(float(field[k][row["run"], p]), 5) for k in ("mode", "mean", "q10", "q90")}})

    t0 = time.perf_counter()
    try:
        result = runner.train(config, write=False, on_chunk=on_chunk, trainer=trainer, compiled=compiled,
                              compile_seconds=compile_s)
    finally:
        handle.close()
    total_s = time.perf_counter() - t0
    # Final file: the same rows with the compile time filled in.
    with open(partial, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for row in result.rows:
            w.writerow({**{k: _clean(v) for k, v in row.items()}, "variant": variant, "task": task,
                        "compile_s": round(result.compile_seconds, 2), "preset": config.preset, "card": card,
                        "date": date})
    meta = {
        "study": study, "task": task, "variant": variant, "overrides": overrides, "card": card, "date": date,
        "versions": bu.versions(), "compile_s": result.compile_seconds, "train_s": result.train_seconds,
        "total_s": total_s, "num_runs": config.num_runs, "trained_steps": config.trained_steps,
        "command": "python experiments/studies.py " + " ".join(sys.argv[1:]) if sys.argv[1:] else None,
        "config": config.to_dict(),
    }
    with open(stem + ".json", "w") as f:
        json.dump(meta, f, indent=2, sort_keys=True, default=str)
    if field_rows:
        with open(stem + ".field.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELD_COLUMNS)
            w.writeheader()
            w.writerows(field_rows)
    os.replace(partial, path)

    last = [r for r in result.rows if r["chunk"] == result.chunks_done - 1]
    finals = [r["episode_return_mean"] for r in last if r["episode_return_mean"] == r["episode_return_mean"]]
    final = sum(finals) / len(finals) if finals else float("nan")
    rate = last[0]["steps_per_s"] if last else float("nan")
    print(f"[{study}] {task} {variant}: {config.num_runs} runs x {config.trained_steps} steps, "
          f"{bu.fmt_rate(rate)} steps/s per run ({bu.fmt_rate(rate * config.num_runs)} aggregate), "
          f"compile {result.compile_seconds:.1f} s, train {result.train_seconds:.1f} s, "
          f"final return {final:.3g} -> {path}", flush=True)
    return meta


def alias_of(args, study: str, task: str, variant: str, config) -> str | None:
    """The other study's CSV this variant reuses: same composed config, and that CSV exists."""
    from relara_jax.cli import compose

    target = ALIASES.get((study, variant))
    if target is None or not os.path.exists(csv_path(args, target[0], task, target[1])):
        return None
    other = dict(STUDIES[target[0]])[target[1]]
    return csv_path(args, target[0], task, target[1]) if compose(overrides_for(args, task, other)) == config else None


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.variants:
        valid = sorted({v for study in args.study for v, _ in STUDIES[study]})
        unknown = sorted(set(args.variants) - set(valid))
        if unknown:
            raise SystemExit(f"unknown variant(s) {unknown} for {' '.join(args.study)}; valid: {valid}")
    chosen = {study: [(v, o) for v, o in STUDIES[study] if not args.variants or v in args.variants]
              for study in args.study}
    tasks = args.tasks or list(TASKS)

    def runs_on(study, task):  # a task-bound study (figure4) keeps only its tasks
        return task in STUDY_TASKS.get(study, TASKS)

    for study in args.study:
        if not any(runs_on(study, t) for t in tasks):
            raise SystemExit(f"{study} runs only on {', '.join(STUDY_TASKS[study])}; got --tasks {' '.join(tasks)}")

    if args.dry_run:
        for task in tasks:
            for study, variants in chosen.items():
                for variant, extra in variants if runs_on(study, task) else ():
                    print(f"{study} {task} {variant}: {' '.join(overrides_for(args, task, extra))}")
        return 0
    from relara_jax.cli import compose

    card = bu.card_name()
    start = time.perf_counter()
    todo = []
    for task in tasks:
        for study, variants in chosen.items():
            for variant, extra in variants if runs_on(study, task) else ():
                if not args.force and os.path.exists(csv_path(args, study, task, variant)):
                    print(f"[{study}] {task} {variant}: skipped (its CSV exists; --force re-runs it)", flush=True)
                    continue
                overrides = overrides_for(args, task, extra)
                # Hydra's compose is not thread-safe, so every config is composed here, on the main thread.
                config = compose(overrides)
                reused = alias_of(args, study, task, variant, config)
                if reused:
                    print(f"[{study}] {task} {variant}: same config as {reused}; reused, not trained", flush=True)
                    continue
                todo.append((study, task, variant, overrides, config))
    # Compile ahead: while one variant trains, the next `--compile-workers` ones compile.
    ahead = None
    if args.compile_workers > 0:
        jobs = [functools.partial(bu.compile_trainer, item[-1], check_memory=True) for item in todo]
        ahead = bu.CompileAhead(jobs, args.compile_workers)
    failed = []
    try:
        for index, (study, task, variant, overrides, config) in enumerate(todo):
            if args.budget_min is not None and (time.perf_counter() - start) / 60 > args.budget_min:
                print(f"[{study}] budget of {args.budget_min} min reached; the rest is left for the next call",
                      flush=True)
                break
            try:
                prepared = (config, *ahead.get(index)[0]) if ahead is not None else None
                run_variant(args, study, task, variant, overrides, card, prepared=prepared)
            except Exception as error:  # noqa: BLE001 - one variant's failure must not lose the others
                print(f"[{study}] {task} {variant}: FAILED: {type(error).__name__}: {str(error).splitlines()[0]}",
                      flush=True)
                failed.append(f"{study}/{task}/{variant}")
    finally:
        if ahead is not None:
            ahead.close(wait=False)
    if failed:
        print(f"failed variants: {', '.join(failed)}", flush=True)
        return 1
    return 0


if __name__ == "__main__":
    from relara_jax.cli import setup_compilation_cache

    setup_compilation_cache()
    sys.exit(main())
