"""The evaluation command: evaluation, rendering and the reward agent's map of trained runs.

    python -m relara_jax.evaluate run=<run_dir> [step=<env steps>] [episodes=10] [runs=[0,1]] [out=<path>]
    python -m relara_jax.evaluate run=<run_dir> render=true [runs=[0]] [format=gif|mp4] [video_dir=<dir>|video=<file>]
    python -m relara_jax.evaluate run=<run_dir> reward_map=true [steps=[...]|steps=all] [velocity=0.0]

Loads both agents' actor parameters from a checkpoint (the newest, or the one at `step=`,
in env steps per run) and runs `episodes` episodes of the deterministic policy
(`AgentNetworks.mode`) for every selected run of the sweep, all in one jitted program
(vmapped over runs and episodes; every run sees the same start states, drawn from
`eval_seed`). Episodes end at the first termination or at the task's time limit; nothing
resets. It prints a table (run, seed, β, return mean ± std, success rate, length) and
writes it as JSON (`out=`, default `<run_dir>/eval_<step>.json`, tagged `_runs0-1`, `_ep5`,
`_seed3` when those differ from the defaults). `episodes=0` skips it.

- `render=true` writes episode 0 of each selected run as a GIF (MP4 with `format=mp4` and
  imageio-ffmpeg) to `<run_dir>/videos/` (or `video_dir=`; `video=<file.gif>` names the file
  of a single selected run and implies render=true): MuJoCo's offscreen renderer for
  the MJX tasks (MUJOCO_GL: EGL with a GPU, OSMesa on CPU; see `relara_jax.render`), a
  matplotlib drawing for mountain_car. Options: `width=480 height=360 fps=<1/dt>
  max_frames=400 camera=auto|<name>`.
- `reward_map=true` plots the reward agent's suggested reward (its deterministic mode, and
  the mean ± std of `samples=256` sampled suggestions) over a slice of the state space and writes
  `<run_dir>/reward_map_<step>.png` and `.json`. On mountain_car: vs car position at
  `velocity=0.0` and `action=0.0` (the paper's Figure 4); `steps=[...]` or `steps=all`
  overlays several checkpoints. Elsewhere the slice runs over the appended goal entries
  (ant: achieved distance or speed × torso height; height tasks: the torso height) with the
  other observation entries at a reset state; `dims=[i,j]` and `ranges=[[lo,hi],[lo,hi]]`
  pick other entries. Refused for runs trained without a reward agent.

Bad input (unknown key, missing run directory or checkpoint, a corrupt checkpoint, a run
index out of range) fails with one line and exit code 2 before anything compiles.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import sys
from typing import Any

from relara_jax.evaluation import abstract_actors, evaluate_actors, format_table, select_runs, setup, summary_rows
from relara_jax.reward_map import (
    custom_slice,
    default_slice,
    make_suggester,
    plot_reward_map,
    slice_inputs,
    suggested_reward,
)

DEFAULTS: dict[str, Any] = {
    "run": None,
    "step": "latest",
    "episodes": 10,
    "runs": "all",
    "eval_seed": 0,
    "out": None,
    "render": False,
    "format": "gif",
    "video_dir": None,
    "video": None,
    "width": 480,
    "height": 360,
    "fps": None,
    "max_frames": 400,
    "camera": "auto",
    "reward_map": False,
    "steps": None,
    "velocity": 0.0,
    "action": 0.0,
    "dims": None,
    "ranges": None,
    "points": None,
    "samples": 256,
}
TEXT_KEYS = ("run", "out", "video_dir", "video", "camera", "format")


def _wants_render(argv) -> bool:
    for arg in argv:
        key, _, value = arg.partition("=")
        if key.strip() == "video" or (key.strip() == "render" and value.strip().lower() in ("true", "1", "yes", "on")):
            return True
    return False


def _bool(opts, key):
    value = opts[key]
    if not isinstance(value, bool):
        raise _config_error(f"{key} must be true or false, got {value!r}")
    return value


def _int(opts, key, low=None, allow_none=False):
    value = opts[key]
    if allow_none and value is None:
        return None
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or (low is not None and value < low):
        raise _config_error(f"{key} must be an integer{f' >= {low}' if low is not None else ''}, got {value!r}")
    return value


def _float(opts, key):
    value = opts[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _config_error(f"{key} must be a number, got {value!r}")
    return float(value)


def _config_error(message):
    from relara_jax.config import ConfigError

    return ConfigError(message)


def parse_args(argv) -> dict[str, Any]:
    from relara_jax.cli import parse_key_values

    opts = {**DEFAULTS, **parse_key_values(argv, valid=list(DEFAULTS), text_keys=TEXT_KEYS)}
    if not opts["run"]:
        raise _config_error("run= is required: python -m relara_jax.evaluate run=runs/<env>-<date>-<time>")
    for key in ("render", "reward_map"):
        opts[key] = _bool(opts, key)
    opts["episodes"] = _int(opts, "episodes", 0)
    opts["eval_seed"] = _int(opts, "eval_seed", 0)
    for key in ("width", "height"):
        opts[key] = _int(opts, key, 16)
    opts["max_frames"] = _int(opts, "max_frames", 0)
    opts["samples"] = _int(opts, "samples", 1)
    opts["points"] = _int(opts, "points", 2, allow_none=True)
    for key in ("velocity", "action"):
        opts[key] = _float(opts, key)
    if opts["fps"] is not None:
        opts["fps"] = _float(opts, "fps")
        if opts["fps"] <= 0:
            raise _config_error(f"fps must be positive, got {opts['fps']}")
    if opts["step"] not in ("latest", None):
        opts["step"] = _int(opts, "step", 0)
    else:
        opts["step"] = None
    if opts["video"] is not None:
        ext = os.path.splitext(opts["video"])[1].lstrip(".").lower()
        if ext not in ("gif", "mp4"):
            raise _config_error(f"video must name a .gif or .mp4 file, got {opts['video']!r}")
        opts["format"], opts["render"] = ext, True
    if opts["render"] and opts["episodes"] == 0:
        raise _config_error("render=true renders episode 0 of the evaluation: episodes must be at least 1")
    return opts


def default_eval_name(step, runs, num_runs, opts) -> str:
    """`eval_<step>.json`, tagged with whatever differs from the defaults, so that evaluations
    of other runs, episode counts or start states never overwrite each other."""
    name = f"eval_{step}"
    if list(runs) != list(range(num_runs)):
        name += "_runs" + "-".join(map(str, runs))
    if opts["episodes"] != DEFAULTS["episodes"]:
        name += f"_ep{opts['episodes']}"
    if opts["eval_seed"] != DEFAULTS["eval_seed"]:
        name += f"_seed{opts['eval_seed']}"
    return name + ".json"


def _validate_runs(opts, config) -> list[int]:
    runs = opts["runs"]
    if runs == "all":
        return list(range(config.num_runs))
    runs = runs if isinstance(runs, list) else [runs]
    grid = ", ".join(f"{i}: seed {s} {config.row_key} {b:g}" for i, (s, b) in enumerate(config.grid))
    if not runs or any(isinstance(r, bool) or not isinstance(r, int) or not 0 <= r < config.num_runs for r in runs) \
            or len(set(runs)) != len(runs):
        raise _config_error(f"runs must list distinct run indices of the sweep ({grid}); got {opts['runs']!r}")
    return runs


def _validate_steps(opts, run_dir, step) -> list[int]:
    from relara_jax import checkpoint

    steps = opts["steps"]
    if steps is None:
        return [step]
    if steps == "all":
        return checkpoint.list_steps(run_dir)
    steps = steps if isinstance(steps, list) else [steps]
    return [checkpoint.select_step(run_dir, int(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else x)
            for x in steps]


def main(argv: list[str]) -> int:
    if _wants_render(argv):
        from relara_jax.render import choose_gl_backend

        choose_gl_backend()  # before anything imports mujoco
    opts = parse_args(argv)
    from relara_jax import checkpoint, render
    from relara_jax.cli import setup_compilation_cache

    run_dir = opts["run"]
    config = checkpoint.load_run_config(run_dir)
    step = checkpoint.select_step(run_dir, opts["step"])
    runs = _validate_runs(opts, config)
    steps = _validate_steps(opts, run_dir, step) if opts["reward_map"] else [step]
    if opts["reward_map"] and not config.reward_agent.enabled:
        why = "reward_agent.enabled=false" if config.algorithm.sac_agents else f"algo={config.algo}"
        raise _config_error(f"run {run_dir} was trained without a reward agent ({why}): "
                            "there is no suggested reward to map")
    if opts["render"]:
        render.check_format(opts["format"])
        if opts["video"] is not None and len(runs) != 1:
            raise _config_error(f"video= writes one file: select one run with runs=[i] (the sweep has {config.num_runs})")
    setup_compilation_cache()
    import numpy as np

    s = setup(config)
    is_mjx = hasattr(s.task, "sys")
    if opts["render"] and is_mjx:
        render.check_backend(s.task.mj_model)  # a missing GL backend fails before anything compiles
    axes = None
    if opts["reward_map"]:
        axes = default_slice(s) if opts["dims"] is None else custom_slice(s, opts["dims"], opts["ranges"])
    manager = checkpoint.Checkpointer(run_dir, read_only=True)
    try:
        abstract = abstract_actors(s)
        loaded = {x: manager.restore_actors(x, abstract)[0] for x in sorted(set(steps) | {step})}
    finally:
        manager.close()
    out_files = []

    if opts["episodes"]:
        actors = select_runs(loaded[step]["policy_agent"], runs)
        stats, frames = evaluate_actors(s, actors, opts["episodes"], opts["eval_seed"], record=opts["render"])
        rows = summary_rows(config, runs, stats)
        print(f"evaluation of {run_dir} at env step {step} ({config.env}): {opts['episodes']} deterministic "
              f"episode(s) per run, eval_seed {opts['eval_seed']}")
        print(format_table(rows, config.row_key))
        out = opts["out"] or os.path.join(run_dir, default_eval_name(step, runs, config.num_runs, opts))
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with open(out, "w") as f:
            json.dump({"run_dir": run_dir, "env": config.env, "step": step, "episodes": opts["episodes"],
                       "eval_seed": opts["eval_seed"], "episode_length": s.episode_length, "runs": rows}, f, indent=2)
        out_files.append(out)

        if opts["render"]:
            video_dir = opts["video_dir"] or os.path.join(run_dir, "videos")
            dt = float(getattr(s.task, "dt", 0.05)) if is_mjx else 0.02
            fps = opts["fps"] or min(50.0, 1.0 / dt)
            for i, run in enumerate(runs):
                live = np.asarray(frames["live"][i], bool)
                count = int(live.sum())  # the start state, then each step of the episode
                idx = render.subsample(count, opts["max_frames"])
                if is_mjx:
                    images = render.render_qpos(s.task.mj_model, frames["qpos"][i][:count][idx],
                                                opts["width"], opts["height"], opts["camera"])
                else:
                    images = render.render_mountain_car(frames["obs"][i][:count, 0][idx], s.task.config,
                                                        opts["width"], opts["height"])
                if render.is_blank(images):
                    print(f"warning: the frames of run {run} look blank (one colour); check MUJOCO_GL", file=sys.stderr)
                path = opts["video"] or os.path.join(video_dir, f"{config.env}_step{step}_run{run}.{opts['format']}")
                render.write_video(path, images, fps)
                print(f"run {run}: {count - 1} steps, {len(images)} frames -> {path}")
                out_files.append(path)

    if opts["reward_map"]:
        points = opts["points"] or (181 if len(axes) == 1 else 41)
        inputs, values = slice_inputs(s, axes, points, opts["velocity"], opts["action"], opts["eval_seed"])
        suggester = make_suggester(s, opts["samples"])
        maps = {x: suggested_reward(suggester, select_runs(loaded[x]["reward_agent"], runs), inputs, opts["eval_seed"])
                for x in steps}
        last = steps[-1]
        base = os.path.splitext(opts["out"])[0] + "_reward_map" if opts["out"] else os.path.join(run_dir, f"reward_map_{last}")
        if config.env == "mountain_car":
            fixed = "" if any(1 in a.indices for a in axes) else f"velocity {opts['velocity']:g}, "
        else:
            fixed = "other entries at a reset state, "
        action = f"action {opts['action']:g}" if config.reward_agent.input == "sa" else "state-only reward agent"
        title = f"{config.env}: suggested reward ({fixed}{action})"
        plot_reward_map(base + ".png", s, axes, values, maps, runs, steps, title)
        with open(base + ".json", "w") as f:
            json.dump({
                "run_dir": run_dir, "env": config.env, "steps": steps, "runs": runs,
                "axes": [{"indices": list(a.indices), "low": a.low, "high": a.high, "label": a.label} for a in axes],
                "values": [v.tolist() for v in values], "velocity": opts["velocity"], "action": opts["action"],
                "maps": {str(x): {"mode": m[0].tolist(), "mean": m[1].tolist(), "std": m[2].tolist()} for x, m in maps.items()},
            }, f)
        print(f"reward map over {', '.join(a.label for a in axes)} at env step(s) {', '.join(map(str, steps))} -> {base}.png")
        out_files += [base + ".png", base + ".json"]
    if out_files:
        print("wrote: " + " ".join(shlex.quote(p) for p in out_files))
    else:
        print("nothing to do: episodes=0 without reward_map=true")
    return 0


def usage(_other_args: list[str]) -> str:
    return "usage: " + __doc__.strip()


if __name__ == "__main__":
    if _wants_render(sys.argv[1:]):
        from relara_jax.render import choose_gl_backend

        choose_gl_backend()  # relara_jax.cli imports mujoco (through relara_jax.config)
    from relara_jax.cli import exit_cli, run_cli

    exit_cli(run_cli(main, usage=usage))
