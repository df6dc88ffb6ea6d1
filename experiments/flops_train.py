"""The arithmetic of one training iteration, from XLA's cost analysis of the compiled chunk.

    python experiments/flops_train.py                 # ant_far, the default preset
    python experiments/flops_train.py --env humanoid_keep --extra grad_steps=24

XLA's cost analysis counts the body of a loop once, so the chunk's count is one env step of
`num_envs` envs plus one gradient step of each agent. Two compiles separate them: at
`num_envs` and at a small `--probe-envs`, the difference is the envs' share (linear in their
number: the physics and both agents' actors choosing actions), and the rest is one gradient
step. The same two compiles with `reward_agent=off` give the policy agent's gradient step.
A conditional counts as if its branch ran at every step, so the compiles set
`policy_frequency=1`: the actors update `policy_frequency` times every `policy_frequency`-th
gradient step, one round per step on average, and that average is what the figures give. One iteration is then the env step plus `grad_steps`
gradient steps, and R vmapped runs do R times that arithmetic. The figures are FLOPs of the
program, not of a card: the compile runs on the CPU, and nothing is allocated. Writes the
`flops` section of docs/performance.md.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _bench_util as bu  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="ant_far")
    p.add_argument("--extra", nargs="*", default=[], metavar="KEY=VALUE", help="more overrides")
    p.add_argument("--probe-envs", type=int, default=64, help="the small env count of the second compile")
    p.add_argument("--runs", default="1,32", help="run counts to show (the arithmetic is linear in them)")
    p.add_argument("--doc", default=os.path.join(ROOT, "docs", "performance.md"))
    return p.parse_args(argv)


@functools.cache
def _chunk_flops(overrides: tuple[str, ...]) -> float:
    import jax

    from relara_jax import relara
    from relara_jax.cli import compose

    config = compose(list(overrides) + ["seed=0"])
    trainer = relara.make_train(config)
    keys, hyper = relara.run_keys(config)
    state = jax.eval_shape(trainer.init, keys, hyper)
    cost = trainer.chunk.lower(state).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost["flops"])


def chunk_flops(overrides: list[str]) -> float:
    """FLOPs of the compiled chunk of one run (each loop body counted once); cached per overrides."""
    return _chunk_flops(tuple(overrides))


def split(args) -> dict:
    from relara_jax.cli import compose

    config = compose([f"env={args.env}", *args.extra])
    # The cost analysis counts a conditional's branch as if it ran at every step. The actors' branch
    # runs `policy_frequency` rounds every `policy_frequency`-th gradient step, one round per step on
    # average, which is what a compile with policy_frequency=1 counts.
    base = [f"env={args.env}", *args.extra] + [f"{agent}.policy_frequency=1" for agent in ("policy_agent", "reward_agent")]
    n, probe = config.num_envs, args.probe_envs
    if not 0 < probe < n:
        raise SystemExit(f"--probe-envs must be between 1 and num_envs - 1 ({n - 1}), got {probe}")
    small = [f"num_envs={probe}", f"chunk_steps={probe}", f"total_steps={2 * probe}"]

    def env_and_grad(extra):
        """(the envs' share at num_envs, one gradient step), from compiles at num_envs and at the probe."""
        full, at_probe = chunk_flops(base + extra), chunk_flops(base + extra + small)
        env_step = (full - at_probe) * n / (n - probe)  # linear in the env count
        return env_step, at_probe - env_step * probe / n

    env_step, grad = env_and_grad([])
    _, policy_grad = env_and_grad(["reward_agent=off"])  # SAC: the policy agent alone (it collects alone too)
    return dict(num_envs=n, grad_steps=config.grad_steps, batch=config.policy_agent.batch_size,
                env_step=env_step, grad=grad, policy_grad=policy_grad, reward_grad=grad - policy_grad,
                iteration=env_step + config.grad_steps * grad)


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax

    jax.config.update("jax_platforms", "cpu")
    f = split(args)
    runs = [int(r) for r in args.runs.split(",")]
    g = 1e9
    header = ["runs", f"collection: env step and actors ({f['num_envs']} envs)", "policy agent, one gradient step",
              "reward agent, one gradient step", f"iteration (collection + {f['grad_steps']} gradient steps)",
              "gradient steps' share"]
    rows = [[r, f"{r * f['env_step'] / g:.2f}", f"{r * f['policy_grad'] / g:.2f}", f"{r * f['reward_grad'] / g:.2f}",
             f"{r * f['iteration'] / g:.1f}", f"{f['grad_steps'] * f['grad'] / f['iteration']:.1%}"] for r in runs]
    table = bu.markdown_table(header, rows)
    print(table)
    command = bu.display_command("experiments/flops_train.py", argv if argv is not None else sys.argv[1:], ROOT)
    body = "\n".join([
        "## The arithmetic of one iteration (GFLOP)", "",
        f"- **Command:** `{command}`", f"- **Date:** {bu.utc_now()}",
        f"- **What:** GFLOP of the compiled program (`{args.env}`, {' '.join(args.extra) or 'the default preset'}; "
        f"batch {f['batch']}), from XLA's cost analysis of a CPU compile: the card does not change them. "
        "A loop body counts once, so two compiles at different env counts separate the collection (physics "
        "and both actors) from the gradient step, and the same two with `reward_agent=off` give the policy "
        "agent's share. A conditional counts as if its branch ran at every step, so the compiles set "
        "`policy_frequency=1`: one actor round per gradient step, the average of `policy_frequency` rounds "
        "every `policy_frequency`-th step.", "",
        table, ""])
    bu.write_section(args.doc, "flops", body, title="Performance")
    print(f"wrote the flops section of {os.path.relpath(args.doc, ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
