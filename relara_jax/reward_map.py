"""The reward agent's map: its suggested reward over a slice of the state space (the paper's
Figure 4 on mountain_car), as `python -m relara_jax.evaluate reward_map=true` plots it.
"""

from __future__ import annotations

import dataclasses

from relara_jax.config import ConfigError
from relara_jax.evaluation import EvalSetup


@dataclasses.dataclass(frozen=True)
class SliceAxis:
    indices: tuple[int, ...]  # observation entries set to the axis value (several: tied quantities)
    low: float
    high: float
    label: str


def default_slice(s: EvalSetup) -> list[SliceAxis]:
    from relara_jax import envs

    task, n = s.task, s.task.observation_size
    c = getattr(task, "config", None)
    if isinstance(task, envs.MountainCar):
        return [SliceAxis((0,), c.min_position, c.max_position, "car position")]
    if isinstance(task, envs.AntGoal):
        z_low, z_high = c.healthy_z_range
        if c.goal == "height":
            return [SliceAxis((0, n - 2), z_low, max(z_high, 1.2 * c.threshold), "torso height (m)")]
        if c.goal == "speed":
            axis = SliceAxis((n - 2,), -1.5 * c.threshold, 1.5 * c.threshold, "achieved x-speed (m/s), goal entry")
        else:
            axis = SliceAxis((n - 2,), 0.0, 1.5 * c.threshold, "achieved distance (m), goal entry")
        return [axis, SliceAxis((0,), z_low, z_high, "torso height (m)")]
    if isinstance(task, envs.WalkerKeep):
        z_low, z_high = c.healthy_z_range
        return [SliceAxis((0, n - 2), z_low, z_high, "torso height (m)")]
    if isinstance(task, envs.HumanoidHeight):
        return [SliceAxis((0,), 0.0, max(1.5, 1.3 * c.threshold), "torso height (m)")]
    return [SliceAxis((0,), -1.0, 1.0, "obs[0]")]


def custom_slice(s: EvalSetup, dims, ranges) -> list[SliceAxis]:
    n = s.task.observation_size
    if not isinstance(dims, list) or not 1 <= len(dims) <= 2:
        raise ConfigError(f"dims must list one or two observation indices, e.g. dims=[0] or dims=[{n - 2},0]; got {dims!r}")
    axes = []
    for i, d in enumerate(dims):
        group = d if isinstance(d, list) else [d]
        if not group or any(isinstance(j, bool) or not isinstance(j, int) or not -n <= j < n for j in group):
            raise ConfigError(f"dims entries must be observation indices in [-{n}, {n - 1}]; got {d!r}")
        group = tuple(j % n for j in group)
        if ranges is None:
            raise ConfigError("dims= needs ranges=[[low,high], ...], one pair per entry of dims")
        if not isinstance(ranges, list) or len(ranges) != len(dims) or not all(
            isinstance(r, list) and len(r) == 2 and all(isinstance(v, (int, float)) for v in r) and r[0] < r[1]
            for r in ranges
        ):
            raise ConfigError(f"ranges must give one [low,high] pair with low < high per entry of dims; got {ranges!r}")
        axes.append(SliceAxis(group, float(ranges[i][0]), float(ranges[i][1]), f"obs{list(group)}"))
    return axes


def slice_inputs(s: EvalSetup, axes: list[SliceAxis], points: int, velocity: float, action: float, eval_seed: int = 0):
    """The reward agent's inputs on the slice's grid: ([N, in] array, grid values per axis)."""
    import jax
    import numpy as np

    from relara_jax import envs

    if isinstance(s.task, envs.MountainCar):
        base = np.array([0.0, velocity], np.float32)
    else:
        base = np.asarray(jax.device_get(jax.jit(s.task.reset)(jax.random.PRNGKey(eval_seed)).obs), np.float32)
    values = [np.linspace(a.low, a.high, points, dtype=np.float32) for a in axes]
    mesh = np.meshgrid(*values, indexing="ij")
    obs = np.tile(base, (mesh[0].size, 1))
    for axis, grid in zip(axes, mesh, strict=True):
        for j in axis.indices:
            obs[:, j] = grid.ravel()
    if s.config.reward_agent.input == "sa":
        obs = np.concatenate([obs, np.full((obs.shape[0], s.task.action_size), action, np.float32)], axis=1)
    return obs, values


