"""The paper-reproduction studies: one command per study; variants share compiled programs.

    python -m experiments.studies table1  [--tasks ant_far mountain_car] [--seeds 5] [--total-steps 1e6] [--variants relara sac td3 ppo rnd]
    python -m experiments.studies table2  # reward_agent.input = sa vs s
    python -m experiments.studies table3  # reward_agent.active = always / first_half / second_half
    python -m experiments.studies table4  # beta = 0.1 ... 0.5, one vmapped program (seeds x betas) per task
    python -m experiments.studies quirks  # shaping=batch_mean and bootstrap_truncation=false vs the default
    python -m experiments.studies presets --tasks mountain_car ant_far --total-steps 102400  # preset=parallel vs preset=paper
    python -m experiments.studies batch --tasks ant_far mountain_car  # the default preset vs less work per gradient step (docs/performance.md's candidates)
    python -m experiments.studies sweep_preset --tasks ant_far ant_stand  # 32 seeds: the default preset vs preset=sweep at equal wall clock
    python -m experiments.studies alpha    # alpha_lr 3e-3 instead of 1e-4 for the SAC-family agents (not in the paper)
    python -m experiments.studies recipe --total-steps 4e6  # candidate parallel recipes, ReLara and SAC, on the four tuning tasks
    python -m experiments.studies figure4  # mountain_car: the suggested reward over the car position, every chunk
    python -m experiments.studies table2 table3 table4 quirks  # several studies, one compile-ahead queue, task by task

Every variant is composed with `relara_jax.cli.compose` (the same overrides as
`python -m relara_jax.train`), trained once with all its seeds vmapped, and its metric rows
(one per chunk per run) go to `<out>/<study>/<task>__<variant>.csv`, with a sidecar
`<task>__<variant>.json` (card, date, versions, overrides, compile and train seconds).
Variants of one task whose configs differ only in per-run settings (β, shaping, truncation
rule, shaping window, α's learning rate: `relara_jax.config.VARIANT_KEYS`) train as one
program with `variants=[...]` (up to `--max-runs` runs; `--no-merge` turns this off): Table 3's
halves, Table 4's βs and both quirks are one program per task. Each CSV still holds only its
own runs, numbered as if trained alone; its sidecar names the program it shared.

A variant whose CSV exists is skipped unless `--force`, so a study can be continued in a later
session; rows are written to `<name>.csv.partial` while a variant trains and renamed at the end,
so an interrupted variant is re-run from the start. A variant whose composed config equals
another study's variant (`ALIASES`: the R(s, a), "always" and default-quirks columns are Table 1's
ReLara runs) is not trained again; `report.py` reads the other study's CSV, and the config is
compared at run time, so a drifting alias runs instead of being reused. `--budget-min` stops before starting a
variant once that many minutes have passed (compilation included); `--time-limit-min` starts a
program only if its training, estimated from earlier sidecars of the same task and sizes, fits in
what is left, so that a time limit never cuts a program short. `--extra key=value ...` is appended to every
variant's overrides (it wins over the study's own settings). `experiments/report.py` turns the
CSVs into docs/results.md.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import math
import os
import signal
import sys
import time
from typing import Any

from experiments import _bench_util as bu
from relara_jax.conf import presets

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TASKS = ("ant_stand", "ant_speed", "ant_far", "ant_very_far", "walker_keep", "humanoid_keep", "humanoid_stand",
         "mountain_car", "robot_reach", "robot_push")
BETAS = (0.1, 0.2, 0.3, 0.4, 0.5)

# The batch study's candidates: (num_envs, grad_steps, batch size of both agents).
BATCH_CANDIDATES = ((2048, 16, 256), (1024, 6, 256), (1024, 8, 256), (2048, 16, 128))


def batch_variant(num_envs: int, grad_steps: int, batch: int) -> str:
    """The variant name of one batch-study candidate."""
    return f"e{num_envs}_g{grad_steps}_b{batch}"


def batch_sizes(num_envs: int, grad_steps: int, batch: int) -> list[str]:
    """The overrides of one batch-study candidate."""
    return [f"num_envs={num_envs}", f"grad_steps={grad_steps}", f"policy_agent.batch_size={batch}",
            f"reward_agent.batch_size={batch}"]


# The recipe study's candidates (issue "the default command solves the task"): name -> overrides on
# top of the parallel preset, which is `modern_rr24`. Each trains as ReLara (β = 0.2) and as SAC.
# `base` is the parallel preset before the study (2048 envs, 12 gradient steps at batch 1024: 6
# replayed samples per collected transition); `modern` adds what massively parallel off-policy
# trainers use (FastTD3, FastSAC, PQL: a small initial α, 3-step returns, LayerNorm critics,
# normalised observations, staggered starts); the `rr*` candidates raise the replay ratio
# (gradient steps x batch / envs) to 24 and 48; `modern_rr24_alpha1` starts α at 1, as `base` does.
# Each modern candidate names its α, so that a task's own `env.parallel.alpha_init` changes none.
MODERN = ["policy_agent.alpha_init=0.01"]
BASE = ["policy_agent.alpha_init=1.0", "n_step=1", "policy_agent.critic_layer_norm=false",
        "reward_agent.critic_layer_norm=false", "normalize_obs=false", "stagger_starts=false"]
RECIPES: dict[str, list[str]] = {
    "base": BASE + batch_sizes(2048, 12, 1024),
    "modern": MODERN + batch_sizes(2048, 12, 1024),
    "modern_rr24": MODERN,
    "modern_rr48": MODERN + batch_sizes(1024, 12, 4096),
    "modern_rr24_alpha1": ["policy_agent.alpha_init=1.0"],
}
RECIPE_TASKS = ("ant_far", "walker_keep", "humanoid_keep", "mountain_car")  # the tuning tasks; the rest are held out
RECIPE_ALGOS = (("relara", ["beta=0.2"]), ("sac", ["reward_agent=off"]))
# Each tuning task's goal (metric, threshold): a run reaches it at the first chunk whose metric is
# at least the threshold; the recipe issue asks for it in the last 10% of chunks.
RECIPE_GOALS = {"ant_far": ("success_rate", 0.6), "walker_keep": ("episode_return_mean", 150.0),
                "humanoid_keep": ("episode_return_mean", 100.0), "mountain_car": ("success_rate", 0.9)}


# Table 1's time to a threshold: the tuning tasks' goals, and a success rate of 0.6 on the others.
def goal_of(task: str) -> tuple[str, float]:
    """(metric, threshold) of a task for Table 1's time to a threshold."""
    return RECIPE_GOALS.get(task, ("success_rate", 0.6))


