"""A sweep of many runs on every visible device: its wall clock, aggregate env steps/s and
per-run results, for the multi-GPU scaling table.

    python -m experiments.bench_sweep                    # 64 runs of ant_far (16 seeds x 4 betas)
    CUDA_VISIBLE_DEVICES=0,1 python -m experiments.bench_sweep --reference experiments/results/sweep/1gpu.json

The sweep is what `python -m relara_jax.train env=ant_far seed=[0,...,15] beta=[0.1,0.2,0.3,0.4]`
trains (the same `runner.train`, its run axis sharded over the visible devices by a `Mesh`),
without writing a run directory: a 64-run checkpoint holds every replay buffer (tens of GB),
which would time the disk, not the sweep. Each call writes `<results>/<N>gpu.json` (N = the
devices the run axis was sharded over) with the compile and train seconds, the aggregate env
steps/s (total env steps of all runs / train seconds) and every run's per-chunk returns;
`--reference` compares those returns with another device count's file (the sharded sweep
must match the single-device one to float tolerance). The table of every JSON present goes
to the `sweep` section of docs/performance.md, with the scaling efficiency
steps/s(N) / (N x steps/s(1)).
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import sys
import time

from experiments import _bench_util as bu

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="ant_far")
    p.add_argument("--seeds", type=int, default=16, help="seeds 0..N-1")
    p.add_argument("--betas", default="0.1,0.2,0.3,0.4")
    p.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE", help="more overrides (tiny sizes on CPU)")
    p.add_argument("--results", default=os.path.join(ROOT, "experiments", "results", "sweep"))
    p.add_argument("--reference", default=None, help="a JSON of this script to compare the per-run returns with")
    p.add_argument("--rtol", type=float, default=1e-3, help="relative tolerance of the comparison")
    p.add_argument("--doc", default=os.path.join(ROOT, "docs", "performance.md"))
    return p.parse_args(argv)


def overrides(args) -> list[str]:
    return [f"env={args.env}", "seed=[" + ",".join(str(s) for s in range(args.seeds)) + "]",
            f"beta=[{args.betas}]", "progress=false", "tensorboard=false", *args.extra]


def _no_episode(value) -> bool:
    """A chunk's return is missing (None, or NaN) when none of its episodes ended."""
    return value is None or value != value


def compare(rows: list[dict], reference: list[dict], rtol: float) -> dict:
    """Largest relative difference of the per-(run, chunk) returns of two sweeps of one command."""
    ref = {(r["run"], r["chunk"]): r["episode_return_mean"] for r in reference}
    worst, compared, missing = 0.0, 0, 0
    for r in rows:
        key = (r["run"], r["chunk"])
        if key not in ref:
            missing += 1
            continue
        a, b = r["episode_return_mean"], ref[key]
        if _no_episode(a) or _no_episode(b):
            if _no_episode(a) != _no_episode(b):
                worst = math.inf  # one side saw an episode end, the other did not
            continue
        compared += 1
        worst = max(worst, abs(a - b) / max(abs(b), 1e-6))
    return {"compared": compared, "missing": missing, "max_rel_diff": worst, "match": worst <= rtol and missing == 0}


