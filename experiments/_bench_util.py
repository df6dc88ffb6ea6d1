"""Shared helpers for the benchmark scripts of the `experiments` package.

- `time_calls`: warm up (twice by default), then the median of k timed calls, each ended by
  `jax.block_until_ready`, so asynchronous dispatch never hides device time.
- `TraceCounter`: counts how often a function is traced; a second trace of a jitted function
  means a retrace (for example a weak-typed input), and a benchmark that times it measures
  compilation instead of the work.
- `strong_types`: casts every leaf of a pytree to a strong dtype (Brax's `step` returns
  weak-typed float32 leaves where `reset` returns strong ones).
- `run_header` / `versions` / `card_name`: the card, the date and the library versions of a run.
- `CompileAhead` / `compile_trainer`: compile trainers in worker threads while the main
  thread runs earlier ones (XLA releases the GIL while it compiles), so a study of many
  programs pays for compilation roughly once instead of once per program.
- `write_section`: writes or replaces one named section of a Markdown file between
  `<!-- BEGIN name -->` and `<!-- END name -->`, so several scripts can share one document.

jax is imported inside the functions that need it, so that a script can import this module
before it has decided how jax should be initialised (platform, XLA flags).
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import importlib.metadata
import os
import platform
import re
import shutil
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from typing import Any

# The trainer sizes of a script's `--quick` (a CPU smoke test): tiny, but every update runs.
QUICK_SIZES = ["num_envs=4", "grad_steps=2", "chunk_steps=40", "policy_agent.batch_size=16",
               "reward_agent.batch_size=16", "policy_agent.buffer_size=400", "reward_agent.buffer_size=400",
               "policy_agent.burn_in=8", "reward_agent.burn_in=4"]


def display_command(script: str, argv: Sequence[str], repo: str) -> str:
    """`python -m <module> <argv>` for the script at `script` (a path in the repository, such as
    `experiments/studies.py`), with paths outside `repo` reduced to `<dir>/<last part>`."""
    import shlex

    def shown(path: str) -> str:
        rel = os.path.relpath(path, repo)
        return rel if not rel.startswith("..") else os.path.join("<dir>", os.path.basename(path.rstrip("/")))

    parts = []
    for a in argv:
        if os.path.isabs(a):
            a = shown(a)
        elif "=" in a and os.path.isabs(a.split("=", 1)[1]):
            k, v = a.split("=", 1)
            a = f"{k}={shown(v)}"
        parts.append(a)
    module = os.path.splitext(os.path.normpath(script))[0].replace(os.sep, ".")
    return f"python -m {module}" + ("" if not parts else " " + " ".join(shlex.quote(p) for p in parts))


# -- timing ---------------------------------------------------------------------------------


@dataclasses.dataclass
class Timing:
    """Wall-clock seconds of the warm-up calls and the timed calls of one benchmark."""

    warmup_s: list[float]
    times_s: list[float]

    @property
    def median_s(self) -> float:
        return statistics.median(self.times_s) if self.times_s else float("nan")

    @property
    def min_s(self) -> float:
        return min(self.times_s) if self.times_s else float("nan")

    @property
    def first_s(self) -> float:
        """The first call (the warm-up that pays one-time costs, compilation included if any)."""
        seq = self.warmup_s or self.times_s
        return seq[0] if seq else float("nan")

    def as_dict(self) -> dict[str, Any]:
        return {
            "warmup_s": self.warmup_s,
            "times_s": self.times_s,
            "median_s": self.median_s,
            "min_s": self.min_s,
        }


def block(tree: Any) -> Any:
    """Waits until every array in `tree` is computed; returns `tree`."""
    import jax

    return jax.block_until_ready(tree)


def time_calls(
    fn: Callable[..., Any],
    *args: Any,
    warmup: int = 2,
    repeats: int = 3,
    carry: bool = False,
    clock: Callable[[], float] = time.perf_counter,
) -> tuple[Timing, Any]:
    """Times `fn(*args)`: `warmup` untimed-for-the-median calls, then `repeats` timed calls.

    Each call is followed by `block_until_ready` on its output, inside the timed interval.
    With `carry=True` the output of a call (a tuple) becomes the arguments of the next one, for
    functions that advance a state (and may donate their inputs). Returns the `Timing` (the
    warm-up durations are kept too) and the output of the last call.
    """
    out = None
    warm, timed = [], []
    for i in range(warmup + repeats):
        t0 = clock()
        out = block(fn(*args))
        dt = clock() - t0
        (warm if i < warmup else timed).append(dt)
        if carry:
            args = tuple(out) if isinstance(out, (tuple, list)) else (out,)
    return Timing(warm, timed), out


def time_jitted(fn: Callable[..., Any], *args: Any, warmup: int = 2, repeats: int = 3) -> Timing:
    """`time_calls` for a jitted function called with the same arguments every time."""
    return time_calls(fn, *args, warmup=warmup, repeats=repeats)[0]


def time_training_physics(env_name: str, num_envs: int, steps: int = 100, repeats: int = 3) -> dict[str, float]:
    """Raw physics of `env_name` with the training wrappers at batch `num_envs`: a jitted scan of
    `steps` steps under uniform random actions, warmed up twice, the median of `repeats` calls."""
    import jax
    import jax.numpy as jnp

    from relara_jax import envs

    task = envs.make(env_name)
    env = envs.wrap_for_training(task, task.config.episode_length, num_envs)
    low, high = (jnp.asarray(b) for b in task.action_bounds)

    @jax.jit
    def rollout(state, key):
        def body(carry, k):
            action = jax.random.uniform(k, (num_envs, task.action_size), minval=low, maxval=high)
            return env.step(carry, action), None

        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    state = env.reset(jax.random.PRNGKey(0))
    timing, _ = time_calls(lambda s: (rollout(s, jax.random.PRNGKey(1)),), state, warmup=2, repeats=repeats, carry=True)
    return {"num_envs": num_envs, "ms_per_step": timing.median_s / steps * 1e3,
            "steps_per_s": num_envs * steps / timing.median_s}


class CompileAhead:
    """Runs a list of compile jobs (zero-argument callables) in a thread pool, ahead of use.

        ahead = CompileAhead([functools.partial(compile_trainer, c) for c in configs], workers=4)
        for i in range(len(configs)):
            (trainer, compiled, compile_s), job_s = ahead.get(i)  # waits; keeps `workers` more going

    `get(i)` first submits jobs up to `i + workers` (a window, so memory stays bounded), then
    waits for job `i`; `prefetch(n)` submits the first `n` at once. XLA releases the GIL while
    it compiles, so the pool works while the main thread trains or times. A job's seconds are
    wall time under the load of the others: an upper bound of a lone compile. A failed job
    re-raises in `get`.
    """

    def __init__(self, jobs: Sequence[Callable[[], Any]], workers: int = 4) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.jobs = list(jobs)
        self.workers = max(1, int(workers))
        self.pool = ThreadPoolExecutor(self.workers, thread_name_prefix="compile")
        self.futures: dict[int, Any] = {}

    def _timed(self, index: int):
        t0 = time.perf_counter()
        value = self.jobs[index]()
        return value, time.perf_counter() - t0

    def prefetch(self, count: int) -> None:
        """Submits every job below index `count` that is not submitted yet."""
        for index in range(min(count, len(self.jobs))):
            if index not in self.futures:
                self.futures[index] = self.pool.submit(self._timed, index)

    def wait_all(self) -> None:
        """Blocks until every submitted job has finished (failures re-raise later, in `get`)."""
        from concurrent.futures import wait

        wait(list(self.futures.values()))

    def get(self, index: int) -> tuple[Any, float]:
        self.prefetch(index + self.workers + 1)
        return self.futures[index].result()

    def close(self, wait: bool = True) -> None:
        """Cancels the jobs not yet started; with `wait`, waits for the running ones."""
        self.pool.shutdown(wait=wait, cancel_futures=True)


def compile_trainer(config, check_memory: bool = False, compiler_options: dict | None = None):
    """(trainer, compiled chunk, compile seconds) of `config`'s algorithm, compiled for a fresh
    state (`runner.lower_chunk`), what `runner.train(config, trainer=, compiled=)` accepts.
    With `check_memory`, buffers that cannot fit on the device are refused before compiling.
    `compiler_options` are XLA options for this compile only (`Lowered.compile(compiler_options=)`),
    so programs compiled with and without them can be timed in one process."""
    import jax

    from relara_jax import runner
    from relara_jax.algos import make_train

    trainer = make_train(config)
    if check_memory:
        runner.check_memory(trainer, jax.devices()[:1])
    t0 = time.perf_counter()
    compiled = runner.lower_chunk(trainer).compile(compiler_options=compiler_options or None)
    return trainer, compiled, time.perf_counter() - t0


def parse_compiler_options(text: str) -> dict[str, bool | int | str]:
    """`"xla_a=true xla_b=4 xla_c=FUSION,CUBLAS"` as XLA compile options: true/false become bools,
    integers ints, anything else stays a string. Raises ValueError on an item without `=`."""
    options: dict[str, bool | int | str] = {}
    for item in text.split():
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"XLA option {item!r} is not NAME=VALUE (e.g. xla_gpu_enable_triton_gemm=false)")
        if value.lower() in ("true", "false"):
            options[name] = value.lower() == "true"
        elif re.fullmatch(r"-?\d+", value):
            options[name] = int(value)
        else:
            options[name] = value
    if not options:
        raise ValueError("an empty set of XLA options")
    return options


def check_compiler_options(options: dict) -> None:
    """Compiles a tiny function with `options`, so that a misspelt option name fails in a second
    with XLA's own message ("No such compile option: ..."), before any trainer compiles."""
    import jax
    import jax.numpy as jnp

    try:
        jax.jit(lambda x: x @ x).lower(jnp.ones((2, 2))).compile(compiler_options=options)
    except Exception as error:
        raise ValueError(f"XLA rejects the options {options}: {str(error).splitlines()[0]}") from None