def recipe_variant(recipe: str, algo: str) -> str:
    return f"{recipe}__{algo}"


# study -> list of (variant, overrides). `preset` is filled in per variant (the presets study sets its own).
STUDIES: dict[str, list[tuple[str, list[str]]]] = {
    "table1": [("relara", ["beta=0.2"]), ("relara_batch_mean", ["beta=0.2", "shaping=batch_mean"]),
               ("relara_constant", ["beta=0.2", "shaping=constant"]), ("sac", ["reward_agent=off"]),
               ("sac_cleanrl", ["algo=sac_cleanrl"]), ("td3", ["algo=td3"]), ("ppo", ["algo=ppo"]), ("rnd", ["algo=rnd"]),
               ("explors", ["algo=explors"]), ("rosa", ["algo=rosa"])],
    "table2": [("sa", ["beta=0.2", "reward_agent.input=sa"]), ("s", ["beta=0.2", "reward_agent.input=s"])],
    "table3": [(a, ["beta=0.2", f"reward_agent.active={a}"]) for a in ("always", "first_half", "second_half")],
    "table4": [("beta_sweep", ["beta=[" + ",".join(str(b) for b in BETAS) + "]"])],
    "quirks": [
        ("default", ["beta=0.2", "shaping=per_sample", "bootstrap_truncation=true"]),
        ("batch_mean", ["beta=0.2", "shaping=batch_mean", "bootstrap_truncation=true"]),
        ("no_bootstrap", ["beta=0.2", "shaping=per_sample", "bootstrap_truncation=false"]),
    ],
    # chunk_steps=2048 for the paper preset: with a total that is a multiple of 102400 (the parallel
    # preset's chunk) both presets train exactly the same env steps, and a row every 2048 env steps
    # (a few seconds) lets report.py compare the presets at equal wall clock; the chunk size changes no maths.
    "presets": [("parallel", ["beta=0.2", "preset=parallel"]), ("paper", ["beta=0.2", "preset=paper", "chunk_steps=2048"])],
    # Not in the paper: the default preset (2048 envs, 12 gradient steps at batch 1024, 6 samples per
    # collected transition) against the candidates with less work per gradient step that
    # docs/performance.md times ("Choosing the preset before the recipe study"): they scale better over vmapped
    # runs, and replay each transition 1 to 2 times. A candidate is named e{num_envs}_g{grad_steps}_b{batch}.
    "batch": [("default", ["beta=0.2"])] + [(batch_variant(*sizes), ["beta=0.2", *batch_sizes(*sizes)])
                                            for sizes in BATCH_CANDIDATES],
    # Not in the paper: a 32-seed sweep on one GPU, the default preset against preset=sweep (2048 envs,
    # 16 gradient steps at batch 128), which trains about 2.2x the aggregate env steps/s at 32 runs
    # (docs/performance.md). preset=sweep trains STEP_FACTORS x the env steps, so that its curve
    # covers the default's train wall time; report.py compares both at equal env steps and at the
    # default's train wall time.
    "sweep_preset": [("parallel", ["beta=0.2", "preset=parallel"]), ("sweep", ["beta=0.2", "preset=sweep"])],
    # Not in the paper: the default preset makes ~5,950 gradient steps per agent in 1M env steps, in
    # which Adam at alpha_lr 1e-4 can lower alpha only from 1 to about 0.55. Table 1's SAC-family
    # columns against the same runs with a faster alpha (and the paper's reward agent, no entropy term).
    "alpha": [("sac", ["reward_agent=off", "policy_agent.alpha_lr=3e-3"]),
              ("relara", ["beta=0.2", "policy_agent.alpha_lr=3e-3", "reward_agent.alpha_lr=3e-3"]),
              ("relara_ra_no_entropy", ["beta=0.2", "policy_agent.alpha_lr=3e-3", "reward_agent.entropy=off"])],
    "recipe": [(recipe_variant(recipe, algo), extra + overrides) for recipe, overrides in RECIPES.items()
               for algo, extra in RECIPE_ALGOS],
    # Figure 4: chunks of 10 iterations, so the suggestion field is recorded at 50 stages of 1M steps.
    "figure4": [("relara", ["beta=0.2", "chunk_steps=20480"])],
}
# Studies that only make sense on some tasks (the default of --tasks for them).
STUDY_TASKS = {"figure4": ("mountain_car",), "recipe": RECIPE_TASKS}
# Seeds per variant when --seeds is not given, and the studies whose seeds default to other than that
# (a sweep study is about many vmapped runs).
DEFAULT_SEEDS = 5
STUDY_SEEDS = {"sweep_preset": 32}
# (study, variant) -> its env steps per run as a multiple of --total-steps.
STEP_FACTORS = {("sweep_preset", "sweep"): 2.4}
# (study, variant) -> (study, variant) whose runs it reuses when both compose to the same config.
ALIASES = {("table2", "sa"): ("table1", "relara"), ("table3", "always"): ("table1", "relara"),
           ("quirks", "default"): ("table1", "relara"), ("batch", "default"): ("table1", "relara")}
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
           "collected_suggestion_mean", "collected_suggestion_std",
           # the reward agent's critic: its slope in its own action r_S, and in the policy agent's action
           "reward_agent/critic_slope_suggestion", "reward_agent/critic_slope_action")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", nargs="+", choices=sorted(STUDIES), help="one or more studies, trained task by task")
    p.add_argument("--tasks", nargs="+", default=None, choices=TASKS,
                   help="default: every task (a study bound to some tasks, figure4, keeps only those)")
    p.add_argument("--seeds", type=int, default=None,
                   help=f"seeds 0..N-1, vmapped in one program (default: {DEFAULT_SEEDS}; "
                        + "; ".join(f"{n} for {study}" for study, n in STUDY_SEEDS.items()) + ")")
    p.add_argument("--total-steps", type=float, default=None,
                   help="env steps per run (default: each task's budget under the preset, as the train command has it)")
    p.add_argument("--preset", default="parallel", choices=presets(),
                   help="preset of every variant (the presets study runs both)")
    p.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE", help="overrides appended to every variant")
    p.add_argument("--variants", nargs="*", default=None, help="only these variants of the study")
    p.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    p.add_argument("--force", action="store_true", help="re-run variants whose CSV exists")
    p.add_argument("--budget-min", type=float, default=None, help="start no variant after this many minutes, counted from the start of the script (compilation included: the first program compiles before anything trains)")
    p.add_argument("--time-limit-min", type=float, default=None,
                   help="train a program only if its estimated training time fits in what is left of this many "
                        "minutes (counted from the start); the estimate scales the slowest earlier run of the same "
                        "task and sizes found under --out by env steps; a program with none starts anyway, and one "
                        "still training at the limit stops at the end of its chunk, keeping the chunks it trained")
    p.add_argument("--dry-run", action="store_true", help="print the overrides of each variant and stop")
    p.add_argument("--max-runs", type=int, default=64,
                   help="most runs in one merged program (variants differing only in beta, shaping, truncation rule, "
                        "shaping window or alpha_lr share one)")
    p.add_argument("--no-merge", dest="merge", action="store_false", help="one program per variant")
    p.add_argument("--compile-workers", type=int, default=3,
                   help="variants compiled ahead in threads while one trains (0: compile each when it starts)")
    return p.parse_args(argv)


