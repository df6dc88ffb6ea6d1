"""Resuming a run: what continues, from which checkpoint, with which settings, all checked
before anything is built or compiled (`python -m relara_jax.train resume=<run_dir>`).

A resume keeps the stored config; only `SAFE_ON_RESUME` may change. It starts from the newest
kept checkpoint, falls back to the newest valid one when that is corrupt, or takes the one
`resume_step=` names.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from typing import Any

from relara_jax.algos import module_of
from relara_jax.checkpoint import CHECKPOINT_DIR, Checkpointer, list_steps, load_run_config, pin_task_definitions
from relara_jax.config import ConfigError, TrainConfig

SAFE_ON_RESUME = ("total_steps", "checkpoint_every", "keep_checkpoints", "progress", "tensorboard")
LOCATION_KEYS = ("out_dir", "run_name")


def _flat(d: Mapping, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and key != "env_overrides":
            out.update(_flat(value, name + "."))
        else:
            out[name] = value
    return out


def config_changes(old: TrainConfig, new: TrainConfig) -> dict[str, list]:
    """{dotted key: [old, new]} for every setting that differs."""
    a, b = _flat(old.to_dict()), _flat(new.to_dict())
    return {k: [a.get(k), b.get(k)] for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def apply_overrides(base: TrainConfig, overrides: Mapping[str, Any]) -> TrainConfig:
    """`base` with command-line style overrides (`total_steps=2e6`, `env.overrides.threshold=2`, `seed=[0,1]`)."""
    raw = base.to_dict()
    for key, value in overrides.items():
        parts = key.split(".")
        if parts[0] == "seed":
            parts[0] = "seeds"
        elif parts[0] == "beta":
            parts[0] = "betas"
        if parts == ["env"] and isinstance(value, str):
            raw["env"] = value
            continue
        if parts[0] == "env":
            if parts[1:2] == ["name"] and len(parts) == 2:
                raw["env"] = value
                continue
            if parts[1:2] == ["overrides"] and len(parts) == 3:
                raw["env_overrides"] = {**raw["env_overrides"], parts[2]: value}
                continue
            raise ConfigError(f"unknown key {key!r}; under env the valid keys are env=<name> and env.overrides.<key>")
        if parts == ["reward_agent"] and value in ("on", "off", True, False):
            raw["reward_agent"] = {**raw["reward_agent"], "enabled": value in ("on", True)}
            continue
        node = raw
        for name in parts[:-1]:
            if not isinstance(node.get(name), dict):
                raise ConfigError(f"unknown key {key!r}")
            node = node[name]
        node[parts[-1]] = value
    return TrainConfig.from_dict(raw)


@dataclasses.dataclass(frozen=True)
class ResumePlan:
    """What a resume continues: checked before anything is built or compiled."""

    run_dir: str
    config: TrainConfig  # the config to continue with (stored + safe changes; out_dir/run_name = run_dir)
    changes: dict[str, list]  # {key: [stored, new]} of the safe changes made now
    step: int  # env steps per run of the checkpoint
    chunk: int  # chunks the checkpoint completed
    metrics_rows: int  # rows the metrics files held when it was written
    # The older checkpoints to fall back to, newest first, if this one's arrays turn out corrupt
    # when they are read (none when resume_step= picked it), and the newer ones already found
    # corrupt: (step, the error's line).
    older: tuple[int, ...] = ()
    corrupt: tuple[tuple[int, str], ...] = ()


def _located(config: TrainConfig, run_dir: str) -> TrainConfig:
    run_dir = os.path.normpath(run_dir)
    return config.replace(out_dir=os.path.dirname(run_dir) or ".", run_name=os.path.basename(run_dir))


def plan_resume(run_dir: str, overrides: Mapping[str, Any] | None = None) -> ResumePlan:
    """Checks a run directory, its config, its newest checkpoint's metadata and the overrides.

    Refuses, with one line each: a missing or foreign directory, a missing or corrupt
    checkpoint, another env, and any change but `SAFE_ON_RESUME`. `resume_step=<env steps>`
    among the overrides picks a kept checkpoint; without it, a newest checkpoint whose metadata
    cannot be read is passed over for the newest one that can."""
    overrides = dict(overrides or {})
    asked_step = overrides.pop("resume_step", None)
    stored = load_run_config(run_dir)
    if "env" in overrides or "env.name" in overrides:
        asked = overrides.get("env", overrides.get("env.name"))
        if asked != stored.env:
            raise ConfigError(
                f"run directory {run_dir} holds a {stored.env} run, not {asked}; a resume continues the stored env "
                f"(drop env={asked})"
            )
    for key in LOCATION_KEYS:
        if key in overrides:
            raise ConfigError(f"{key} cannot be set on resume: the run directory is the one given by resume=")
    candidates = _resume_candidates(run_dir, asked_step)
    corrupt = []
    manager = Checkpointer(run_dir, read_only=True)
    try:
        for step in candidates:
            try:
                meta = manager.meta(step)
                break
            except ConfigError as error:
                if asked_step is not None:
                    raise
                corrupt.append((step, str(error)))
        else:
            raise ConfigError(corrupt[0][1] + (f"; no older checkpoint of {run_dir} can be read either" if len(corrupt) > 1 else ""))
    finally:
        manager.close()
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            has_record = "task" in json.load(f)
        trained = TrainConfig.from_dict(pin_task_definitions(meta["config"], has_record))
    except (ConfigError, KeyError, TypeError, ValueError) as error:
        raise ConfigError(f"checkpoint at env step {step} in {run_dir} has an invalid config: {error}") from None
    new = _located(apply_overrides(stored, overrides), run_dir)
    unsafe = [k for k in config_changes(_located(trained, run_dir), new) if k not in SAFE_ON_RESUME]
    if unsafe:
        raise ConfigError(
            f"resume cannot change {', '.join(unsafe)}: that would change the compiled program or the state's shapes, "
            f"so the run would not continue as it was; settings a resume may change: {', '.join(SAFE_ON_RESUME)}"
        )
    if new.total_steps != trained.total_steps and new.reward_agent.active != "always":
        raise ConfigError(
            f"resume cannot change total_steps of this run: reward_agent.active={new.reward_agent.active} switches the "
            "shaping at total_steps/2, which is compiled into the program"
        )
    fixed = getattr(module_of(new.algo), "fixed_total_steps", lambda _config: None)(new)
    if new.total_steps != trained.total_steps and fixed:
        raise ConfigError(
            f"resume cannot change total_steps of this {new.algo} run: {fixed}, so a new total would change the "
            "schedule of the steps already trained"
        )
    chunk = int(meta["chunk"])
    if new.num_chunks < chunk:
        raise ConfigError(
            f"total_steps={new.total_steps} is below the {int(meta['env_steps'])} env steps per run that the checkpoint "
            "already holds"
        )
    if new.num_chunks == chunk:
        raise ConfigError(
            f"run {run_dir} is complete at {int(meta['env_steps'])} env steps per run (total_steps={new.total_steps}); "
            "pass a larger total_steps= to extend it"
        )
    probe = os.path.join(run_dir, ".write-test")
    try:
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as error:
        raise ConfigError(f"run directory {run_dir} is not writable: {error.strerror or error}") from None
    changes = {k: v for k, v in config_changes(_located(stored, run_dir), new).items() if k not in LOCATION_KEYS}
    return ResumePlan(run_dir=run_dir, config=new, changes=changes, step=step, chunk=chunk,
                      metrics_rows=int(meta.get("metrics_rows", 0)),
                      older=tuple(candidates[candidates.index(step) + 1:]), corrupt=tuple(corrupt))


def _resume_candidates(run_dir: str, asked: Any) -> list[int]:
    """The checkpoints a resume may start from, newest first: all kept ones, or the one asked for."""
    steps = list_steps(run_dir)
    if not steps:
        raise ConfigError(
            f"{run_dir} has no checkpoint ({CHECKPOINT_DIR}/ is empty or missing): the run stopped before its first one, "
            "so it cannot be resumed; run its command again with overwrite=true to start it again in place"
        )
    if asked is None:
        return steps[::-1]
    if isinstance(asked, float) and asked.is_integer():
        asked = int(asked)
    if isinstance(asked, bool) or asked not in steps:
        raise ConfigError(f"resume_step={asked}: {run_dir} keeps no checkpoint there; kept checkpoints (env steps): "
                          f"{', '.join(map(str, steps))}")
    return [asked]