def make_suggester(s: EvalSetup, samples: int = 256):
    """jitted (reward actor params [R, ...], inputs [N, in], key) -> suggested reward of every run
    at every input: (mode, sample mean, sample std), each [R, N]."""
    import jax
    import jax.numpy as jnp

    reward = s.reward

    def stats(params, inputs, key):
        def one(params):
            mode = reward.mode(params, inputs)[..., 0]
            # The same noise at every input (common random numbers): smooth curves over the slice.
            draw = jax.vmap(lambda x, k: reward.sample(params, x[None], k)[0][0, 0], in_axes=(0, None))
            draws = jax.vmap(lambda k: draw(inputs, k))(jax.random.split(key, samples))
            return mode, jnp.mean(draws, 0), jnp.std(draws, 0)

        return jax.vmap(one)(params)

    return jax.jit(stats)


def suggested_reward(suggester, reward_actor_params, inputs, seed: int = 0):
    import jax
    import numpy as np

    out = suggester(reward_actor_params, jax.numpy.asarray(inputs), jax.random.PRNGKey(seed))
    return tuple(np.asarray(x) for x in jax.device_get(out))


def plot_reward_map(path, s: EvalSetup, axes, values, maps, runs, steps, title):
    """maps: {step: (mode, mean, std)} each [R, N]; writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    config = s.config
    labels = [f"run {r} (seed {config.grid[r][0]}, β {config.grid[r][1]:g}"
              + (f", {config.run_variant_label(r)})" if config.variants else ")") for r in runs]
    if len(axes) == 1:
        many_steps = len(steps) > 1
        panels = len(runs) if many_steps else 1
        cols = min(panels, 3)
        rows = -(-panels // cols)
        fig, ax = plt.subplots(rows, cols, figsize=(5.5 * cols, 4 * rows), squeeze=False, sharey=True)
        ax = ax.ravel()
        for a in ax[panels:]:
            a.axis("off")
        colors = plt.cm.viridis(np.linspace(0, 0.9, max(len(steps), len(runs))))
        for i in range(len(runs)):
            a = ax[i if many_steps else 0]
            for k, step in enumerate(steps):
                _, mean, std = maps[step]
                color = colors[k if many_steps else i]
                label = f"env step {step}" if many_steps else labels[i]
                mode = maps[step][0]
                a.plot(values[0], mode[i], color=color, label=label)
                a.fill_between(values[0], mean[i] - std[i], mean[i] + std[i], color=color, alpha=0.15, lw=0)
            a.set_xlabel(axes[0].label)
            if many_steps:
                a.set_title(labels[i], fontsize=9)
            a.axhline(0.0, color="grey", lw=0.5)
        for a in ax[:panels:cols]:
            a.set_ylabel("suggested reward: mode (line),\nsamples' mean ± std (band)", fontsize=8)
        ax[panels - 1].legend(fontsize=8)
    else:
        fig, ax = plt.subplots(len(steps), len(runs), figsize=(4.5 * len(runs), 3.8 * len(steps)), squeeze=False)
        extent = (axes[0].low, axes[0].high, axes[1].low, axes[1].high)
        shape = (len(values[0]), len(values[1]))
        for k, step in enumerate(steps):
            _, mean, _ = maps[step]
            for i in range(len(runs)):
                a = ax[k, i]
                im = a.imshow(mean[i].reshape(shape).T, origin="lower", extent=extent, aspect="auto", cmap="coolwarm")
                a.set_title(f"{labels[i]}, env step {step}", fontsize=8)
                a.set_xlabel(axes[0].label, fontsize=8)
                a.set_ylabel(axes[1].label, fontsize=8)
                fig.colorbar(im, ax=a, label="suggested reward (mean)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- the command ------------------------------------------------------------------------------------
