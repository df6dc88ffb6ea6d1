"""Full-state checkpoints with orbax, and the checks a resume or an evaluation makes first.

A checkpoint holds the whole `TrainState` of every run of the sweep: both agents' parameters,
target parameters and optimiser states, both α and their optimiser states, both replay
buffers, the env states, the PRNG keys and the shared counters. They live in
`<run_dir>/checkpoints/<env steps>/`, written by an `orbax.checkpoint.CheckpointManager`
every `checkpoint_every` chunks, at the end and on a stop; the newest `keep_checkpoints`
are kept. Orbax writes each one into a temporary folder and renames it when complete, so
a crash during a save leaves the earlier checkpoints as they were.

Each checkpoint has three items:
- `state`: the TrainState as a nested dict of arrays named by their pytree paths
  (`runs/policy_agent/actor_params/params/...`), so no custom pytree node reaches orbax;
- `actors`: both agents' actor parameters again (small), so an evaluation restores only them;
- `meta` (JSON): chunks done, env steps per run, the config, the metrics-file row count, a
  digest of the state's structure and two 32-bit checksums per array. Orbax does not notice
  flipped bits in its data files; the checksums do, and a restore refuses such a checkpoint.

Saves are synchronous: the next chunk donates the state's buffers, so a save must have read
them before `Trainer.chunk` runs again.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import gc
import hashlib
import inspect
import json
import logging
import os
import sys
import warnings
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from relara_jax.config import ConfigError, TrainConfig

CHECKPOINT_DIR = "checkpoints"
FORMAT = 1
ITEMS = ("state", "actors", "meta")
# Settings a resume may change: they change neither the compiled chunk nor the state's shapes
# (`total_steps` only the number of chunks, unless the shaping schedule depends on it).
_read_failed = False  # a restore failed: orbax may still have reads in flight (see cli.exit_cli)
_filtering = False  # the filters of `_filter_stray_reads` are in place


def read_failed() -> bool:
    return _read_failed


def _filter_stray_reads() -> None:
    """When a restore fails, orbax leaves its other reads suspended in a closed event loop.
    Tensorstore finishing one of them raises "Event loop is closed" in its own thread, at once
    or much later, and the garbage collector closing one makes it raise "Encountered error
    while reading array index" from the GeneratorExit: each is printed with pages of traceback
    whenever it happens, even during a later, unrelated call. The restore's error says it all,
    so those reports, and only those, are dropped. This filter goes in before the first restore,
    since the first report can come before the failure reaches us."""
    global _filtering
    if _filtering:
        return
    _filtering = True
    unraisable = sys.unraisablehook
    sys.unraisablehook = lambda info: None if _stray_unraisable(info) else unraisable(info)


def _note_failed_read() -> None:
    """Marks that a restore failed. From then on, an uncaught "Event loop is closed" is dropped
    too, and asyncio's "Task was destroyed but it is pending!" log: both are orphaned reads',
    and a caller's own crash with that message is never hidden before a restore has failed."""
    global _read_failed
    if not _read_failed:
        excepthook = sys.excepthook
        sys.excepthook = lambda kind, exc, tb: None if _stray(exc) else excepthook(kind, exc, tb)
        logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    _read_failed = True
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gc.collect()


def _stray(exc) -> bool:
    return isinstance(exc, RuntimeError) and "Event loop is closed" in str(exc)


def _stray_unraisable(info) -> bool:
    """An orphaned read: a callback into the closed loop, a coroutine never awaited, or a
    suspended coroutine that raised when it was closed."""
    if _stray(info.exc_value):
        return True
    if info.exc_type is RuntimeWarning and "never awaited" in str(info.exc_value):
        return True
    closed = info.exc_value is not None and isinstance(info.exc_value.__cause__ or info.exc_value.__context__, GeneratorExit)
    return inspect.iscoroutine(info.object) and closed