def overrides_for(args, task: str, variant_overrides: list[str], study: str | None = None,
                  variant: str | None = None) -> list[str]:
    """The overrides of one variant on one task: its own, then the seeds, env steps and logging
    settings of the command (the seeds and the env-steps multiple of `study`/`variant`, when
    given: `STUDY_SEEDS`, `STEP_FACTORS`), then `--extra`."""
    seeds = args.seeds if args.seeds is not None else STUDY_SEEDS.get(study, DEFAULT_SEEDS)
    has_preset = any(o.startswith("preset=") for o in variant_overrides)
    base = [f"env={task}"]
    if not has_preset:
        base.append(f"preset={args.preset}")
    base += variant_overrides
    factor = STEP_FACTORS.get((study, variant), 1.0)
    steps = []
    if args.total_steps is not None or factor != 1.0:
        total = args.total_steps
        if total is None:  # the task's budget under the command's preset (the one a factor scales)
            from relara_jax.cli import compose

            total = compose([f"env={task}", f"preset={args.preset}", *args.extra]).total_steps
        steps = [f"total_steps={int(total * factor)}"]
    base += ["seed=[" + ",".join(str(s) for s in range(seeds)) + "]", *steps, "progress=false", "tensorboard=false"]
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

    from relara_jax.checkpoint import actors_of

    @jax.jit
    def probe(state):
        params = actors_of(state)["reward_agent"]  # with the observation statistics where normalised
        num_runs = jax.tree.leaves(params)[0].shape[0]
        keys = jax.random.split(jax.random.key(12345), num_runs)
        return jax.vmap(one_run)(params, keys)

    return probe


