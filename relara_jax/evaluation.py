"""Evaluation of trained actors, the library under `python -m relara_jax.evaluate`: the task and
networks as the trainer builds them, one jitted program of deterministic episodes vmapped over
runs and episodes (every run sees the same start states, drawn from `eval_seed`; an episode
ends at its first termination or the time limit, nothing resets), and the table of results.
"""

from __future__ import annotations

import dataclasses
from typing import Any


@dataclasses.dataclass(frozen=True)
class EvalSetup:
    """The pieces an evaluation needs: the bare task, both agents' networks and the episode length."""

    config: Any
    task: Any
    policy: Any
    reward: Any | None
    episode_length: int


def setup(config) -> EvalSetup:
    """The task and networks exactly as the trainer builds them (nothing compiles)."""
    from relara_jax.algos import make_train

    trainer = make_train(config)
    task = trainer.env.unwrapped  # the bare task, under the training wrappers
    return EvalSetup(config, task, trainer.policy_networks, trainer.reward_networks, config.task_config().episode_length)


def abstract_actors(s: EvalSetup) -> dict:
    """Shapes of `checkpoint.actors_of(state)`: actor parameters with a leading run axis."""
    import jax

    keys = jax.ShapeDtypeStruct((s.config.num_runs, 2), jax.numpy.uint32)
    out = {"policy_agent": jax.eval_shape(jax.vmap(lambda k: s.policy.init(k)[0]), keys)}
    if s.reward is not None:
        out["reward_agent"] = jax.eval_shape(jax.vmap(lambda k: s.reward.init(k)[0]), keys)
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), out)


def make_rollout(s: EvalSetup, record: bool):
    """jitted (actor_params [R, ...], keys [E, 2]) -> per-episode statistics [R, E] and, with
    `record`, episode 0's trajectory of every run (obs, qpos for MJX tasks, and a live mask)."""
    import jax
    import jax.numpy as jnp

    from relara_jax.envs import TimeLimit

    env = TimeLimit(s.task, s.episode_length)
    policy = s.policy

    def snapshot(state):
        out = {"obs": state.obs}
        if state.pipeline_state is not None and hasattr(state.pipeline_state, "qpos"):
            out["qpos"] = state.pipeline_state.qpos
        return out

    def episode(actor_params, key):
        state = env.reset(key)
        zero = jnp.zeros((), jnp.float32)

        def step(carry, _):
            state, alive, ret, length, success = carry
            action = policy.mode(actor_params, state.obs)
            nxt = env.step(state, action)
            live = alive > 0
            ret = ret + jnp.where(live, nxt.reward, 0.0)
            length = length + live.astype(jnp.float32)
            success = jnp.maximum(success, jnp.where(live, nxt.info["success"], 0.0))
            alive = jnp.where(live & (nxt.done == 0), 1.0, 0.0).astype(jnp.float32)
            frame = dict(snapshot(nxt), live=live) if record else {}
            return (nxt, alive, ret, length, success), frame

        carry, frames = jax.lax.scan(step, (state, jnp.ones((), jnp.float32), zero, zero, zero), None,
                                     length=s.episode_length)
        _, _, ret, length, success = carry
        stats = {"return": ret, "length": length, "success": success}
        if record:
            first = dict(snapshot(state), live=jnp.ones((), bool))
            frames = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, frames)
        return stats, frames

    def evaluate(actor_params, keys):
        per_run = jax.vmap(episode, in_axes=(None, 0))
        stats, frames = jax.vmap(per_run, in_axes=(0, None))(actor_params, keys)
        return stats, jax.tree.map(lambda x: x[:, 0], frames)  # episode 0 of every run

    return jax.jit(evaluate)


def select_runs(actor_params, runs):
    import jax
    import numpy as np

    idx = np.asarray(runs)
    return jax.tree.map(lambda x: x[idx], actor_params)


def evaluate_actors(s: EvalSetup, actor_params, episodes: int, eval_seed: int = 0, record: bool = False):
    """Runs the episodes; returns ({return, length, success}: [R, E] arrays, episode-0 trajectories)."""
    import jax
    import numpy as np

    keys = jax.random.split(jax.random.PRNGKey(eval_seed), episodes)
    stats, frames = make_rollout(s, record)(actor_params, keys)
    return jax.tree.map(np.asarray, jax.device_get(stats)), jax.tree.map(np.asarray, jax.device_get(frames))


def summary_rows(config, runs, stats) -> list[dict[str, Any]]:
    import numpy as np

    rows = []
    for i, run in enumerate(runs):
        seed, value = config.grid[run]
        returns = np.asarray(stats["return"][i], np.float64)
        rows.append({
            "run": int(run),
            "seed": int(seed),
            config.row_key: float(value),  # "beta" for ReLara
            **({"variant": config.run_variant_label(run)} if config.variants else {}),
            "return_mean": float(returns.mean()),
            "return_std": float(returns.std()),
            "success_rate": float(np.mean(stats["success"][i])),
            "length_mean": float(np.mean(stats["length"][i])),
            "returns": [float(x) for x in returns],
        })
    return rows


def format_table(rows, key: str = "beta") -> str:
    """The evaluation table; `key` is the swept value's column (`config.row_key`)."""
    width = max(6, len(key))
    lines = [f"{'run':>4} {'seed':>5} {key:>{width}}  {'return (mean ± std)':>22}  {'success':>7}  {'length':>7}"]
    for r in rows:
        lines.append(f"{r['run']:>4} {r['seed']:>5} {r[key]:>{width}.3g}  {r['return_mean']:>11.3f} ± {r['return_std']:<8.3f}"
                     f"  {r['success_rate']:>7.2f}  {r['length_mean']:>7.1f}" + (f"  {r['variant']}" if "variant" in r else ""))
    return "\n".join(lines)
