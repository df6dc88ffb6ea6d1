"""Where the time of a training iteration goes: a profiler trace of one chunk of the default
preset at 1 and at 32 vmapped runs, summarised by kernel on the device.

    python experiments/profile_train.py                      # ant_far, runs 1 and 32
    python experiments/profile_train.py --runs 32 --iterations 3 --traces <dir>/traces

For each run count: the chunk is compiled for a short chunk (`--iterations` iterations; every
count compiles at once, in threads), two chunks run to pass the burn-in and warm up (the
second is timed untraced), and the third is traced with `jax.profiler.trace`.
The trace (an `.xplane.pb`, readable by TensorBoard's or XProf's profile tool) is parsed with
`jax.profiler.ProfileData`: the device's kernels are summed by name and by a coarse kind read
from the name (matmul, fusion, reduction, gather/scatter, copy, other), against the chunk's
wall time. A device that is busy much less than the wall time is waiting on launches or the
host; one that is busy throughout, with fusions and copies ahead of matmuls, is limited by
memory traffic, not arithmetic. Writes the `profile` section of docs/performance.md.
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _bench_util as bu  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Substrings of a kernel's name -> its kind; the first match wins.
KINDS = (("matmul", ("gemm", "cutlass", "xmma", "cublas", "dot", "matmul", "triton_gemm")),
         ("copy", ("memcpy", "memset", "copy")),
         ("gather/scatter", ("scatter", "gather", "dynamic-update-slice", "dynamic_update_slice")),
         ("reduction", ("reduce", "reduction")),
         ("fusion", ("fusion",)),)


# Host-side events that contain other events (skipped, so that CPU "busy" time is not counted twice).
HOST_CONTAINERS = ("ThunkExecutor", "cond.", "while.", "call.", "conditional.")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="ant_far")
    p.add_argument("--runs", default="1,32", help="vmapped run counts to profile (comma-separated)")
    p.add_argument("--iterations", type=int, default=5, help="iterations per traced chunk")
    p.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE", help="more overrides (tiny sizes on CPU)")
    p.add_argument("--top", type=int, default=15, help="kernels listed per run count")
    p.add_argument("--traces", default=None, help="keep the traces here (default: a temporary folder)")
    p.add_argument("--doc", default=os.path.join(ROOT, "docs", "performance.md"))
    return p.parse_args(argv)


def kind_of(name: str) -> str:
    lowered = name.lower()
    for kind, needles in KINDS:
        if any(n in lowered for n in needles):
            return kind
    return "other"


def device_events(path: str) -> tuple[str, list[tuple[str, int]]]:
    """(where, [(kernel name, duration ns)]) from an `.xplane.pb`: the kernels on the streams of
    the first device plane; without a device plane (CPU), the XLA threads of the host plane."""
    from jax.profiler import ProfileData

    data = ProfileData.from_file(path)
    planes = list(data.planes)
    devices = [p for p in planes if p.name.startswith("/device:") and "CUSTOM" not in p.name]
    events = []
    if devices:
        plane = devices[0]
        lines = [line for line in plane.lines if line.name.startswith("Stream")] or list(plane.lines)
        for line in lines:
            events += [(e.name, int(e.duration_ns)) for e in line.events]
        return plane.name, events
    host = next((p for p in planes if p.name == "/host:CPU"), None)
    if host is not None:
        for line in host.lines:
            if line.name.startswith("tf_XLA"):
                events += [(e.name, int(e.duration_ns)) for e in line.events if e.duration_ns > 0
                           and not e.name.startswith(HOST_CONTAINERS) and "Threadpool" not in e.name
                           and "Await" not in e.name]
    return "/host:CPU (XLA threads)", events


def summarise(events: list[tuple[str, int]], wall_s: float, iterations: int, top: int) -> dict:
    by_name: dict[str, list[int]] = collections.defaultdict(list)
    for name, ns in events:
        by_name[name].append(ns)
    by_kind: dict[str, int] = collections.Counter()
    for name, times in by_name.items():
        by_kind[kind_of(name)] += sum(times)
    busy_ns = sum(ns for _, ns in events)
    kernels = sorted(((sum(t), len(t), name) for name, t in by_name.items()), reverse=True)[:top]
    return {
        "wall_ms_per_iteration": 1e3 * wall_s / iterations,
        "busy_ms_per_iteration": busy_ns / 1e6 / iterations,
        "kernels_per_iteration": len(events) / iterations,
        "by_kind_ms_per_iteration": {k: v / 1e6 / iterations for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1])},
        "top": [{"name": name, "kind": kind_of(name), "ms_per_iteration": ns / 1e6 / iterations,
                 "calls_per_iteration": calls / iterations} for ns, calls, name in kernels],
    }


def profile(config, iterations: int, trace_dir: str, top: int, prepared=None) -> dict:
    """`prepared`: `_bench_util.compile_trainer(config)`'s result, compiled ahead."""
    import jax

    from relara_jax import runner

    trainer, compiled, compile_s = prepared or bu.compile_trainer(config, check_memory=True)
    state = runner.init_state(trainer, None)
    state, _metrics = compiled(state)  # past the burn-in (the chunk's first iterations)
    jax.block_until_ready(state)
    t0 = time.perf_counter()  # the same chunk untraced: the profiler's own overhead is not in it
    state, _metrics = compiled(state)
    jax.block_until_ready(state)
    untraced = time.perf_counter() - t0
    os.makedirs(trace_dir, exist_ok=True)
    with jax.profiler.trace(trace_dir):
        t0 = time.perf_counter()
        state, metrics = compiled(state)
        jax.block_until_ready((state, metrics))
        wall = time.perf_counter() - t0
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True), key=os.path.getmtime)
    where, events = device_events(paths[-1])
    return {"runs": config.num_runs, "compile_s": compile_s, "where": where, "trace": paths[-1],
            "untraced_ms_per_iteration": 1e3 * untraced / iterations, **summarise(events, wall, iterations, top)}