def section(results_dir: str) -> str:
    entries = []
    for path in sorted(glob.glob(os.path.join(results_dir, "*gpu.json"))):
        with open(path) as f:
            entries.append(json.load(f))
    entries.sort(key=lambda e: e["devices"])
    base = next((e for e in entries if e["devices"] == 1), None)
    rows = []
    for e in entries:
        eff = (e["aggregate_steps_per_s"] / (e["devices"] * base["aggregate_steps_per_s"])
               if base and e["devices"] > 1 else None)
        same_card = base is not None and e["card"] == base["card"]
        match = e.get("comparison")
        rows.append([e["devices"], e["card"], e["date"], e["num_runs"], f"{e['steps_per_run']:,}",
                     f"{e['compile_s']:.1f}", f"{e['train_s']:.1f}", f"{e['wall_s']:.1f}",
                     bu.fmt_rate(e["aggregate_steps_per_s"]),
                     "–" if eff is None else (f"{eff:.2f}" + ("" if same_card else " (other card)")),
                     "–" if not match else (f"match (max rel diff {match['max_rel_diff']:.1e} over "
                                            f"{match['compared']} run-chunks)" if match["match"] else
                                            f"DIFFER (max rel diff {match['max_rel_diff']:.1e})")])
    lines = ["## Sharded sweep scaling (experiments/bench_sweep.py)", ""]
    if entries:
        lines += [f"- **Command:** `{entries[0]['command']}` (with `CUDA_VISIBLE_DEVICES` selecting the GPUs)",
                  "- **Versions:** " + ", ".join(f"{k} {v}" for k, v in entries[0]["versions"].items()), ""]
    lines += ["One sweep trained by `runner.train` with its run axis sharded over the visible devices "
              "(no run directory: a 64-run checkpoint would time the disk). Aggregate env steps/s: all runs' env "
              "steps / train seconds (compile excluded). Scaling efficiency: steps/s on N devices / (N × steps/s "
              "on 1); the goal is >= 0.85 on 2 and 4 GPUs. Wall: compile + train + host work of the whole call.", "",
              bu.markdown_table(["devices", "card", "date", "runs", "env steps per run", "compile s", "train s",
                                 "wall s", "aggregate env steps/s", "scaling efficiency", "per-run results vs 1 device"],
                                rows or [["–"] * 11]), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    t_start = time.perf_counter()
    import jax

    from relara_jax import runner
    from relara_jax.cli import compose

    config = compose(overrides(args))  # a bad override fails here, before anything compiles
    mesh = runner.run_mesh(config.num_runs)
    devices = 1 if mesh is None else mesh.devices.size
    result = runner.train(config, write=False)
    steps = config.trained_steps
    entry = {
        "devices": devices, "visible_devices": len(jax.devices()), "card": bu.card_name(), "date": bu.utc_now(),
        "versions": bu.versions(), "command": bu.display_command("experiments/bench_sweep.py", sys.argv[1:] if argv is None else argv, ROOT),
        "overrides": overrides(args), "num_runs": config.num_runs, "steps_per_run": steps,
        "compile_s": result.compile_seconds, "train_s": result.train_seconds, "wall_s": time.perf_counter() - t_start,
        "aggregate_steps_per_s": steps * config.num_runs / result.train_seconds,
        "rows": [{k: r[k] for k in ("run", "seed", "beta", "chunk", "env_steps", "episode_return_mean", "success_rate",
                                    "steps_per_s")} for r in result.rows],
    }
    if args.reference:
        with open(args.reference) as f:
            entry["comparison"] = compare(entry["rows"], json.load(f)["rows"], args.rtol)
    os.makedirs(args.results, exist_ok=True)
    path = os.path.join(args.results, f"{devices}gpu.json")
    with open(path, "w") as f:
        json.dump(entry, f, indent=1, default=float)
    print(f"{config.num_runs} runs x {steps:,} env steps on {devices} device(s) ({entry['card']}): compile "
          f"{result.compile_seconds:.1f} s, train {result.train_seconds:.1f} s, "
          f"{bu.fmt_rate(entry['aggregate_steps_per_s'])} env steps/s aggregate, wall {entry['wall_s']:.1f} s -> {path}")
    if "comparison" in entry:
        print(f"per-run returns vs {args.reference}: {entry['comparison']}")
    bu.write_section(args.doc, "sweep", section(args.results), title="Performance")
    return 0 if entry.get("comparison", {"match": True})["match"] else 1


if __name__ == "__main__":
    from relara_jax.cli import setup_compilation_cache

    setup_compilation_cache()
    sys.exit(main())