@dataclasses.dataclass
class Item:
    """One study variant on one task; `indices` are its variants in the program it trains in."""

    study: str
    task: str
    variant: str
    overrides: list[str]
    config: Any
    indices: list[int] = dataclasses.field(default_factory=list)

    @property
    def name(self) -> str:
        return f"{self.study}/{self.task}/{self.variant}"


def plan_programs(items: list[Item], max_runs: int) -> list[tuple[Any, list[Item]]]:
    """Packs the items into compiled programs: items whose configs differ only in the
    settings of `VARIANT_KEYS` (β, shaping, truncation rule, shaping window, α learning rate)
    share one program with `variants`, up to `max_runs` runs; figure4 trains alone (its probe
    reads every run). A program of one item trains the item's own config, unchanged."""
    groups: dict[Any, list[tuple[Item, tuple]]] = {}
    programs: list[tuple[Any, list[Item]]] = []
    for item in items:
        if item.study == "figure4":
            programs.append((item.config, [item]))
            continue
        program, variants = item.config.split_variants()
        groups.setdefault(program, []).append((item, variants))

    for program, members in groups.items():
        seeds = len(program.seeds)
        packs: list[list[tuple[Item, tuple]]] = [[]]
        for member in members:
            unique = {v for _, vs in packs[-1] for v in vs} | set(member[1])
            if packs[-1] and seeds * len(unique) > max_runs:
                packs.append([])
            packs[-1].append(member)
        for pack in packs:
            if len(pack) == 1:
                item, variants = pack[0]
                item.indices = list(range(len(variants)))
                programs.append((item.config, [item]))
                continue
            unique: list[tuple] = []
            for _, variants in pack:
                unique += [v for v in variants if v not in unique]
            merged = program.replace(variants=tuple(unique))
            for item, variants in pack:
                item.indices = [unique.index(v) for v in variants]
                for index, beta in zip(item.indices, item.config.betas, strict=True):
                    if merged.variant_config(index) != dataclasses.replace(item.config, betas=(beta,)):
                        raise AssertionError(f"{item.name}: variant {index} of the merged program is not its config")
            programs.append((merged, [item for item, _ in pack]))
    order = {id(item): i for i, item in enumerate(items)}
    return sorted(programs, key=lambda p: min(order[id(i)] for i in p[1]))