class TraceCounter:
    """Counts the traces of a function: wrap it before jitting.

        counter = TraceCounter()
        f = jax.jit(counter(step))
        f(x); f(x)
        assert counter.count == 1   # a 2 means the second call retraced (and recompiled)
    """

    def __init__(self) -> None:
        self.count = 0

    def __call__(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def traced(*args, **kwargs):
            self.count += 1
            return fn(*args, **kwargs)

        return traced

    def reset(self) -> None:
        self.count = 0


def strong_types(tree: Any) -> Any:
    """Casts every array leaf to its own dtype with `weak_type=False` (values unchanged)."""
    import jax
    import jax.numpy as jnp

    def cast(x):
        if not hasattr(x, "dtype") or jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return x
        return jnp.asarray(x, dtype=x.dtype)

    return jax.tree.map(cast, tree)


def weak_leaves(tree: Any) -> list[str]:
    """The key paths of the weak-typed leaves of `tree` (works on arrays and on avals)."""
    import jax

    return [
        jax.tree_util.keystr(path)
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree)
        if getattr(leaf, "weak_type", False)
    ]


# -- the run's header -------------------------------------------------------------------------


def versions(packages: Sequence[str] = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax")) -> dict[str, str]:
    """Installed versions of `packages` (from package metadata: nothing is imported)."""
    found = {"python": platform.python_version()}
    for name in packages:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return found


def card_name(use_jax: bool = True) -> str:
    """The accelerator's name: nvidia-smi's first GPU, else jax's device kind, else the CPU.

    With `use_jax=False` jax is never initialised (a process that only starts other processes
    must not take the GPU's memory).
    """
    if shutil.which("nvidia-smi"):
        try:
            out = subprocess.run(
                ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                capture_output=True, text=True, timeout=20, check=True,
            ).stdout.strip().splitlines()
            if out and out[0].strip():
                return out[0].strip() + (f" (x{len(out)})" if len(out) > 1 else "")
        except (OSError, subprocess.SubprocessError):
            pass
    if use_jax:
        try:
            import jax

            dev = jax.devices()[0]
            return f"{dev.device_kind} ({dev.platform})"
        except Exception:  # noqa: BLE001 - any backend failure just means "unknown"
            pass
    return f"CPU: {platform.processor() or platform.machine()} ({os.cpu_count()} cores)"


def program_runs(meta: dict) -> int:
    """The runs that a study sidecar's `train_s` covers: those of the merged program it trained in,
    or its own when it had a program to itself."""
    return meta.get("program", {}).get("num_runs", meta["num_runs"])


def utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def run_header(
    card: str | None = None,
    command: str | None = None,
    extra: dict[str, Any] | None = None,
    packages: Sequence[str] | None = None,
    date: str | None = None,
    package_versions: dict[str, str] | None = None,
) -> str:
    """A Markdown bullet list: card, date, library versions, command and any `extra` items.

    `date` and `package_versions` default to now and to what is installed (pass them to
    re-render the header of an earlier run).
    """
    card = card if card is not None else card_name()
    if package_versions is not None:
        vers = package_versions
    else:
        vers = versions(packages) if packages is not None else versions()
    lines = [
        f"- **Card:** {card}",
        f"- **Date:** {date or utc_now()}",
        "- **Versions:** " + ", ".join(f"{k} {v}" for k, v in vers.items()),
    ]
    if command:
        lines.append(f"- **Command:** `{command}`")
    for key, value in (extra or {}).items():
        lines.append(f"- **{key}:** {value}")
    return "\n".join(lines)


def record_row(results: dict, row: dict, json_path: str | None, key: str = "rows") -> None:
    """Prints `row` as one JSON line, appends it to `results[key]` and rewrites `json_path`
    (when given), so the rows measured so far survive a run cut off by its time limit."""
    import json

    print(json.dumps(row), flush=True)
    results[key].append(row)
    if json_path:
        with open(json_path, "w") as f:
            json.dump(results, f, indent=2)


def error_text(error: BaseException, limit: int = 200) -> str:
    """One line for a row that failed: the exception's type and its message's first line."""
    lines = str(error).splitlines()
    return f"{type(error).__name__}: {lines[0][:limit] if lines else ''}"


# -- a named section of a Markdown file ---------------------------------------------------------


def _markers(name: str) -> tuple[str, str]:
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise ValueError(f"section name must be letters, digits, '_', '.' or '-'; got {name!r}")
    return f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"


def read_section(path: str | os.PathLike, name: str) -> str | None:
    """The text between the markers of section `name`, or None if the file or section is absent."""
    begin, end = _markers(name)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        return None
    match = re.search(re.escape(begin) + r"\n?(.*?)\n?" + re.escape(end), text, flags=re.S)
    return match.group(1) if match else None


def write_section(path: str | os.PathLike, name: str, body: str, title: str | None = None) -> None:
    """Writes `body` as section `name` of the Markdown file at `path`.

    The section lies between `<!-- BEGIN name -->` and `<!-- END name -->`. An existing section
    of that name is replaced in place; otherwise the section is appended at the end. Everything
    outside the markers is kept byte for byte. A missing file is created, starting with
    `# {title}` when a title is given. The file is replaced atomically.
    """
    begin, end = _markers(name)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        text = f"# {title}\n" if title else ""
    block_text = f"{begin}\n{body.strip(chr(10))}\n{end}"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), flags=re.S)
    if pattern.search(text):
        text = pattern.sub(lambda _: block_text, text, count=1)
    else:
        if not text or text.endswith("\n\n"):
            sep = ""
        else:
            sep = "\n" if text.endswith("\n") else "\n\n"
        text = f"{text}{sep}{block_text}\n"
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".section-", suffix=".md")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# -- small formatting helpers ---------------------------------------------------------------------


def fmt_rate(x: float | None) -> str:
    """1234567 -> '1.23M', 228000 -> '228k', 678 -> '678'."""
    if x is None or x != x:
        return "–"
    if x >= 1e6:
        return f"{x / 1e6:.3g}M"
    if x >= 1e4:
        return f"{x / 1e3:.0f}k"
    if x >= 1e3:
        return f"{x / 1e3:.3g}k"
    return f"{x:.3g}"


def fmt_ms(seconds: float | None) -> str:
    if seconds is None or seconds != seconds:
        return "–"
    ms = seconds * 1e3
    return f"{ms:.3g}" if ms < 100 else f"{ms:.0f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def cell(x):
        return str(x).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)