# -- pytree <-> nested dict ------------------------------------------------------------------
def _key_name(entry) -> str:
    for attr in ("name", "key", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def leaf_paths(tree) -> list[tuple[str, ...]]:
    """The path of every leaf of `tree` as a tuple of names, in flattening order."""
    return [tuple(_key_name(k) for k in path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _empty(leaf) -> bool:
    """Zero-size arrays (MJX keeps some in its Data) are not stored: some orbax versions refuse them."""
    return int(np.prod(np.shape(leaf))) == 0


def to_nested(tree) -> dict:
    """The non-empty leaves of `tree` as a nested dict keyed by their path names."""
    out: dict = {}
    for path, leaf in zip(leaf_paths(tree), jax.tree.leaves(tree), strict=True):
        if _empty(leaf):
            continue
        node = out
        for name in path[:-1]:
            node = node.setdefault(name, {})
        if path[-1] in node:
            raise ValueError(f"two leaves share the checkpoint path {'/'.join(path)}")
        node[path[-1]] = leaf
    return out


def from_nested(nested: Mapping, like):
    """Rebuilds a pytree shaped like `like` from `to_nested`'s dict."""
    leaves = []
    for path, template in zip(leaf_paths(like), jax.tree.leaves(like), strict=True):
        if _empty(template):
            leaves.append(jnp.zeros(np.shape(template), template.dtype))
            continue
        node = nested
        for name in path:
            node = node[name]
        leaves.append(node)
    return jax.tree.unflatten(jax.tree.structure(like), leaves)


def structure_digest(tree) -> str:
    """A digest of the paths, shapes and dtypes of `tree`'s leaves."""
    lines = [f"{'/'.join(p)} {tuple(x.shape)} {np.dtype(x.dtype).name}" for p, x in zip(leaf_paths(tree), jax.tree.leaves(tree), strict=True)]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:16]


# -- checksums ---------------------------------------------------------------------------------
def _words(x):
    x = jnp.asarray(x)
    if x.dtype == jnp.bool_:
        return x.astype(jnp.uint32).ravel()
    size = np.dtype(x.dtype).itemsize
    unsigned = {1: jnp.uint8, 2: jnp.uint16, 4: jnp.uint32, 8: jnp.uint32}[size]
    return jax.lax.bitcast_convert_type(x, unsigned).astype(jnp.uint32).ravel()


@jax.jit
def _checksums(leaves):
    """Two wrapping 32-bit sums per array: of its words, and of its words times an odd weight
    per position. Any single flipped bit changes both."""
    out = []
    for leaf in leaves:
        w = _words(leaf)
        weight = jnp.arange(w.shape[0], dtype=jnp.uint32) * jnp.uint32(0x9E3779B1) | jnp.uint32(1)
        out.append(jnp.stack([jnp.sum(w, dtype=jnp.uint32), jnp.sum(w * weight, dtype=jnp.uint32)]))
    return jnp.stack(out) if out else jnp.zeros((0, 2), jnp.uint32)


def checksums(tree) -> dict[str, list[int]]:
    values = np.asarray(jax.device_get(_checksums(jax.tree.leaves(tree))))
    return {"/".join(p): [int(a), int(b)] for p, (a, b) in zip(leaf_paths(tree), values, strict=True)}


# -- the state's pieces --------------------------------------------------------------------------
def actors_of(state) -> dict:
    """Both agents' actor parameters ([runs, ...] leaves); the reward agent's only when it exists.
    A run that normalises its observations gives each as `{"net": ..., "obs_norm": ...}`, the
    parameters of `networks.Normalized`."""
    obs_norm = getattr(state.runs, "obs_norm", None)

    def actor(params):
        return params if obs_norm is None else {"net": params, "obs_norm": obs_norm}

    out = {"policy_agent": actor(state.runs.policy_agent.actor_params)}
    if state.runs.reward_agent is not None:
        out["reward_agent"] = actor(state.runs.reward_agent.actor_params)
    return out


def abstract_state(trainer, mesh=None):
    """The TrainState's shapes, dtypes and shardings, without computing it."""
    from relara_jax.algos import run_keys
    from relara_jax.loop import state_shardings

    shapes = jax.eval_shape(trainer.init, *run_keys(trainer.config))
    if mesh is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        shardings = jax.tree.map(lambda _: sharding, shapes)
    else:
        shardings = state_shardings(shapes, mesh)
    return jax.tree.map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), shapes, shardings)


