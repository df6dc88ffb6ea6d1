"""How fast the default preset's vmapped runs could be if parts of the learning cost nothing:
measured upper bounds for hand-written fused kernels, on one GPU.

    python experiments/bench_bounds.py --json <dir>/bench_bounds.json

The 32-run program spends about half its kernel time outside the matmuls (docs/performance.md,
"Where an iteration's time goes"): bias adds, ReLUs, residual adds, their gradients, the bias
gradients' reductions and the Adam updates. A hand-written kernel can fuse the trunks' share of
that into the matmuls, at best making it free. This script times that best case instead of
guessing it. Each variant is the default preset's trainer with one piece swapped out while it
is traced (nothing in the package changes):

- `real`: the trainer as shipped (the baseline);
- `collection only`: the burn-in never ends, so no update runs (physics, policy sampling and
  buffer inserts: what is left when learning is free);
- `matmul-only trunks`: every hidden layer of both agents' trunks is `x @ W` alone, with no bias,
  ReLU or residual add, so the trunks' matmuls keep their shapes and everything element-wise in
  the trunks (forward and backward) is gone. The output layers, losses and targets are unchanged;
- `no Adam`: both agents' Adam steps are plain `params - lr * grads` (the optimiser's element-wise
  passes over each run's 1.54M trained parameters (on ant_far) per gradient step are gone);
- `matmul-only trunks and no Adam`: both;
- `fused residual blocks`: not a bound but a candidate. The reward agent's residual blocks run as
  the fused Pallas kernels of `experiments/trunk_kernels.py` (one forward and one backward
  kernel per trunk; `--fused-config` sets their warps, stages and rows per program). It
  computes what the real trainer computes; only its parameters are stacked differently.

The bound variants learn nothing useful (a trunk without ReLU is linear); only their speed is read.
Every variant is timed at 1 run and at `--runs` vmapped runs, in this one process, after all of
them have compiled, beside raw physics at the batch of one run and of all runs. The question it
answers: can a 32-run iteration get below the `runs/8 × one run` time that the 8× goal asks for,
and how much does each piece stand in its way? Writes the `bounds` section of
docs/performance.md.

A bound, not a promise: it keeps XLA's matmul kernels, and a fused kernel would still have to
write the activations that the backward pass reads (so do these variants); it could also save
the re-reads between layers that these variants still do. The bound moves the ratio too: a
variant's one run is faster as well, and the goal compares a program with its own one run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _bench_util as bu  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VARIANTS = ("real", "collection only", "matmul-only trunks", "no Adam", "matmul-only trunks and no Adam",
            "fused residual blocks")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="ant_far")
    p.add_argument("--runs", type=int, default=32, help="the vmapped run count timed beside one run")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated, from: {', '.join(VARIANTS)}")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke test")
    p.add_argument("--compile-workers", type=int, default=4)
    p.add_argument("--fused-config", default="8:2:64",
                   help="num_warps:num_stages:block_rows of the fused residual blocks' kernels")
    p.add_argument("--section", default="bounds")
    p.add_argument("--json", default=None)
    p.add_argument("--doc", default=os.path.join(ROOT, "docs", "performance.md"))
    args = p.parse_args(argv)
    args.variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown or not args.variants:
        p.error(f"--variants: unknown {unknown or 'empty list'}; valid choices: {', '.join(VARIANTS)}")
    try:
        warps, stages, rows = (int(v) for v in args.fused_config.split(":"))
    except ValueError:
        p.error(f"--fused-config takes num_warps:num_stages:block_rows, like 8:2:64; got {args.fused_config!r}")
    if min(warps, stages) < 1 or rows not in (16, 32, 64, 128, 256):
        p.error(f"--fused-config: num_warps and num_stages must be positive and block_rows one of 16, 32, 64, 128, 256 "
                f"(a row count that the batch divides, or every call would fall back to XLA); got {args.fused_config!r}")
    args.fused_config = {"num_warps": warps, "num_stages": stages, "block_rows": rows}
    if args.runs < 2:
        p.error(f"--runs must be at least 2 (it is timed beside one run); got {args.runs}")
    return args


def matmul_only_modules():
    """Trunks with the real ones' fields (they subclass them) and matmul shapes, and nothing
    else: each hidden layer is `x @ W` (no bias, no ReLU, no residual add)."""
    import flax.linen as nn

    from relara_jax import networks

    class MatmulDense(networks.TorchDense):
        @nn.compact
        def __call__(self, x):
            fan_in = x.shape[-1]
            kernel = self.param("kernel", networks._torch_uniform(fan_in), (fan_in, self.features))
            return x.astype(self.dtype) @ kernel.astype(self.dtype)

    class MatmulOnlyMLPTrunk(networks.MLPTrunk):
        @nn.compact
        def __call__(self, x):
            for width in self.hidden:
                x = MatmulDense(width, self.dtype)(x)
            return x

    class MatmulOnlyResidualTrunk(networks.ResidualTrunk):
        @nn.compact
        def __call__(self, x):
            x = MatmulDense(self.width, self.dtype)(x)
            for _ in range(self.blocks):
                hidden = MatmulDense(self.width, self.dtype)(x)  # fc1
                x = MatmulDense(self.width, self.dtype)(hidden)  # fc2, no residual add
            return MatmulDense(self.out, self.dtype)(x)

    return MatmulOnlyMLPTrunk, MatmulOnlyResidualTrunk


def _sgd_step(params, opt_state, grads, lr):
    import jax

    return jax.tree.map(lambda p, g: p - lr * g, params, grads), opt_state


@contextlib.contextmanager
def swapped(variant: str):
    """While it is open, the trainer traces with `variant`'s pieces (the real ones afterwards).

    The networks' factories and the twin critics look their trunk classes up when they build
    and trace, and the updates look `_adam_step` up when they trace, so a trainer made, lowered
    and initialised inside the block is the variant throughout."""
    from relara_jax import networks, relara

    saved = networks.MLPTrunk, networks.ResidualTrunk, relara._adam_step
    try:
        if variant == "fused residual blocks":
            import trunk_kernels

            networks.ResidualTrunk = trunk_kernels.fused_trunk_class()
        if "matmul-only trunks" in variant:
            networks.MLPTrunk, networks.ResidualTrunk = matmul_only_modules()
        if "no Adam" in variant:
            relara._adam_step = _sgd_step
        yield
    finally:
        networks.MLPTrunk, networks.ResidualTrunk, relara._adam_step = saved


def main(argv=None):
    args = parse_args(argv)

    import trunk_kernels

    from relara_jax import runner
    from relara_jax.algos import make_train
    from relara_jax.cli import compose
    from relara_jax.relara import run_keys

    trunk_kernels.FUSED_CONFIG.update(args.fused_config)
    start = time.perf_counter()
    results: dict = {"env": args.env, "card": bu.card_name(), "date": bu.utc_now(), "runs": args.runs, "rows": [],
                     "fused_config": args.fused_config}

    def config_for(variant, runs):
        items = [f"env={args.env}", "progress=false", "tensorboard=false", f"seed={list(range(runs))}"]
        if args.quick:
            items += bu.QUICK_SIZES
        if variant == "collection only":
            items += ["policy_agent.burn_in=1000000000", "reward_agent.burn_in=1000000000"]
        return compose(items)

    # Trace and lower every program here, each inside its variant's swap; compile them in threads.
    plan = []  # (variant, runs, config, trainer, lowered)
    for variant in args.variants:
        for runs in (1, args.runs):
            config = config_for(variant, runs)
            with swapped(variant):
                trainer = make_train(config)
                lowered = runner.lower_chunk(trainer)
            plan.append((variant, runs, config, trainer, lowered))
    print(json.dumps({"lowered": len(plan), "s": round(time.perf_counter() - start, 1)}), flush=True)

    one_envs = plan[0][2].num_envs
    physics = [bu.time_training_physics(args.env, n, 10 if args.quick else 50, args.repeats)
               for n in (one_envs, one_envs * args.runs)]
    results["physics"] = physics
    print(json.dumps({"physics": physics}), flush=True)

    ahead = bu.CompileAhead([item[4].compile for item in plan], args.compile_workers)  # it times each job
    ahead.prefetch(len(plan))
    ahead.wait_all()
    results["compile_wall_s"] = time.perf_counter() - start
    for index, (variant, runs, config, trainer, _) in enumerate(plan):
        row = {"variant": variant, "runs": runs, "num_envs": config.num_envs, "grad_steps": config.grad_steps,
               "batch": config.policy_agent.batch_size}
        try:
            compiled, compile_s = ahead.get(index)
            row["compile_s"] = compile_s
            with swapped(variant):
                state = trainer.init(*run_keys(config))
            timing, _ = bu.time_calls(lambda s, *_, run=compiled: run(s), state, warmup=1, repeats=args.repeats, carry=True)
            row["iteration_ms"] = timing.median_s / config.iterations_per_chunk * 1e3
            row["aggregate_steps_per_s"] = config.chunk_steps * runs / timing.median_s
            del state
        except Exception as error:  # one failing variant must not end the benchmark
            row["error"] = bu.error_text(error)
        bu.record_row(results, row, args.json)
    ahead.close(wait=False)
    results["elapsed_s"] = time.perf_counter() - start

    body = report(results, bu.display_command("experiments/bench_bounds.py",
                                              sys.argv[1:] if argv is None else argv, ROOT))
    bu.write_section(args.doc, args.section, body, title="Performance")
    print(body, flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


def report(results: dict, command: str) -> str:
    """The section's Markdown: physics, the 8× budget, and each variant at 1 and at all runs."""
    runs = results["runs"]
    rows = {(r["variant"], r["runs"]): r for r in results["rows"]}
    real_one = rows.get(("real", 1), {}).get("iteration_ms")
    budget = runs / 8 * real_one if real_one else None
    table = []
    for (variant, n), r in rows.items():
        if n != runs:
            continue
        one = rows.get((variant, 1), {})
        ms, own_ms = r.get("iteration_ms"), one.get("iteration_ms")
        agg, own_agg = r.get("aggregate_steps_per_s"), one.get("aggregate_steps_per_s")
        table.append([
            variant,
            f"{own_ms:.2f}" if own_ms else "–",
            f"{ms:.2f}" if ms else "–",
            bu.fmt_rate(own_agg), bu.fmt_rate(agg),
            f"{agg / own_agg:.1f}×" if agg and own_agg else "–",
            f"{runs * real_one / ms:.1f}×" if ms and real_one else "–",
            f"{ms - budget:+.1f}" if ms and budget else "–",
            r.get("error") or one.get("error") or "",
        ])
    phys_one, phys_all = results["physics"]
    lines = [
        "## Upper bounds for fused kernels (experiments/bench_bounds.py)",
        "",
        bu.run_header(card=results["card"], command=command, date=results["date"]),
        "",
        f"Raw physics of `{results['env']}` with the training wrappers, same run: {phys_one['ms_per_step']:.2f} ms per "
        f"step at batch {phys_one['num_envs']} (one run), {phys_all['ms_per_step']:.2f} ms at batch "
        f"{phys_all['num_envs']} ({runs} runs' envs in one batch).",
        "",
    ]
    if budget:
        lines += [f"The 8× goal for {runs} runs asks for a {runs}-run iteration of at most {budget:.1f} ms "
                  f"({runs}/8 × the real one run's {real_one:.2f} ms). The last columns compare each variant's "
                  f"{runs} runs with that real one run; `over budget` is its {runs}-run iteration minus "
                  f"{budget:.1f} ms.", ""]
    lines += [bu.markdown_table(
        ["variant", "1 run ms/iteration", f"{runs} runs ms/iteration", "1 run env steps/s",
         f"{runs} runs env steps/s", f"{runs} runs / its own 1 run", f"{runs} runs / the real 1 run",
         "over budget ms", "note"], table), ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
