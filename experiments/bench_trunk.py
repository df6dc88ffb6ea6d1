"""Can a hand-written kernel run the reward agent's residual blocks faster than XLA does?

    python experiments/bench_trunk.py --json <dir>/bench_trunk.json

`experiments/bench_bounds.py` showed that with XLA's matmul kernels even free element-wise work
leaves 32 runs of the default preset at 7.3x one run, short of 8x: what could still close the
gap is matmuls that move fewer bytes. This script measures, on one GPU, whether the fused
kernels of `experiments/trunk_kernels.py` (the three residual blocks, six 256 x 256 layers, as
one forward and one backward kernel) beat XLA at the shapes the trainer runs: the batch of a
gradient step (1024 by default) through the twin critics of 1 and of `--runs` runs. Timed,
each at both sizes, forward alone and forward with backward (the gradients of the input, the
weights and the biases, then a plain SGD step so that every gradient is used and nothing is
loop-invariant):

- `xla`: the blocks as the trainer traces them (`chain_reference`);
- `xla bare`: the same six matmuls with no bias, ReLU or residual add (the bound's variant);
- `pallas w:s:r`: the fused kernels with `w` warps and `s` pipeline stages per program, each
  program owning `r` rows of the batch.

A timed call runs `--iters` steps in one `lax.fori_loop`; the table gives the median over
`--repeats` calls per step, and TFLOP/s from the matmuls' arithmetic. Writes the `trunk`
section of docs/performance.md. With `--quick` it runs tiny sizes in Pallas's interpreter (a
CPU smoke test; its times mean nothing).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _bench_util as bu  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", default="1,32", help="comma-separated run counts; each has --twin networks")
    p.add_argument("--twin", type=int, default=2, help="networks per run (2: the twin critics)")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--blocks", type=int, default=3)
    p.add_argument("--configs", default="8:2:64,4:2:64,8:3:64,4:2:32",
                   help="the fused kernels' num_warps:num_stages:block_rows triples")
    p.add_argument("--iters", type=int, default=20, help="steps per timed call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="tiny sizes in Pallas's interpreter (CPU smoke test)")
    p.add_argument("--section", default="trunk")
    p.add_argument("--json", default=None)
    p.add_argument("--doc", default=os.path.join(ROOT, "docs", "performance.md"))
    args = p.parse_args(argv)
    try:
        args.runs = [int(r) for r in args.runs.split(",") if r.strip()]
        args.configs = [tuple(int(v) for v in c.split(":")) for c in args.configs.split(",") if c.strip()]
    except ValueError:
        p.error("--runs takes integers like 1,32 and --configs triples like 8:2:64,4:3:32")
    if not args.runs or min(args.runs) < 1:
        p.error(f"--runs needs at least one run count >= 1; got {args.runs}")
    if any(len(c) != 3 or min(c) < 1 for c in args.configs):
        p.error(f"--configs takes positive num_warps:num_stages:block_rows triples; got {args.configs}")
    for name in ("twin", "batch", "width", "blocks", "iters", "repeats"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be positive; got {getattr(args, name)}")
    if args.quick:
        args.batch, args.width, args.blocks, args.iters, args.repeats = 64, 64, 2, 2, 1
        args.runs, args.configs = [1, 2], [(4, 2, 32)]
    import trunk_kernels as tk

    for config in args.configs:
        problem = tk.layout_error(config[2], args.batch, args.width)
        if problem:
            p.error(f"--configs {':'.join(map(str, config))} with --batch {args.batch} --width {args.width}: {problem}")
    return args


def variants(configs):
    return ["xla", "xla bare"] + [f"pallas {w}:{s}:{r}" for w, s, r in configs]


def make_chain(variant: str, interpret: bool):
    """The residual blocks as `variant` computes them: `chain(x0, w, b) -> x`."""
    import trunk_kernels as tk

    if variant == "xla":
        return tk.chain_reference
    if variant == "xla bare":
        return lambda x0, w, b: tk.chain_reference(x0, w, b, bare=True)
    warps, stages, rows = (int(v) for v in variant.split()[1].split(":"))
    return lambda x0, w, b: tk.residual_chain(x0, w, b, interpret=interpret, num_warps=warps, num_stages=stages,
                                              block_rows=rows)


def gradients(variant: str, interpret: bool):
    """Jitted `(x0, w, b, ct) -> (dx0, dw, db)` of `sum(chain(x0, w, b) * ct)`."""
    import jax
    import jax.numpy as jnp

    chain = make_chain(variant, interpret)
    return jax.jit(jax.grad(lambda x0, w, b, ct: jnp.sum(chain(x0, w, b) * ct), argnums=(0, 1, 2)))


def relative_error(grads, reference) -> float:
    """The largest `max|a - r| / max|r|` over the gradients."""
    import jax.numpy as jnp

    return max(float(jnp.max(jnp.abs(a - r)) / jnp.max(jnp.abs(r))) for a, r in zip(grads, reference, strict=True))


def make_step(variant: str, backward: bool, interpret: bool):
    """Jitted `steps(x0, w, b, ct, iters) -> (w, b, total)`: `iters` forward (or forward,
    backward and SGD) steps of one variant, each depending on the last."""
    import jax
    import jax.numpy as jnp

    chain = make_chain(variant, interpret)

    def loss(x0, w, b, ct):
        return jnp.sum(chain(x0, w, b) * ct)

    def steps(x0, w, b, ct, iters):
        def one(_, carry):
            w, b, total = carry
            if backward:
                dx0, dw, db = jax.grad(loss, argnums=(0, 1, 2))(x0, w, b, ct)
                w = w - 1e-6 * dw
                b = b - 1e-6 * (db + jnp.mean(dx0, axis=1)[:, None, :])  # dx0 is used too
                return w, b, total
            y = chain(x0 + total, w, b)  # the next step's input depends on this one's output
            return w, b, total + 1e-9 * jnp.mean(y)

        w, b, total = jax.lax.fori_loop(0, iters, one, (w, b, jnp.zeros((), jnp.float32)))
        return w, b, total

    return jax.jit(steps, static_argnums=4)


def main(argv=None):
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    start = time.perf_counter()
    interpret = args.quick
    layers = 2 * args.blocks
    results = {"card": bu.card_name(), "date": bu.utc_now(), "batch": args.batch, "width": args.width,
               "blocks": args.blocks, "twin": args.twin, "iters": args.iters, "rows": []}
    for runs in args.runs:
        nets = runs * args.twin
        keys = jax.random.split(jax.random.key(runs), 4)
        x0 = jax.random.normal(keys[0], (nets, args.batch, args.width), jnp.float32)
        w = jax.random.uniform(keys[1], (nets, layers, args.width, args.width), jnp.float32, -1.0, 1.0) / np.sqrt(args.width)
        b = jax.random.uniform(keys[2], (nets, layers, args.width), jnp.float32, -1.0, 1.0) / np.sqrt(args.width)
        ct = jax.random.normal(keys[3], (nets, args.batch, args.width), jnp.float32)
        flop = 2.0 * nets * args.batch * args.width * args.width * layers  # one forward
        reference = gradients("xla", interpret)(x0, w, b, ct)
        for backward in (False, True):
            for variant in variants(args.configs):
                row = {"variant": variant, "runs": runs, "networks": nets, "pass": "forward+backward" if backward else "forward"}
                try:
                    fn = make_step(variant, backward, interpret)
                    t0 = time.perf_counter()
                    compiled = fn.lower(x0, w, b, ct, args.iters).compile()
                    row["compile_s"] = time.perf_counter() - t0
                    timing, _ = bu.time_calls(compiled, x0, w, b, ct, warmup=1, repeats=args.repeats)
                    row["step_ms"] = timing.median_s / args.iters * 1e3
                    row["tflops"] = flop * (3 if backward else 1) / (timing.median_s / args.iters) / 1e12
                    if backward and variant.startswith("pallas"):  # the same function as xla's
                        row["grad_error"] = relative_error(gradients(variant, interpret)(x0, w, b, ct), reference)
                except Exception as error:  # one failing variant must not end the benchmark
                    row["error"] = bu.error_text(error, 300)
                bu.record_row(results, row, args.json)
    results["elapsed_s"] = time.perf_counter() - start
    body = report(results, bu.display_command("experiments/bench_trunk.py", sys.argv[1:] if argv is None else argv, ROOT))
    bu.write_section(args.doc, args.section, body, title="Performance")
    print(body, flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return results


def report(results: dict, command: str) -> str:
    rows = results["rows"]
    base = {(r["runs"], r["pass"]): r.get("step_ms") for r in rows if r["variant"] == "xla"}
    table = []
    for r in rows:
        ref = base.get((r["runs"], r["pass"]))
        ms = r.get("step_ms")
        table.append([
            r["variant"], r["runs"], r["networks"], r["pass"],
            "–" if ms is None else f"{ms:.3f}",
            "–" if ms is None else f"{r['tflops']:.3g}",
            "–" if ms is None or not ref else f"{ref / ms:.2f}x",
            "–" if "grad_error" not in r else f"{r['grad_error']:.1e}",
            r.get("error", ""),
        ])
    lines = [
        "## Fused residual blocks against XLA (experiments/bench_trunk.py)",
        "",
        bu.run_header(card=results["card"], command=command, date=results["date"]),
        "",
        f"The reward agent's {results['blocks']} residual blocks ({2 * results['blocks']} layers of "
        f"{results['width']} x {results['width']}, float32 in and out) at batch {results['batch']}, for "
        f"{results['twin']} networks per run (the twin critics). ms per step, the median of the timed calls, "
        f"each {results['iters']} steps in one loop; a backward step also takes a plain SGD step. TFLOP/s "
        "counts the matmuls only. `vs xla`: the `xla` row's time over this row's, same runs and pass "
        "(above 1: faster). `grad error`: for the fused kernels, the largest difference of one step's "
        "gradients (input, weights, biases) from the `xla` row's, over the largest `xla` gradient (the same "
        "function; the kernels round to TF32 in different places).",
        "",
        bu.markdown_table(["variant", "runs", "networks", "pass", "ms/step", "TFLOP/s", "vs xla", "grad error", "error"], table),
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