@contextlib.contextmanager
def _quiet_absl():
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _one_line(error: BaseException, limit: int = 200) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    for noise in (" See full TensorStore details", " [tensorstore_spec"):
        text = text.split(noise)[0]
    return text if len(text) <= limit else text[: limit - 3] + "..."


def checkpoint_dir(run_dir: str) -> str:
    return os.path.join(run_dir, CHECKPOINT_DIR)


def list_steps(run_dir: str) -> list[int]:
    """Env steps of the complete checkpoints in `run_dir` (temporary folders of an unfinished save are skipped)."""
    root = checkpoint_dir(run_dir)
    if not os.path.isdir(root):
        return []
    return sorted(int(name) for name in os.listdir(root) if name.isdigit() and os.path.isdir(os.path.join(root, name)))


# -- the manager -------------------------------------------------------------------------------------
class Checkpointer:
    """Saves and restores full-state checkpoints of one run directory. Steps are env steps per run."""

    def __init__(self, run_dir: str, keep: int = 3, read_only: bool = False):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.run_dir = run_dir
        self.directory = os.path.abspath(checkpoint_dir(run_dir))
        self._shown = checkpoint_dir(run_dir)  # the path as the user gave it, for messages
        options = dict(enable_async_checkpointing=False)
        if read_only:
            options.update(read_only=True, create=False)
        else:
            options.update(max_to_keep=keep, create=True, cleanup_tmp_directories=True)
        with _quiet_absl():
            self._manager = ocp.CheckpointManager(
                self.directory, options=ocp.CheckpointManagerOptions(**options), item_names=ITEMS
            )

    def steps(self) -> list[int]:
        return sorted(int(s) for s in self._manager.all_steps())

    def latest(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    def save(self, env_steps: int, state, meta: dict[str, Any]) -> None:
        ocp = self._ocp
        meta = dict(meta, format=FORMAT, env_steps=int(env_steps), structure=structure_digest(state),
                    checksums=checksums(state), actor_checksums=checksums(actors_of(state)),
                    time=_dt.datetime.now().isoformat(timespec="seconds"))
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(to_nested(state)),
            actors=ocp.args.StandardSave(to_nested(actors_of(state))),
            meta=ocp.args.JsonSave(meta),
        )
        self._manager.save(int(env_steps), args=args, force=True)
        self._manager.wait_until_finished()  # the arrays are read before the next chunk donates them

    def _restore(self, step: int, **items):
        ocp = self._ocp
        where = os.path.join(self._shown, str(step))
        _filter_stray_reads()
        try:
            with _quiet_absl():
                return self._manager.restore(int(step), args=ocp.args.Composite(**items))
        except Exception as error:  # orbax and tensorstore raise many kinds
            _note_failed_read()
            raise ConfigError(f"checkpoint {where} is corrupt or unreadable: {_one_line(error)}") from None

    def meta(self, step: int) -> dict[str, Any]:
        meta = self._restore(step, meta=self._ocp.args.JsonRestore())["meta"]
        if not isinstance(meta, Mapping) or meta.get("format") != FORMAT or "chunk" not in meta:
            raise ConfigError(f"checkpoint {os.path.join(self._shown, str(step))} has no valid metadata")
        return dict(meta)

    def _check(self, step, tree, expected, what):
        got = checksums(tree)
        bad = [name for name, value in got.items() if expected.get(name) != value]
        if bad:
            raise ConfigError(
                f"checkpoint {os.path.join(self._shown, str(step))} is corrupt: {what} array {bad[0]} "
                f"does not match its checksum{f' ({len(bad)} arrays in all)' if len(bad) > 1 else ''}"
            )

    def restore(self, step: int, abstract):
        """The TrainState saved at `step`, with the shapes, dtypes and shardings of `abstract`."""
        meta = self.meta(step)
        if meta.get("structure") != structure_digest(abstract):
            raise ConfigError(
                f"checkpoint {os.path.join(self._shown, str(step))} holds a state of another structure than "
                "this config builds (different shapes or networks)"
            )
        nested = self._restore(step, state=self._ocp.args.StandardRestore(to_nested(abstract)))["state"]
        state = from_nested(nested, abstract)
        self._check(step, state, meta.get("checksums", {}), "state")
        return state, meta

    def restore_actors(self, step: int, abstract_actors) -> tuple[dict, dict]:
        """Only both agents' actor parameters (for evaluation), checked against their checksums."""
        meta = self.meta(step)
        nested = self._restore(step, actors=self._ocp.args.StandardRestore(to_nested(abstract_actors)))["actors"]
        actors = from_nested(nested, abstract_actors)
        self._check(step, actors, meta.get("actor_checksums", {}), "actor")
        return actors, meta

    def close(self) -> None:
        self._manager.close()