def section(results: list[dict], args, command: str) -> str:
    lines = ["## Where an iteration's time goes (experiments/profile_train.py)", "",
             bu.run_header(command=command), "",
             "One traced chunk of the default preset (and the command's overrides) on `" + args.env +
             f"` ({args.iterations} iterations, after two "
             "warm-up chunks that also pass the burn-in). Untraced: the second warm-up chunk's wall time, "
             "without the profiler's overhead; traced: the traced chunk's. Busy: the sum of the device's kernel "
             "times (kernels on different streams may overlap, so busy can exceed wall). Kinds are read from "
             "kernel names. Run counts that did not finish in the command's time are missing.", ""]
    header = ["runs", "untraced ms/iteration", "traced ms/iteration", "busy ms/iteration", "kernels/iteration"] + \
        [f"{k} ms" for k, _ in KINDS] + ["other ms", "compile s"]
    rows = []
    for r in results:
        kinds = r["by_kind_ms_per_iteration"]
        rows.append([r["runs"], f"{r['untraced_ms_per_iteration']:.2f}", f"{r['wall_ms_per_iteration']:.2f}",
                     f"{r['busy_ms_per_iteration']:.2f}",
                     f"{r['kernels_per_iteration']:.0f}"] + [f"{kinds.get(k, 0.0):.2f}" for k, _ in KINDS] +
                    [f"{kinds.get('other', 0.0):.2f}", f"{r['compile_s']:.1f}"])
    lines += [bu.markdown_table(header, rows), ""]
    for r in results:
        lines += [f"Top kernels, {r['runs']} run(s) ({r['where']}):", "",
                  bu.markdown_table(["kernel", "kind", "ms/iteration", "calls/iteration"],
                                    [[f"`{t['name'][:90]}`", t["kind"], f"{t['ms_per_iteration']:.3f}",
                                      f"{t['calls_per_iteration']:.0f}"] for t in r["top"]]), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    from relara_jax.cli import compose

    counts = [int(x) for x in args.runs.split(",") if x.strip()]
    configs = []
    base = compose([f"env={args.env}"] + args.extra)  # every override is checked before anything compiles
    for count in counts:
        configs.append(compose([f"env={args.env}", "seed=[" + ",".join(str(s) for s in range(count)) + "]",
                                f"chunk_steps={base.num_envs * args.iterations}",
                                f"total_steps={base.num_envs * args.iterations * 3}", "progress=false",
                                "tensorboard=false"] + args.extra))
    trace_root = args.traces or tempfile.mkdtemp(prefix="relara_profile_")
    command = bu.display_command("experiments/profile_train.py", sys.argv[1:] if argv is None else argv, ROOT)
    # Every run count compiles at once, in threads; profiling starts when all have compiled, so
    # that no compile competes with a traced chunk for the host.
    ahead = bu.CompileAhead([lambda c=c: bu.compile_trainer(c, check_memory=True) for c in configs], len(configs))
    ahead.prefetch(len(configs))
    ahead.wait_all()
    results = []
    for index, (count, config) in enumerate(zip(counts, configs, strict=True)):
        result = profile(config, args.iterations, os.path.join(trace_root, f"runs{count}"), args.top,
                         prepared=ahead.get(index)[0])
        results.append(result)
        # written after every run count, so a command stopped by its time limit keeps what finished
        bu.write_section(args.doc, "profile", section(results, args, command), title="Performance")
        print(f"{count} run(s): untraced {result['untraced_ms_per_iteration']:.2f} ms/iteration, traced "
              f"{result['wall_ms_per_iteration']:.2f}, device busy "
              f"{result['busy_ms_per_iteration']:.2f} ms, {result['kernels_per_iteration']:.0f} kernels/iteration; "
              + ", ".join(f"{k} {v:.2f} ms" for k, v in result["by_kind_ms_per_iteration"].items()), flush=True)
        for t in result["top"][:5]:
            print(f"    {t['ms_per_iteration']:8.3f} ms  {t['kind']:14s} {t['name'][:100]}")
    ahead.close()
    return 0


if __name__ == "__main__":
    from relara_jax.cli import setup_compilation_cache

    setup_compilation_cache()
    sys.exit(main())
