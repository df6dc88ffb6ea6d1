"""Trainer speed on one GPU: the default preset, its physics/learning split, compile time,
vmapped runs, `preset=paper`, and the grid that chose the default preset (each grid point at
the `--grid-runs` vmapped run counts, so a candidate preset's one-run speed and its scaling come
from the same run).

    python -m experiments.bench_train --json <dir>/bench_train.json

Physics is timed first; then every program compiles in `--compile-workers` threads, and the
timing starts when all are compiled (`--overlap` times while later ones compile: faster, noisier).
Every figure is measured in this one run, next to its baseline (raw physics steps/s at the
same batch, one run vs many). Timed chunks are warmed up (the first chunk pays for the
compile and the burn-in) and the median of `--repeats` chunks is reported. Writes the section
of docs/performance.md that `--section` names (default `train`).

`--xla-options 'NAME=VALUE ...'` (repeatable) times the default preset's programs compiled with
other XLA options, per compile (`Lowered.compile(compiler_options=)`), beside the same programs
with XLA's defaults in the same process: for example

    python -m experiments.bench_train --runs 1,32 --paper-runs '' --grid '' --precisions '' \
        --xla-options 'xla_gpu_enable_triton_gemm=false' --section train-xla
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time

from experiments import _bench_util as bu

DEFAULT_GRID = "512:8:512,1024:8:1024,1024:16:1024,2048:16:1024,2048:32:1024,4096:32:2048"


def _names(text):
    """A comma-separated argument as a list, empty items dropped ("" is the empty list)."""
    return [x for x in text.split(",") if x]


def _counts(text):
    return [int(x) for x in _names(text)]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="ant_far")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--runs", type=_counts, default="1,8,32", help="vmapped run counts for the default preset")
    p.add_argument("--paper-runs", type=_counts, default="1,32", help="vmapped run counts for preset=paper")
    p.add_argument("--grid", type=_names, default=None,
                   help=f"num_envs:grad_steps:batch candidates for the default preset (default {DEFAULT_GRID}; "
                        "none with --quick unless given)")
    p.add_argument("--grid-runs", type=_counts, default="1",
                   help="vmapped run counts at which every grid point is timed (comma-separated, e.g. 1,32)")
    p.add_argument("--precisions", type=_names, default="tensorfloat32", help="extra matmul precisions to time (comma-separated)")
    p.add_argument("--dtypes", type=_names, default="", help="compute dtypes to time besides float32 (comma-separated: bfloat16)")
    p.add_argument("--xla-options", action="append", default=[], metavar="'NAME=VALUE ...'",
                   help="a set of XLA compile options (space-separated) to time the default preset with, at 1 run "
                        "and at the largest --runs, beside the same programs with XLA's defaults; repeat for more sets")
    p.add_argument("--section", default="train", help="the section of --doc to write (another name keeps the train section)")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke test")
    p.add_argument("--time-budget", type=float, default=480.0)
    p.add_argument("--json", default=None)
    p.add_argument("--doc", default=os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "performance.md"))
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--compile-workers", type=int, default=4, help="programs compiled at once in threads")
    p.add_argument("--overlap", action="store_true",
                   help="time earlier programs while later ones compile (faster; perturbs the timings)")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    import jax

    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)

    from relara_jax.algos import run_keys
    from relara_jax.cli import compose

    option_sets = []  # (text, options); a malformed or misspelt set fails here, before any trainer compiles
    try:
        for text in args.xla_options:
            options = bu.parse_compiler_options(text)
            bu.check_compiler_options(options)
            option_sets.append((text.strip(), options))
    except ValueError as error:
        raise SystemExit(f"error: --xla-options: {error}") from None
    start = time.perf_counter()
    results: dict = {"env": args.env, "card": bu.card_name(), "date": bu.utc_now(), "configs": []}

    def over_budget():
        return time.perf_counter() - start > args.time_budget

    def config_for(preset, runs, sizes=None, **overrides):
        """The composed config; `sizes` (a grid point's) are applied after the tiny sizes of --quick."""
        items = [f"env={args.env}", f"preset={preset}", "progress=false", "tensorboard=false", f"seed={list(range(runs))}"]
        for key, value in overrides.items():
            items.append(f"{key}={value}")
        if args.quick:
            items += bu.QUICK_SIZES
        items += [f"{key}={value}" for key, value in (sizes or {}).items()]
        return compose(items)

    plan: list[tuple[str, object, dict]] = []  # (label, config, XLA options) in timing order, compiled ahead
    ahead = None  # the CompileAhead of the plan, made once the plan is complete

    def plan_trainer(label, config, options=None):
        plan.append((label, config, options or {}))

    def time_trainer(index):
        """The compiled chunk of plan[index]: one warm-up chunk, then the median of `repeats` chunks."""
        label, config, options = plan[index]
        entry = {"label": label, "num_envs": config.num_envs, "grad_steps": config.grad_steps,
                 "batch": config.policy_agent.batch_size, "runs": config.num_runs,
                 "reward_agent": config.reward_agent.enabled, "matmul_precision": config.matmul_precision,
                 "compute_dtype": config.compute_dtype, "xla_options": options}
        if over_budget():
            entry["error"] = "skipped: time budget"
            results["configs"].append(entry)
            return entry
        try:
            (trainer, compiled, compile_s), _ = ahead.get(index)
            entry["compile_s"] = compile_s
            state = trainer.init(*run_keys(config))
            timing, _ = bu.time_calls(lambda s, *_: compiled(s), state, warmup=1, repeats=args.repeats, carry=True)
            chunk_s = timing.median_s
            entry["chunk_s"] = chunk_s
            entry["iteration_ms"] = chunk_s / config.iterations_per_chunk * 1e3
            entry["steps_per_s_per_run"] = config.chunk_steps / chunk_s
            entry["aggregate_steps_per_s"] = config.chunk_steps * config.num_runs / chunk_s
            entry["samples_per_transition"] = config.grad_steps * config.policy_agent.batch_size / config.num_envs
            del state
        except Exception as error:  # one failing configuration must not end the benchmark
            entry["error"] = bu.error_text(error)
        bu.record_row(results, entry, args.json, key="configs")  # partial results survive a killed run
        return entry

    # The plan, in timing order. Every program is compiled ahead in `--compile-workers` threads.
    def n_runs(runs):
        return "1 run" if runs == 1 else f"{runs} runs"

    def grid_label(point, runs):
        """A grid point's label: `grid E:G:B` for one run (as earlier tables have it), else with its runs."""
        return f"grid {point}" if runs == 1 else f"grid {point}, {n_runs(runs)}"

    def parallel_label(runs):
        """The label of the float32 default-preset program of `runs` vmapped runs."""
        return f"parallel, {n_runs(runs)}"

    def option_label(runs, text):
        """The label of that program compiled with the XLA option set `text`."""
        return f"{parallel_label(runs)}, XLA {text}"

    # 1. THE DEFAULT PRESET: one run, collection alone, SAC alone (physics alone is timed below)
    default = config_for("parallel", 1)
    results["default"] = {"num_envs": default.num_envs, "grad_steps": default.grad_steps,
                          "batch": default.policy_agent.batch_size}
    plan_trainer(parallel_label(1), default)
    plan_trainer("parallel, 1 run, collection only (no updates)",
                 config_for("parallel", 1, **{"policy_agent.burn_in": 10**9, "reward_agent.burn_in": 10**9}))
    plan_trainer("parallel, 1 run, reward_agent=off (SAC)", config_for("parallel", 1, reward_agent="off"))
    # 2. VMAPPED RUNS of the default preset
    for runs in [r for r in args.runs if r != 1]:
        plan_trainer(parallel_label(runs), config_for("parallel", runs))
    # 2b. MATMUL PRECISION: the same programs with other float32 matmul precisions
    for precision in args.precisions:
        for runs in sorted({1, max(args.runs)}):
            plan_trainer(f"{parallel_label(runs)}, matmul_precision={precision}",
                         config_for("parallel", runs, matmul_precision=precision))
    # 2c. COMPUTE DTYPE: the same programs with the networks' activations in another dtype,
    # each reported against the float32 program of the same runs (runs, dtype, label, baseline's label)
    dtype_pairs = []
    for dtype in args.dtypes:
        for runs in sorted({1, max(args.runs)}):
            label = f"{parallel_label(runs)}, compute_dtype={dtype}"
            plan_trainer(label, config_for("parallel", runs, compute_dtype=dtype))
            dtype_pairs.append((runs, dtype, label, parallel_label(runs)))
    # 2d. XLA OPTIONS: the same float32 programs compiled with other XLA options
    option_rows = []  # (runs, option text, label, the label of the same runs with XLA's defaults)
    for text, options in option_sets:
        for runs in sorted({1, max(args.runs)}):
            label = option_label(runs, text)
            plan_trainer(label, config_for("parallel", runs), options)
            option_rows.append((runs, text, label, parallel_label(runs)))
    # 3. PRESET=PAPER: one env, one update per env step (burn-in shortened for timing only)
    paper_overrides = {"chunk_steps": 40 if args.quick else 2000, "policy_agent.burn_in": 100, "reward_agent.burn_in": 50}
    for runs in args.paper_runs:
        plan_trainer(f"paper, {n_runs(runs)}", config_for("paper", runs, **paper_overrides))
    # 4. THE GRID that chose the default preset, each point at every --grid-runs count
    grid_points = args.grid if args.grid is not None else ([] if args.quick else _names(DEFAULT_GRID))
    for item in grid_points:
        num_envs, grad_steps, batch = (int(x) for x in item.split(":"))
        sizes = {"num_envs": num_envs, "grad_steps": grad_steps, "chunk_steps": num_envs * (4 if args.quick else 50),
                 "policy_agent.batch_size": batch, "reward_agent.batch_size": batch}
        for runs in args.grid_runs:
            plan_trainer(grid_label(item, runs), config_for("parallel", runs, sizes=sizes))

    # Physics first, on a quiet machine; then every trainer compiles in the pool, and (unless
    # --overlap) the timing starts once all compiles are done, so no compile (host load, GPU
    # autotuning) runs beside a timed chunk. With --overlap, later programs compile while
    # earlier ones are timed: faster, but the timings are perturbed (measured: raw physics
    # 3.33 ms per step beside compiles against 2.04 ms alone, H200).
    physics = bu.time_training_physics(args.env, default.num_envs, 10 if args.quick else 100, args.repeats)
    results["physics_same_batch"] = physics
    print(json.dumps({"physics": physics}), flush=True)
    time_trainer_entries = []
    ahead = bu.CompileAhead([functools.partial(bu.compile_trainer, config, compiler_options=options)
                             for _, config, options in plan], args.compile_workers)
    if not args.overlap:
        ahead.prefetch(len(plan))
        ahead.wait_all()
        results["compile_wall_s"] = time.perf_counter() - start
    for index in range(len(plan)):
        time_trainer_entries.append(time_trainer(index))
    ahead.close(wait=False)
    full, collect_only, sac = time_trainer_entries[:3]
    results["elapsed_s"] = time.perf_counter() - start

    # REPORT
    rows = []
    for e in results["configs"]:
        rows.append([e["label"], e["num_envs"], e["grad_steps"], e["batch"], e["runs"],
                     f"{e['samples_per_transition']:.1f}" if "samples_per_transition" in e else "–",
                     f"{e['iteration_ms']:.2f}" if "iteration_ms" in e else "–",
                     bu.fmt_rate(e.get("steps_per_s_per_run")), bu.fmt_rate(e.get("aggregate_steps_per_s")),
                     f"{e['compile_s']:.1f}" if "compile_s" in e else "–", e.get("error", "")])
    table = bu.markdown_table(
        ["config", "num_envs", "grad_steps", "batch", "runs", "samples/transition", "ms/iteration",
         "env steps/s per run", "aggregate env steps/s", "compile s", "note"], rows)
    split = ""
    if "iteration_ms" in full and "iteration_ms" in collect_only:
        it, col, phys = full["iteration_ms"], collect_only["iteration_ms"], physics["ms_per_step"]
        split = (
            f"Split of one default-preset iteration ({default.num_envs} envs, {default.grad_steps} gradient steps of each "
            f"agent at batch {default.policy_agent.batch_size}): {it:.2f} ms in all; raw physics {phys:.2f} ms "
            f"({100 * phys / it:.0f}%); collection without updates (physics, wrappers, policy sampling, buffer "
            f"inserts) {col:.2f} ms ({100 * col / it:.0f}%); the updates of both agents {it - col:.2f} ms "
            f"({100 * (it - col) / it:.0f}%)."
        )
        if "iteration_ms" in sac:
            split += f" Without a reward agent (SAC) the iteration takes {sac['iteration_ms']:.2f} ms."
    one = full.get("aggregate_steps_per_s")
    vm = [e for e in results["configs"] if e["label"].startswith("parallel,") and e["label"].endswith(" runs")]
    paper = {e["runs"]: e for e in results["configs"] if e["label"].startswith("paper,") and "aggregate_steps_per_s" in e}
    paper_scale = "; ".join(f"{r} runs: {paper[r]['aggregate_steps_per_s'] / paper[1]['aggregate_steps_per_s']:.1f}× one run"
                            for r in sorted(paper) if r != 1 and 1 in paper)
    scale = "; ".join(f"{e['runs']} runs: {e['aggregate_steps_per_s'] / one:.1f}× one run" for e in vm
                      if one and "aggregate_steps_per_s" in e)
    by_label = {e["label"]: e for e in results["configs"] if "aggregate_steps_per_s" in e}
    dtype_lines = []
    for runs, dtype, label, base_label in dtype_pairs:
        e, base = by_label.get(label), by_label.get(base_label)
        if e and base and one:
            dtype_lines.append(
                f"{n_runs(runs)} with compute_dtype={dtype}: {bu.fmt_rate(e['aggregate_steps_per_s'])} aggregate env steps/s, "
                f"{e['aggregate_steps_per_s'] / base['aggregate_steps_per_s']:.2f}× the same runs in float32, "
                f"{e['aggregate_steps_per_s'] / one:.1f}× one float32 run.")
    option_lines = []
    for runs, text, label, base_label in option_rows:
        e, base = by_label.get(label), by_label.get(base_label)
        own_one = by_label.get(option_label(1, text))
        if e and base and one:
            line = (f"{n_runs(runs)} with XLA `{text}`: {bu.fmt_rate(e['aggregate_steps_per_s'])} aggregate env steps/s, "
                    f"{e['aggregate_steps_per_s'] / base['aggregate_steps_per_s']:.2f}× the same runs with XLA's defaults")
            if runs != 1:
                line += f", {e['aggregate_steps_per_s'] / one:.1f}× one run with XLA's defaults"
                if own_one:
                    line += f", {e['aggregate_steps_per_s'] / own_one['aggregate_steps_per_s']:.1f}× one run with these options"
            option_lines.append(line + ".")
    grid_lines = []
    for point in grid_points:
        base = by_label.get(grid_label(point, 1))
        for runs in [r for r in args.grid_runs if r != 1]:
            e = by_label.get(grid_label(point, runs))
            if e and base:
                grid_lines.append(f"grid {point}: {n_runs(runs)} {e['aggregate_steps_per_s'] / base['aggregate_steps_per_s']:.1f}× "
                                  f"one run of the same point ({bu.fmt_rate(base['aggregate_steps_per_s'])} env steps/s).")
    body = "\n".join([
        "## Trainer speed (experiments/bench_train.py)",
        "",
        bu.run_header(command=bu.display_command("experiments/bench_train.py", sys.argv[1:] if argv is None else argv,
                                                     os.path.dirname(os.path.dirname(os.path.abspath(__file__))))),
        "",
        f"Raw physics of `{args.env}` with the training wrappers at batch {physics['num_envs']}, in the same run: "
        f"{physics['ms_per_step']:.2f} ms per step, {bu.fmt_rate(physics['steps_per_s'])} env steps/s.",
        "",
        split,
        "",
        *([f"Vmapped runs of the default preset, aggregate env steps/s relative to one run: {scale}.", ""]
          if scale else []),
        *([f"Vmapped seeds of `preset=paper`, aggregate env steps/s relative to one run: {paper_scale}.", ""]
          if paper_scale else []),
        *([" ".join(dtype_lines), ""] if dtype_lines else []),
        *([" ".join(option_lines), ""] if option_lines else []),
        *(["Grid points, vmapped runs against one run of the same point: " + " ".join(grid_lines), ""]
          if grid_lines else []),
        f"Compilation: {ahead.workers} programs compile at once in threads"
        + (", while earlier ones are timed (--overlap: the timings are perturbed)" if args.overlap else
           ", all before the first timing (no compile runs beside a timed chunk)")
        + "; a compile time here is wall time under that load (an upper bound of a lone compile; about 0 on a "
        "persistent-cache hit).",
        "",
        table,
        "",
    ])
    bu.write_section(args.doc, args.section, body, title="Performance")
    print(body, flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