def programs_for(args, items: list[Item]) -> list[tuple[Any, list[Item]]]:
    """`plan_programs` under the command's `--max-runs`, or one program per item with `--no-merge`."""
    return plan_programs(items, args.max_runs) if args.merge else [(it.config, [it]) for it in items]


def item_rows(config, item: Item, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The item's rows of a (possibly merged) program, renumbered as if it had trained alone:
    run = seed position x the item's variant count + its variant position."""
    if not config.variants:
        return rows
    position = {index: k for k, index in enumerate(item.indices)}
    out = []
    for row in rows:
        k = position.get(config.run_variant(row["run"]))
        if k is None:
            continue
        seed_pos = row["run"] // len(config.variants)
        out.append({**row, "run": seed_pos * len(item.indices) + k})
    return out


def run_program(args, config, items: list[Item], card: str, prepared=None,
                should_stop=None) -> list[dict[str, Any]]:
    """Trains one program (`prepared`: `_bench_util.compile_trainer(config)`'s result, compiled
    ahead) and writes each item's CSV and sidecar. When `should_stop()` turns true the program
    stops at the end of its chunk, and its CSV and sidecar keep the chunks it trained (the sidecar
    says where it stopped)."""
    import numpy as np

    from relara_jax import runner
    from relara_jax.algos import make_train

    paths = [csv_path(args, it.study, it.task, it.variant) for it in items]
    for path in paths:
        os.makedirs(os.path.dirname(path), exist_ok=True)
    trainer, compiled, compile_s = prepared if prepared is not None else (None, None, None)
    probe, field_rows = None, []
    if items[0].study == "figure4":
        trainer = trainer or make_train(config)
        probe = make_field_probe(trainer)
    date = bu.utc_now()
    handles = [open(path + ".partial", "w", newline="") for path in paths]
    writers = [csv.DictWriter(h, fieldnames=COLUMNS, extrasaction="ignore") for h in handles]
    for writer in writers:
        writer.writeheader()

    def stamp(row, item, compile_seconds):
        return {**{k: _clean(v) for k, v in row.items()}, "variant": item.variant, "task": item.task,
                "compile_s": compile_seconds, "preset": item.config.preset, "card": card, "date": date}

    def on_chunk(_index, state, rows):
        for item, writer, handle in zip(items, writers, handles, strict=True):
            for row in item_rows(config, item, rows):
                writer.writerow(stamp(row, item, ""))
            handle.flush()
        if probe is not None:
            field = {k: np.asarray(v) for k, v in probe(state).items()}
            item = items[0]
            for row in rows:
                for p, position in enumerate(FIELD_POSITIONS):
                    field_rows.append({"variant": item.variant, "task": item.task, "run": row["run"], "seed": row["seed"],
                                       "beta": row["beta"], "chunk": row["chunk"], "env_steps": row["env_steps"],
                                       "position": position,
                                       **{k: round(float(field[k][row["run"], p]), 5) for k in ("mode", "mean", "q10", "q90")}})

    t0 = time.perf_counter()
    try:
        result = runner.train(config, write=False, on_chunk=on_chunk, trainer=trainer, compiled=compiled,
                              compile_seconds=compile_s, should_stop=should_stop)
    finally:
        for handle in handles:
            handle.close()
    total_s = time.perf_counter() - t0
    program = None
    if config.variants:
        program = {"num_runs": config.num_runs, "variants": config.variant_labels,
                   "items": [it.name for it in items]}
    metas = []
    done_steps = result.chunks_done * config.chunk_steps
    for item, path in zip(items, paths, strict=True):
        rows = item_rows(config, item, result.rows)
        with open(path + ".partial", "w", newline="") as f:  # final file: the compile time filled in
            w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
            w.writeheader()
            w.writerows(stamp(row, item, round(result.compile_seconds, 2)) for row in rows)
        meta = {
            "study": item.study, "task": item.task, "variant": item.variant, "overrides": item.overrides, "card": card,
            "date": date, "versions": bu.versions(), "compile_s": result.compile_seconds,
            "train_s": result.train_seconds, "total_s": total_s, "num_runs": item.config.num_runs,
            "trained_steps": done_steps,
            "command": args.command,
            **({"stopped": {"env_steps": done_steps, "of": config.trained_steps}} if result.stopped else {}),
            "config": item.config.to_dict(),
            # a merged program: its runs, variants and items (the train seconds are the program's)
            **({"program": program} if program else {}),
        }
        stem = path[: -len(".csv")]
        with open(stem + ".json", "w") as f:
            json.dump(meta, f, indent=2, sort_keys=True, default=str)
        if field_rows:
            with open(stem + ".field.csv", "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=FIELD_COLUMNS)
                w.writeheader()
                w.writerows(field_rows)
        os.replace(path + ".partial", path)
        metas.append(meta)

        last = [r for r in rows if r["chunk"] == result.chunks_done - 1]
        finals = [r["episode_return_mean"] for r in last if r["episode_return_mean"] == r["episode_return_mean"]]
        final = sum(finals) / len(finals) if finals else float("nan")
        rate = last[0]["steps_per_s"] if last else float("nan")
        shared = f" (in one program of {config.num_runs} runs)" if program else ""
        steps = f"{done_steps} of {config.trained_steps} steps (stopped)" if result.stopped else f"{done_steps} steps"
        print(f"[{item.study}] {item.task} {item.variant}: {item.config.num_runs} runs x {steps}"
              f"{shared}, {bu.fmt_rate(rate)} steps/s per run ({bu.fmt_rate(rate * config.num_runs)} aggregate), "
              f"compile {result.compile_seconds:.1f} s, train {result.train_seconds:.1f} s, "
              f"final return {final:.3g} -> {path}", flush=True)
    return metas


def speed_key(config: dict) -> tuple:
    """What sets a program's training seconds per run and env step: the task, the algorithm and
    the sizes (the per-run settings of `variants` do not)."""
    ra = config["reward_agent"]
    # sidecars written before the baselines existed have no `algo`: they are ReLara or SAC
    return (config["env"], config.get("algo", "relara"), config["num_envs"], config["grad_steps"],
            config["policy_agent"]["batch_size"], (ra["batch_size"], ra.get("input", "sa")) if ra["enabled"] else None)


def measured_speeds(out: str) -> dict[tuple, float]:
    """speed_key -> the slowest training seconds per run and env step among the sidecars under
    `out` (a merged program's sidecar counts the program's runs, which its train seconds cover)."""
    import glob

    speeds: dict[tuple, float] = {}
    for path in glob.glob(os.path.join(out, "*", "*__*.json")):
        with open(path) as f:
            meta = json.load(f)
        if "reused" in meta:  # trained nothing (`record_reuse`)
            continue
        seconds = meta["train_s"] / (bu.program_runs(meta) * meta["trained_steps"])
        key = speed_key(meta["config"])
        speeds[key] = max(speeds.get(key, 0.0), seconds)
    return speeds


def estimated_train_s(speeds: dict[tuple, float], config) -> float | None:
    """A program's training seconds from `measured_speeds`, linear in its runs x env steps (an upper
    bound when it has more runs than the measured one: vmapped runs share the card better); None
    when nothing like it was measured."""
    rate = speeds.get(speed_key(config.to_dict()))
    return None if rate is None else rate * config.num_runs * config.trained_steps


def alias_of(args, study: str, task: str, variant: str, config) -> str | None:
    """The other study's CSV this variant reuses: same composed config, and that CSV exists."""
    from relara_jax.cli import compose

    target = ALIASES.get((study, variant))
    if target is None or not os.path.exists(csv_path(args, target[0], task, target[1])):
        return None
    other = overrides_for(args, task, dict(STUDIES[target[0]])[target[1]], *target)
    return csv_path(args, target[0], task, target[1]) if compose(other) == config else None


def record_reuse(args, item, target: tuple[str, str]) -> None:
    """The sidecar of a variant that trains nothing because its config is `target`'s (a study and
    variant whose CSV holds its runs): no CSV, and `reused` naming the runs, so that the report
    fills the variant's cells from exactly those."""
    path = csv_path(args, item.study, item.task, item.variant)[: -len(".csv")] + ".json"
    os.makedirs(os.path.dirname(path), exist_ok=True)
    meta = {"study": item.study, "task": item.task, "variant": item.variant, "overrides": item.overrides,
            "reused": "/".join(target), "date": bu.utc_now(),
            "command": args.command, "config": item.config.to_dict()}
    with open(path, "w") as f:
        json.dump(meta, f, indent=2, sort_keys=True, default=str)


def main(argv=None) -> int:
    args = parse_args(argv)
    # the command as run, for the sidecars (paths outside the repository shown as <dir>/...)
    args.command = bu.display_command("experiments/studies.py", sys.argv[1:] if argv is None else argv, ROOT)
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

    from relara_jax.cli import compose

    if args.dry_run:  # the overrides of every variant, then the programs they pack into
        items = []
        for task in tasks:
            for study, variants in chosen.items():
                for variant, extra in variants if runs_on(study, task) else ():
                    overrides = overrides_for(args, task, extra, study, variant)
                    print(f"{study} {task} {variant}: {' '.join(overrides)}")
                    items.append(Item(study, task, variant, overrides, compose(overrides)))
        for config, group in programs_for(args, items):
            print(f"program of {config.num_runs} runs: {', '.join(it.name for it in group)}")
        return 0

    card = bu.card_name()
    start = time.perf_counter()
    todo: list[Item] = []
    for task in tasks:
        for study, variants in chosen.items():
            for variant, extra in variants if runs_on(study, task) else ():
                if not args.force and os.path.exists(csv_path(args, study, task, variant)):
                    print(f"[{study}] {task} {variant}: skipped (its CSV exists; --force re-runs it)", flush=True)
                    continue
                overrides = overrides_for(args, task, extra, study, variant)
                # Hydra's compose is not thread-safe, so every config is composed here, on the main thread.
                config = compose(overrides)
                reused = alias_of(args, study, task, variant, config)
                if reused:
                    print(f"[{study}] {task} {variant}: same config as {reused}; reused, not trained", flush=True)
                    record_reuse(args, Item(study, task, variant, overrides, config), ALIASES[(study, variant)])
                    continue
                todo.append(Item(study, task, variant, overrides, config))
    programs = programs_for(args, todo)
    for config, items in programs:
        if len(items) > 1:
            print(f"one program of {config.num_runs} runs for {', '.join(it.name for it in items)}", flush=True)
    # Compile ahead: while one program trains, the next `--compile-workers` ones compile.
    ahead = None
    if args.compile_workers > 0:
        jobs = [functools.partial(bu.compile_trainer, config, check_memory=True) for config, _ in programs]
        ahead = bu.CompileAhead(jobs, args.compile_workers)
    failed, speeds = [], measured_speeds(args.out) if args.time_limit_min is not None else {}
    deadline = None if args.time_limit_min is None else start + 60 * args.time_limit_min
    from relara_jax import runner
    from relara_jax.cli import INTERRUPTED

    signal_stop = runner.StopOnSignal()

    def should_stop() -> bool:
        return signal_stop() or (deadline is not None and time.perf_counter() > deadline)

    try:
        with signal_stop:
            failed = run_programs(args, programs, ahead, card, start, speeds, should_stop)
    except runner.Interrupted:
        print("stopped at once by a second signal: the program in training kept its rows so far in its "
              "`.csv.partial` file; nothing else was lost", file=sys.stderr, flush=True)
        return INTERRUPTED
    finally:
        if ahead is not None:
            ahead.close(wait=False)
    if signal_stop():
        print(f"stopped by {signal.Signals(signal_stop.received).name}: the programs not yet started were left "
              "for the next call", file=sys.stderr, flush=True)
        return INTERRUPTED
    if failed:
        print(f"failed variants: {', '.join(failed)}", flush=True)
        return 1
    return 0


def run_programs(args, programs, ahead, card, start, speeds, should_stop) -> list[str]:
    """Trains each program in turn, until `should_stop()`; returns the names of the items that failed."""
    failed: list[str] = []
    for index, (config, items) in enumerate(programs):
        names = ", ".join(it.name for it in items)
        if args.budget_min is not None and (time.perf_counter() - start) / 60 > args.budget_min:
            print(f"budget of {args.budget_min} min reached before {names}; the rest is left for the next call",
                  flush=True)
            break
        if should_stop():
            print(f"{names}: not started: stopped (signal or --time-limit-min); left for the next call", flush=True)
            continue
        try:
            prepared = ahead.get(index)[0] if ahead is not None else None
            estimate = estimated_train_s(speeds, config)
            left = None if args.time_limit_min is None else 60 * args.time_limit_min - (time.perf_counter() - start)
            if left is not None and estimate is not None and estimate > left:
                print(f"{names}: not started: its training is estimated at {estimate:.0f} s and {left:.0f} s "
                      "are left of --time-limit-min; left for the next call", flush=True)
                continue
            run_program(args, config, items, card, prepared=prepared, should_stop=should_stop)
        except Exception as error:  # noqa: BLE001 - one program's failure must not lose the others
            print(f"{names}: FAILED: {type(error).__name__}: {str(error).splitlines()[0]}", flush=True)
            failed += [it.name for it in items]
    return failed


if __name__ == "__main__":
    from relara_jax.cli import setup_compilation_cache

    setup_compilation_cache()
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # A compile thread still running when the interpreter tears down aborts the process from
    # C++ ("terminate called ..."): every row is written by now, so leave without the teardown.
    os._exit(code)
