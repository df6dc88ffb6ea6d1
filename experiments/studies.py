"""The paper-reproduction studies: one command per study, one compiled program per variant.

    python experiments/studies.py table1  [--tasks ant_far mountain_car] [--seeds 5] [--total-steps 1e6] [--variants relara sac td3 ppo rnd]
    python experiments/studies.py table2  # reward_agent.input = sa vs s
    python experiments/studies.py table3  # reward_agent.active = always / first_half / second_half
    python experiments/studies.py table4  # beta = 0.1 ... 0.5, one vmapped program (seeds x betas) per task
    python experiments/studies.py quirks  # shaping=batch_mean and bootstrap_truncation=false vs the default
    python experiments/studies.py presets --tasks mountain_car ant_far --total-steps 102400  # preset=parallel vs preset=paper

Every variant is composed with `relara_jax.cli.compose` (the same overrides as
`python -m relara_jax.train`), trained once with all its seeds vmapped, and its metric rows
(one per chunk per run) go to `<out>/<study>/<task>__<variant>.csv`, with a sidecar
`<task>__<variant>.json` (card, date, versions, overrides, compile and train seconds).

A variant whose CSV exists is skipped unless `--force`, so a study can be continued in a later
session; rows are written to `<name>.csv.partial` while a variant trains and renamed at the end,
so an interrupted variant is re-run from the start. `--budget-min` stops before starting a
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
}

COLUMNS = ("variant", "task", "run", "seed", "beta", "chunk", "env_steps", "wall_time", "steps_per_s",
           "aggregate_steps_per_s", "episode_return_mean", "episode_return_std", "success_rate", "episodes",
           "episode_length_mean", "env_reward_per_step", "compile_s",
           "preset", "card", "date")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", choices=sorted(STUDIES))
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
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


def run_variant(args, study: str, task: str, variant: str, overrides: list[str], card: str,
                prepared=None) -> dict[str, Any] | None:
    """Trains one variant; `prepared` is (config, *`_bench_util.compile_trainer(config)`), compiled ahead."""
    from relara_jax import runner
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
    date = bu.utc_now()
    partial = path + ".partial"
    handle = open(partial, "w", newline="")
    writer = csv.DictWriter(handle, fieldnames=COLUMNS, extrasaction="ignore")
    writer.writeheader()

    def on_chunk(_index, _state, rows):
        for row in rows:
            writer.writerow({**{k: _clean(v) for k, v in row.items()}, "variant": variant, "task": task,
                             "compile_s": "", "preset": config.preset, "card": card, "date": date})
        handle.flush()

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


def main(argv=None) -> int:
    args = parse_args(argv)
    variants = STUDIES[args.study]
    if args.variants:
        unknown = sorted(set(args.variants) - {v for v, _ in variants})
        if unknown:
            raise SystemExit(f"unknown variant(s) {unknown} for {args.study}; valid: {[v for v, _ in variants]}")
        variants = [(v, o) for v, o in variants if v in args.variants]
    if args.dry_run:
        for task in args.tasks:
            for variant, extra in variants:
                print(f"{task} {variant}: {' '.join(overrides_for(args, task, extra))}")
        return 0
    from relara_jax.cli import compose

    card = bu.card_name()
    start = time.perf_counter()
    todo = [(task, variant, overrides_for(args, task, extra)) for task in args.tasks for variant, extra in variants]
    if not args.force:
        for task, variant, _ in todo:
            if os.path.exists(csv_path(args, args.study, task, variant)):
                print(f"[{args.study}] {task} {variant}: skipped (its CSV exists; --force re-runs it)", flush=True)
        todo = [t for t in todo if args.force or not os.path.exists(csv_path(args, args.study, *t[:2]))]
    # Compile ahead: while one variant trains, the next `--compile-workers` ones compile. Hydra's
    # compose is not thread-safe, so every config is composed here, on the main thread.
    configs = [compose(overrides) for _, _, overrides in todo]
    ahead = None
    if args.compile_workers > 0:
        jobs = [functools.partial(bu.compile_trainer, config, check_memory=True) for config in configs]
        ahead = bu.CompileAhead(jobs, args.compile_workers)
    try:
        for index, (task, variant, overrides) in enumerate(todo):
            if args.budget_min is not None and (time.perf_counter() - start) / 60 > args.budget_min:
                print(f"[{args.study}] budget of {args.budget_min} min reached; the rest is left for the next call",
                      flush=True)
                return 0
            prepared = (configs[index], *ahead.get(index)[0]) if ahead is not None else None
            run_variant(args, args.study, task, variant, overrides, card, prepared=prepared)
    finally:
        if ahead is not None:
            ahead.close(wait=False)
    return 0


if __name__ == "__main__":
    from relara_jax.cli import setup_compilation_cache

    setup_compilation_cache()
    sys.exit(main())