# -- run directories -------------------------------------------------------------------------------
# What a run written without a `task` record ran on: Brax's models, the humanoids' 45-number
# observation and the walker's unclipped velocities. Resuming it keeps those task settings.
_EARLIER_TASKS = {
    "ant": {"model": "brax"},
    "walker": {"model": "brax", "velocity_clip": 1e30},
    "humanoid": {"model": "brax", "observation": "positions"},
}


def pin_task_definitions(raw: dict, has_record: bool | None = None) -> dict:
    """A stored config, with the task settings its run used when its config.json predates the
    `task` record (see `runner.write_config`); the record itself is dropped. `has_record` says
    whether the run's config.json has the record (for a checkpoint's copy of the config, which
    never carries it); None reads it from `raw`."""
    raw = dict(raw)
    record = raw.pop("task", None)
    if (record is not None) if has_record is None else has_record:
        return raw
    env = raw.get("env")
    pinned = _EARLIER_TASKS.get(str(env).split("_")[0]) if isinstance(env, str) else None
    if pinned:
        raw["env_overrides"] = {**pinned, **dict(raw.get("env_overrides") or {})}
    return raw


def load_run_config(run_dir: str) -> TrainConfig:
    """The config stored in a run directory; a ConfigError names what is missing or wrong."""
    if not os.path.exists(run_dir):
        raise ConfigError(f"run directory {run_dir} does not exist")
    if not os.path.isdir(run_dir):
        raise ConfigError(f"{run_dir} is not a directory; pass a run directory (runs/<env>-<date>-<time>)")
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise ConfigError(f"{run_dir} is not a run directory: it has no config.json")
    try:
        with open(path) as f:
            raw = json.load(f)
    except (OSError, ValueError) as error:
        raise ConfigError(f"{path} is unreadable: {_one_line(error)}") from None
    try:
        return TrainConfig.from_dict(pin_task_definitions(raw))
    except ConfigError as error:
        raise ConfigError(f"{path} does not hold a valid config: {error}") from None
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{path} does not hold a valid config: {_one_line(error)}") from None


SUPERSEDED_CHECKPOINTS = "superseded_checkpoints"


def supersede_checkpoints(run_dir: str, after: int) -> str | None:
    """Moves the checkpoints newer than env step `after` to `<run_dir>/superseded_checkpoints/`
    (a resume from an older checkpoint writes those steps again; nothing written is lost).
    Returns that folder, or None when nothing was newer."""
    newer = [step for step in list_steps(run_dir) if step > after]
    if not newer:
        return None
    root = os.path.join(run_dir, SUPERSEDED_CHECKPOINTS)
    os.makedirs(root, exist_ok=True)
    for step in newer:
        target, copy = os.path.join(root, str(step)), 1
        while os.path.exists(target):  # one superseded before at this step
            target, copy = os.path.join(root, f"{step}-{copy}"), copy + 1
        os.replace(os.path.join(checkpoint_dir(run_dir), str(step)), target)
    return root


def select_step(run_dir: str, step: int | None = None) -> int:
    """The checkpoint step to load: `step` (env steps per run) or the newest."""
    steps = list_steps(run_dir)
    if not steps:
        raise ConfigError(
            f"{run_dir} has no checkpoint ({CHECKPOINT_DIR}/ is empty or missing): the run stopped before its first one"
        )
    if step is None:
        return steps[-1]
    if step not in steps:
        raise ConfigError(f"{run_dir} has no checkpoint at env step {step}; valid choices: {', '.join(map(str, steps))}")
    return step
