"""Physics throughput of the task suite on MJX, against stock Brax, in one run.

What it measures (env steps/s and ms per vmapped step):
  (a) every MuJoCo task of the suite under `envs.wrap_for_training` (reward, termination,
      time limit, auto-reset, episode metrics): what training steps;
  (b) the stock Brax env of the same model (`brax.envs.get_environment(name, backend="mjx")`,
      raw `env.step` under vmap, no wrappers): the baseline. Per batch, ours/stock is the
      "overhead ratio";
  (c) speed-up experiments that keep the dynamics: solver settings (the task overrides
      `solver_iterations` / `solver_ls_iterations`, each checked against the task's default
      trajectories next to a chaos baseline), and XLA flag sets (each in its own process,
      since XLA_FLAGS is read when jax initialises its backend);
  plus the model sizes, contact counts and solver settings of every model.

Method: a jitted `lax.scan` of `--chunk` vmapped steps with uniform random actions drawn
inside the scan, ahead-of-time compiled (compile time reported separately). Each measurement
warms up with two calls, then takes the median of `--repeats` runs of up to `--steps` steps
(chunk calls back to back, the state carried from call to call, `block_until_ready` at the
end). A configuration whose chunk is slow is timed over fewer chunks, so that one run takes
about `--target-rep-s`; the table gives the steps timed. Every state leaf is cast to a strong
dtype, so no call can retrace (an AOT executable refuses other avals; the trace count is
reported as well).

Process layout: this process never initialises jax's backend. It writes the job list to a
file and starts itself again with `--worker FILE`: one worker with the default XLA flags for
the main tables and the solver experiments, then one worker per XLA flag set. Workers print
one JSON line per result on stdout; a worker that dies is restarted on the remaining jobs.
In a worker the main thread traces and lowers, a thread pool compiles ahead
(`--compile-workers`), and the main thread times; no tracing runs while something is timed.
Work is ordered by importance and stops at `--time-budget` seconds, marking the rest
"skipped: time budget".

    python experiments/bench_physics.py --json runs/bench_physics.json
    python experiments/bench_physics.py --quick --doc quick.md    # CPU smoke test
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from typing import Any

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
if HERE not in sys.path:
    sys.path.insert(0, HERE)

import _bench_util as bu  # noqa: E402  (imports no jax)

MARK = "@@BENCH "
DEFAULT_BATCHES = [1, 1024, 4096, 16384, 65536]
PRIORITY_BATCHES = (4096, 16384)
RESET_POOL = 256  # distinct stock start states, tiled over the batch
CHAOS_EPS = 1e-6

# Flag sets for part (c), most promising first. Unknown flags abort a worker at start-up; the
# run records the error and goes on.
FLAG_SETS: dict[str, str] = {
    "default": "",
    "cmdbuf_while": "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL",
    "cmdbuf_off": "--xla_gpu_enable_command_buffer=",
    "triton_gemm_any": "--xla_gpu_triton_gemm_any=true",
    "cmdbuf_while_min1": "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL --xla_gpu_graph_min_graph_size=1",
}
DEFAULT_FLAG_SETS = ("default", "cmdbuf_while", "cmdbuf_off", "triton_gemm_any")
# (task, batch) timed under every flag set, most important first.
FLAG_JOBS = [("ant_far", 16384), ("walker_keep", 4096), ("ant_far", 1), ("humanoid_stand", 4096)]
# Solver sweeps: (task, batch, [(iterations, ls_iterations), ...]); None keeps the XML value.
SOLVER_SWEEPS = [
    ("walker_keep", 4096, [(None, None), (4, 4), (2, 4), (1, 4), (1, 50)]),
    ("humanoid_keep", 4096, [(None, None), (4, 4), (1, 4)]),
    ("ant_far", 16384, [(1, 4), (None, None), (1, 2)]),
]
TRAJ_ENVS, TRAJ_STEPS, TRAJ_REPORT = 64, 50, (1, 10, 50)


def _now() -> float:
    return time.time()


# =====================================================================================
# Job lists (built in the parent process; needs the task registry but no jax backend)
# =====================================================================================


def mjx_tasks() -> list[str]:
    from relara_jax import envs

    return [n for n in envs.names() if issubclass(envs.spec(n).env_class, envs.MjxTask)]


def stock_env_for(task: str) -> str | None:
    """The stock Brax env with the same model as our task (None if there is none)."""
    from relara_jax import envs

    spec = envs.spec(task)
    cls = spec.env_class.__name__
    if cls == "AntGoal":
        return "ant"
    if cls == "WalkerKeep":
        return "walker2d"
    if cls == "HumanoidHeight":
        return spec.config().model.removesuffix(".xml")
    return None


def default_solver(task: str) -> tuple[int | None, int | None]:
    from relara_jax import envs

    cfg = envs.task_config(task)
    return getattr(cfg, "solver_iterations", None), getattr(cfg, "solver_ls_iterations", None)


def solver_label(setting: tuple[int | None, int | None]) -> str:
    it, ls = setting
    return f"it{'X' if it is None else it}-ls{'X' if ls is None else ls}"


def rollout_job(phase: str, impl: str, name: str, batch: int, overrides: dict | None = None, tag: str = "") -> dict:
    overrides = overrides or {}
    label = solver_label((overrides["solver_iterations"], overrides["solver_ls_iterations"])) if overrides else "default"
    return {
        "id": f"{phase}{tag}:{impl}:{name}:{label}:b{batch}",
        "kind": "rollout",
        "phase": phase,
        "impl": impl,
        "name": name,
        "batch": int(batch),
        "overrides": overrides,
        "setting": label,
    }


def main_jobs(tasks: list[str], batches: list[int]) -> list[dict]:
    """Phases 1-3: (1) the ant, ours and stock, at every batch; (2) the other tasks at 4096 and
    16384; (3) the rest, small batches first."""
    jobs: list[dict] = []
    seen: set[tuple[str, str, int]] = set()

    def add(phase, impl, name, b):
        if name is None or (impl, name, b) in seen:
            return
        seen.add((impl, name, b))
        jobs.append(rollout_job(phase, impl, name, b))

    rep = "ant_far" if "ant_far" in tasks else tasks[0]
    for b in batches:
        add("1", "ours", rep, b)
        add("1", "stock", stock_env_for(rep), b)
    prio = [b for b in batches if b in PRIORITY_BATCHES] or [max(batches)]
    # Tasks on another model than the representative come first (the other ant tasks differ
    # from it only in the goal arithmetic).
    others = sorted(tasks, key=lambda t: stock_env_for(t) == stock_env_for(rep))
    for phase, bs in (("2", prio), ("3", [b for b in batches if b not in prio])):
        for b in bs:
            for t in others:
                add(phase, "ours", t, b)
                add(phase, "stock", stock_env_for(t), b)
    return jobs


def info_jobs(tasks: list[str]) -> list[dict]:
    out, stocks = [], []
    for t in tasks:
        out.append({"id": f"info:ours:{t}", "kind": "info", "phase": "info", "impl": "ours", "name": t})
        s = stock_env_for(t)
        if s and s not in stocks:
            stocks.append(s)
    out += [{"id": f"info:stock:{s}", "kind": "info", "phase": "info", "impl": "stock", "name": s} for s in stocks]
    return out


def solver_jobs(tasks: list[str], sweeps, traj_envs: int, traj_steps: int, report: tuple[int, ...]) -> list[dict]:
    jobs = []
    for task, batch, settings in sweeps:
        if task not in tasks:
            continue
        default = default_solver(task)
        ordered = [default] + [s for s in settings if s != default]
        for s in ordered:
            ovr = {"solver_iterations": s[0], "solver_ls_iterations": s[1]}
            job = rollout_job("solver", "ours", task, batch, ovr)
            job["is_default"] = s == default
            jobs.append(job)
        for s in ordered:
            ovr = {"solver_iterations": s[0], "solver_ls_iterations": s[1]}
            jobs.append({
                "id": f"traj:ours:{task}:{solver_label(s)}",
                "kind": "traj", "phase": "solver", "impl": "ours", "name": task, "overrides": ovr,
                "setting": solver_label(s), "is_default": s == default,
                "envs": traj_envs, "steps": traj_steps, "report_steps": [r for r in report if r <= traj_steps],
            })
    return jobs


def flag_jobs(flag_name: str, tasks: list[str], pairs) -> list[dict]:
    return [rollout_job("flags", "ours", t, b, tag=f"[{flag_name}]") | {"flag_set": flag_name} for t, b in pairs if t in tasks]


# =====================================================================================
# Worker (a separate process; jax is initialised here)
# =====================================================================================


def emit(obj: dict) -> None:
    sys.stdout.write(MARK + json.dumps(obj, default=_json_default) + "\n")
    sys.stdout.flush()


def _json_default(x):
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:
        pass
    return str(x)


def short_error(e: BaseException, limit: int = 300) -> str:
    msg = str(e).strip().splitlines()
    first = next((m for m in msg if m.strip()), "")
    for m in msg:  # prefer the line that names an XLA status
        if "RESOURCE_EXHAUSTED" in m or "Out of memory" in m:
            first = m
            break
    return f"{type(e).__name__}: {first}"[:limit]


def _impl_get(data, name):
    """A field of an mjx.Data, wherever this mjx version keeps it (`data._impl` or `data`)."""
    impl = getattr(data, "_impl", None)
    if impl is not None and hasattr(impl, name):
        return getattr(impl, name)
    return getattr(data, name)


def _flag_names(bits: int) -> str:
    """MuJoCo disable flags as names, e.g. 'EULERDAMP'."""
    try:
        import mujoco

        members = mujoco.mjtDisableBit.__members__.items()
        names = [k.removeprefix("mjDSBL_") for k, v in members if int(v) & bits and "MAX" not in k]
    except Exception:  # noqa: BLE001
        names = []
    return "+".join(names) if names else ("none" if bits == 0 else str(bits))


def _lower_thread_priority() -> None:
    """Compile threads run at a lower priority than the timing thread (Linux: per thread)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    except (AttributeError, OSError):
        pass


@contextlib.contextmanager
def count_newton_iterations():
    """While tracing inside this context, mjx's constraint solver stores the number of Newton
    iterations it ran in `data._impl.solver_niter` (mjx leaves that field at 0).

    It wraps `mjx._src.solver.solve` and, during that call only, `jax.lax.while_loop`, to read
    `solver_niter` off the Newton loop's final context; the computed dynamics are unchanged.
    Only the trajectory check uses it, and only the main thread traces.
    """
    import jax
    import jax.numpy as jnp

    try:
        from mujoco.mjx._src import solver as mjx_solver
    except ImportError:
        yield
        return
    orig_solve, orig_while = mjx_solver.solve, jax.lax.while_loop

    def solve(m, d):
        seen = {}

        def while_loop(cond, body, init):
            out = orig_while(cond, body, init)
            if hasattr(out, "solver_niter"):
                seen["n"] = out.solver_niter
            return out

        jax.lax.while_loop = while_loop
        try:
            d = orig_solve(m, d)
        finally:
            jax.lax.while_loop = orig_while
        n = seen.get("n", 1)  # iterations == 1 runs the loop body once, without a while loop
        try:
            return d.tree_replace({"_impl.solver_niter": jnp.asarray(n, jnp.int32)})
        except Exception:  # noqa: BLE001 - another mjx layout: leave the field alone
            return d

    mjx_solver.solve = solve
    try:
        yield
    finally:
        mjx_solver.solve = orig_solve


def _newton_stats(niter) -> dict:
    """niter: [steps, envs], Newton iterations of each env's last substep of each step."""
    import numpy as np

    if niter.size == 0 or not np.any(niter):
        return {"newton_mean": None, "newton_batch_max": None}
    return {"newton_mean": float(niter.mean()), "newton_batch_max": float(niter.max(axis=1).mean())}


class Worker:
    def __init__(self, cfg: dict):
        import jax

        self.jax = jax
        self.cfg = cfg
        self.t0 = _now()
        self.deadline = float(cfg["deadline"])
        self.steps = int(cfg["steps"])
        self.chunk = max(1, min(int(cfg["chunk"]), self.steps))
        self.max_chunks = max(1, self.steps // self.chunk)
        self.repeats = int(cfg["repeats"])
        self.target_rep_s = float(cfg["target_rep_s"])
        self.platform = jax.devices()[0].platform
        self.donate = self.platform != "cpu"
        self.lock = threading.Lock()
        self.stock_resets: dict[str, Any] = {}  # stock env name -> (future of compiled reset, env)
        self.ref_traj: dict[str, Any] = {}  # task -> default-settings qpos trajectory (numpy)
        self.steps_cache: dict[tuple, Any] = {}  # model -> replayable single-env step
        self.env_cache: dict[tuple, Any] = {}  # model -> what build() returns
        self.key_spec = jax.eval_shape(lambda: jax.random.PRNGKey(0))
        self.compiles_in_flight = lambda: 0
        self.quiet = bool(cfg.get("quiet_timing", False))
        from concurrent.futures import ThreadPoolExecutor

        self.workers = max(1, int(cfg["compile_workers"]))
        self.pool = ThreadPoolExecutor(self.workers, thread_name_prefix="compile")

    def log(self, msg: str) -> None:
        print(f"[worker {_now() - self.t0:6.1f}s] {msg}", file=sys.stderr, flush=True)

    # -- building ------------------------------------------------------------------------
    def build(self, job: dict):
        """(env to step, MJX system, frames per step, unwrapped env, action low, action high), cached per model."""
        import numpy as np

        key = (job["impl"], job["name"], json.dumps(job.get("overrides", {}), sort_keys=True))
        if key in self.env_cache:
            return self.env_cache[key]
        with self.lock:
            if job["impl"] == "ours":
                from relara_jax import envs

                task = envs.make(job["name"], **job.get("overrides", {}))
                env = envs.wrap_for_training(task, getattr(task.config, "episode_length", 200))
                sys_, n_frames, base = task.sys, task._n_frames, task
            else:
                import brax.envs

                env = brax.envs.get_environment(job["name"], backend="mjx")
                sys_, n_frames, base = env.sys, env._n_frames, env
        ctrl = np.asarray(sys_.actuator_ctrlrange, dtype=np.float32)
        self.env_cache[key] = (env, sys_, n_frames, base, ctrl[:, 0], ctrl[:, 1])
        return self.env_cache[key]

    def solver_of(self, sys_) -> dict:
        opt = sys_.opt
        try:
            import mujoco

            solver = mujoco.mjtSolver(int(opt.solver)).name.removeprefix("mjSOL_")
        except Exception:  # noqa: BLE001
            solver = str(opt.solver)
        return {
            "solver": solver,
            "iterations": int(opt.iterations),
            "ls_iterations": int(opt.ls_iterations),
            "tolerance": float(opt.tolerance),
            "ls_tolerance": float(opt.ls_tolerance),
            "disableflags": _flag_names(int(opt.disableflags)),
            "timestep": float(opt.timestep),
        }

    # -- lowering (main thread) and compiling (pool) ---------------------------------------
    def lower(self, job: dict) -> dict:
        if job["kind"] == "rollout":
            return self.lower_rollout(job)
        if job["kind"] == "traj":
            return self.lower_traj(job)
        return {"job": job, "compile": None}

    def lower_rollout(self, job: dict) -> dict:
        jax, jnp = self.jax, self.jax.numpy
        t0 = time.perf_counter()
        env, sys_, n_frames, _, lo, hi = self.build(job)
        batch, chunk = job["batch"], self.chunk
        key_spec = self.key_spec
        low, high = jnp.asarray(lo), jnp.asarray(hi)

        # Start states: ours resets every env (its reset is cheap and has no physics); the stock
        # env's reset runs mjx.forward, so one pool of RESET_POOL starts per model is tiled.
        if job["impl"] == "ours":
            def init(key):
                return bu.strong_types(jax.vmap(env.reset)(jax.random.split(key, batch)))

            init_lowered = jax.jit(init).lower(key_spec)
            reset_future = None
        else:
            entry = self.stock_resets.get(job["name"])
            if entry is None:
                def reset_pool(key):
                    return bu.strong_types(jax.vmap(env.reset)(jax.random.split(key, RESET_POOL)))

                pool_spec = jax.eval_shape(reset_pool, key_spec)
                entry = (self.pool.submit(self._compile, jax.jit(reset_pool).lower(key_spec)), pool_spec)
                self.stock_resets[job["name"]] = entry
            reset_future, pool_spec = entry
            idx = jnp.arange(batch) % RESET_POOL

            def init(pool_state):
                return jax.tree.map(lambda x: x[idx], pool_state)

            init_lowered = jax.jit(init).lower(pool_spec)

        state_spec = jax.eval_shape(init, key_spec if reset_future is None else pool_spec)
        weak = bu.weak_leaves(state_spec)
        if weak:
            raise TypeError(f"weak-typed start-state leaves: {weak[:5]}")
        counter = bu.TraceCounter()
        vstep = jax.vmap(self.step_fn(job, env, lo.shape[0]))

        @counter
        def rollout(state, key):
            def body(carry, _):
                s, k = carry
                k, ka = jax.random.split(k)
                a = jax.random.uniform(ka, (batch, low.shape[0]), minval=low, maxval=high)
                return (bu.strong_types(vstep(s, a)), k), None

            (s, k), _ = jax.lax.scan(body, (state, key), None, length=chunk)
            return s, k

        donate = (0,) if self.donate else ()
        lowered = jax.jit(rollout, donate_argnums=donate).lower(state_spec, key_spec)
        out_state = lowered.out_info[0]
        if jax.tree.structure(out_state) != jax.tree.structure(state_spec) or any(
            (a.shape, a.dtype) != (b.shape, b.dtype)
            for a, b in zip(jax.tree.leaves(out_state), jax.tree.leaves(state_spec), strict=True)
        ):
            raise TypeError("rollout output state differs from its input state (cannot chain chunks)")
        lower_s = time.perf_counter() - t0
        fut = self.pool.submit(self._compile_pair, init_lowered, lowered)
        return {
            "job": job, "compile": fut, "reset_future": reset_future, "lower_s": lower_s, "counter": counter,
            "solver": self.solver_of(sys_), "n_frames": n_frames,
        }

    def lower_traj(self, job: dict) -> dict:
        jax, jnp = self.jax, self.jax.numpy
        t0 = time.perf_counter()
        _, sys_, n_frames, task, lo, hi = self.build(job)
        n_envs, n_steps = job["envs"], job["steps"]
        key_spec = self.key_spec

        def starts(key):
            s = jax.vmap(task.reset)(jax.random.split(key, n_envs))
            return s.pipeline_state.qpos, s.pipeline_state.qvel

        def traj(qpos0, qvel0, actions):
            data = jax.vmap(task.init_data)(qpos0, qvel0)

            def body(d, a):
                d = jax.vmap(task.physics_step)(d, a)
                return d, (d.qpos, _impl_get(d, "solver_niter"))

            d, (qs, niter) = jax.lax.scan(body, data, actions)
            active = jnp.sum(_impl_get(d, "contact").dist < 0, axis=-1)
            return qs, niter, active

        starts_lowered = jax.jit(starts).lower(key_spec)
        q_spec, v_spec = jax.eval_shape(starts, key_spec)
        a_spec = jax.ShapeDtypeStruct((n_steps, n_envs, lo.shape[0]), jnp.float32)
        with count_newton_iterations():
            traj_lowered = jax.jit(traj).lower(q_spec, v_spec, a_spec)
        lower_s = time.perf_counter() - t0
        fut = self.pool.submit(self._compile_pair, starts_lowered, traj_lowered)
        return {"job": job, "compile": fut, "lower_s": lower_s, "solver": self.solver_of(sys_), "lohi": (lo, hi),
                "n_frames": n_frames}

    def step_fn(self, job: dict, env, nu: int):
        """The single-env step, traced once per model and replayed from its jaxpr.

        Tracing mjx's Python code is the slow part of lowering; replaying the jaxpr under vmap
        gives the same StableHLO (checked) at every batch size for a fraction of the cost.
        """
        jax, jnp = self.jax, self.jax.numpy
        key = (job["impl"], job["name"], json.dumps(job.get("overrides", {}), sort_keys=True))
        if key in self.steps_cache:
            return self.steps_cache[key]

        def direct(s, a):
            return bu.strong_types(env.step(s, a))

        try:
            from jax.extend.core import jaxpr_as_fun

            single = jax.eval_shape(lambda k: bu.strong_types(env.reset(k)), self.key_spec)
            closed, out_shape = jax.make_jaxpr(direct, return_shape=True)(single, jax.ShapeDtypeStruct((nu,), jnp.float32))
            flat_fn, out_tree = jaxpr_as_fun(closed), jax.tree.structure(out_shape)

            def step(s, a):
                return jax.tree.unflatten(out_tree, flat_fn(*jax.tree.leaves(s), a))
        except Exception as e:  # noqa: BLE001 - fall back to tracing the step every time
            self.log(f"jaxpr replay unavailable ({short_error(e)}); tracing the step directly")
            step = direct
        self.steps_cache[key] = step
        return step

    @staticmethod
    def _compile(lowered):
        _lower_thread_priority()
        t0 = time.perf_counter()
        c = lowered.compile()
        return c, time.perf_counter() - t0

    def _compile_pair(self, first, second):
        a, ta = self._compile(first)
        b, tb = self._compile(second)
        return a, b, ta, tb

    # -- running (main thread) ------------------------------------------------------------
    def run_rollout(self, prep: dict) -> dict:
        jax = self.jax
        job = prep["job"]
        init_c, chunk_c, init_s, compile_s = prep["compile"].result()
        key = jax.random.PRNGKey(0)
        reset_s = 0.0
        if prep["reset_future"] is not None:
            reset_c, reset_s = prep["reset_future"].result()
            state = bu.block(init_c(reset_c(key)))
        else:
            state = bu.block(init_c(key))
        akey = jax.random.PRNGKey(1)
        busy = self.compiles_in_flight()
        notes = []
        warm, (state, akey) = bu.time_calls(chunk_c, state, akey, warmup=1, repeats=0, carry=True)
        repeats = self.repeats
        if warm.warmup_s[0] > 5 * self.target_rep_s:
            # One chunk is many seconds (huge batch of a slow model): one warm-up (an AOT
            # executable cannot retrace) and a single timed run.
            repeats = 1
            notes.append("slow: 1 warm-up, 1 run")
        else:
            w2, (state, akey) = bu.time_calls(chunk_c, state, akey, warmup=1, repeats=0, carry=True)
            warm.warmup_s += w2.warmup_s
        per_chunk = warm.warmup_s[-1]
        n_chunks = max(1, min(self.max_chunks, int(self.target_rep_s / max(per_chunk, 1e-9))))
        if repeats > 1 and _now() + per_chunk * n_chunks * repeats > self.deadline + 5:
            repeats = 1
            notes.append("1 run: time budget")

        def run(s, k):
            for _ in range(n_chunks):
                s, k = chunk_c(s, k)
            return s, k

        timing, (state, akey) = bu.time_calls(run, state, akey, warmup=0, repeats=repeats, carry=True)
        del state
        steps = n_chunks * self.chunk
        med = timing.median_s
        return {
            "batch": job["batch"],
            "steps_timed": steps,
            "chunk": self.chunk,
            "ms_per_step": med / steps * 1e3,
            "steps_per_s": job["batch"] * steps / med,
            "min_ms_per_step": timing.min_s / steps * 1e3,
            "timing": timing.as_dict(),
            "warmup_chunk_s": warm.warmup_s,
            "lower_s": prep["lower_s"],
            "compile_s": compile_s + init_s,
            "rollout_compile_s": compile_s,
            "reset_pool_compile_s": reset_s,
            "traces": prep["counter"].count,
            "compiles_in_flight": busy,
            "repeats": repeats,
            "notes": notes,
            **prep["solver"],
            "n_frames": prep["n_frames"],
        }

    def run_traj(self, prep: dict) -> dict:
        import numpy as np

        jax, jnp = self.jax, self.jax.numpy
        job = prep["job"]
        starts_c, traj_c, ts, tt = prep["compile"].result()
        lo, hi = prep["lohi"]
        qpos0, qvel0 = starts_c(jax.random.PRNGKey(3))
        actions = jax.random.uniform(
            jax.random.PRNGKey(4), (job["steps"], job["envs"], lo.shape[0]), minval=jnp.asarray(lo), maxval=jnp.asarray(hi)
        )
        t0 = time.perf_counter()
        qs, niter, active = bu.block(traj_c(qpos0, qvel0, actions))
        run_s = time.perf_counter() - t0
        qs = np.asarray(qs, dtype=np.float64)
        out = {
            "compile_s": ts + tt, "lower_s": prep["lower_s"], "run_s": run_s,
            **_newton_stats(np.asarray(niter)),
            "mean_active_contacts_last_step": float(np.mean(np.asarray(active))),
            "finite": bool(np.all(np.isfinite(qs))),
            **prep["solver"],
        }
        task = job["name"]
        if job.get("is_default"):
            self.ref_traj[task] = qs
            sign = jnp.sign(jax.random.normal(jax.random.PRNGKey(5), qpos0.shape))
            qp = qpos0 + jnp.float32(CHAOS_EPS) * jnp.where(sign == 0, 1.0, sign)
            qs_p = np.asarray(bu.block(traj_c(qp, qvel0, actions))[0], dtype=np.float64)
            out["chaos"] = self.deviation(qs_p, qs, job["report_steps"])
        ref = self.ref_traj.get(task)
        out["deviation"] = self.deviation(qs, ref, job["report_steps"]) if ref is not None else None
        return out

    @staticmethod
    def deviation(qs, ref, report_steps) -> dict:
        import numpy as np

        res = {}
        for s in report_steps:
            d = np.abs(qs[s - 1] - ref[s - 1])  # [envs, nq]
            per_env = d.max(axis=-1)
            res[str(s)] = {"max": float(np.max(d)), "median_env": float(np.median(per_env))}
        return res

    def run_info(self, job: dict) -> dict:
        env, sys_, n_frames, base, _, _ = self.build(job)
        if job["impl"] == "ours":
            data = base._template
        else:
            from mujoco import mjx

            data = mjx.make_data(sys_)
        contact = _impl_get(data, "contact")
        return {
            "nq": int(sys_.nq), "nv": int(sys_.nv), "nu": int(sys_.nu), "ngeom": int(sys_.ngeom),
            "ncon": int(contact.geom.shape[0]), "contact_geom_shape": list(contact.geom.shape),
            "nefc": int(_impl_get(data, "efc_J").shape[0]), "n_frames": int(n_frames),
            **self.solver_of(sys_),
        }

    # -- the loop ---------------------------------------------------------------------------
    def run(self, jobs: list[dict]) -> None:
        pending = collections.deque(jobs)
        preps: dict[str, Any] = {}

        def in_flight() -> int:
            return sum(1 for p in preps.values() if isinstance(p, dict) and p.get("compile") and not p["compile"].done())

        self.compiles_in_flight = in_flight

        lookahead = 2 * self.workers + 2  # lowered jobs waiting to be timed, at most

        def lower_next() -> None:
            job = pending.popleft()
            try:
                preps[job["id"]] = self.lower(job)
                if preps[job["id"]].get("compile") is not None:
                    self.log(f"lowered {job['id']} ({preps[job['id']]['lower_s']:.1f}s), compiling")
            except Exception as e:  # noqa: BLE001
                preps[job["id"]] = e
                self.log(f"lowering {job['id']} failed: {short_error(e)}")

        def feed(limit: int) -> None:
            while pending and in_flight() < limit and len(preps) < lookahead and _now() < self.deadline:
                lower_next()

        for i, job in enumerate(jobs):
            if _now() >= self.deadline:
                for rest in jobs[i:]:
                    emit({"event": "result", "id": rest["id"], "status": "skipped", "error": "skipped: time budget"})
                break
            if job["id"] not in preps and pending and pending[0]["id"] == job["id"]:
                lower_next()
            if job["id"] not in preps:  # budget ran out while lowering
                emit({"event": "result", "id": job["id"], "status": "skipped", "error": "skipped: time budget"})
                continue
            prep = preps.pop(job["id"])
            emit({"event": "start", "id": job["id"]})
            try:
                if isinstance(prep, Exception):
                    raise prep
                fut = prep.get("compile")
                while fut is not None and not fut.done():
                    if _now() >= self.deadline:
                        raise TimeoutError("skipped: time budget (still compiling)")
                    if pending and in_flight() < self.workers + 1 and len(preps) < lookahead:
                        feed(self.workers + 1)
                    else:
                        try:
                            fut.result(timeout=0.5)
                        except Exception:  # noqa: BLE001 - re-raised below by result()
                            pass
                if in_flight() < self.workers:
                    feed(self.workers)  # keep the pool busy while this job is timed
                if self.quiet:  # no compilation at all while timing
                    for p in list(preps.values()):
                        if isinstance(p, dict) and p.get("compile") is not None:
                            with contextlib.suppress(Exception):
                                p["compile"].result(timeout=max(0.0, self.deadline - _now()))
                if job["kind"] == "rollout":
                    res = self.run_rollout(prep)
                    self.log(
                        f"{job['id']}: {res['ms_per_step']:.3g} ms/step, {bu.fmt_rate(res['steps_per_s'])} steps/s "
                        f"({res['steps_timed']} steps x{res['repeats']}; compile {res['compile_s']:.1f}s; "
                        f"{res['compiles_in_flight']} compiles running)"
                    )
                elif job["kind"] == "traj":
                    res = self.run_traj(prep)
                    self.log(f"{job['id']}: deviation {res['deviation']}")
                else:
                    res = self.run_info(job)
                    self.log(f"{job['id']}: ncon {res['ncon']}, nefc {res['nefc']}, it {res['iterations']}, ls {res['ls_iterations']}")
                emit({"event": "result", "id": job["id"], "status": "ok", **res})
            except TimeoutError as e:
                emit({"event": "result", "id": job["id"], "status": "skipped", "error": str(e)})
            except Exception as e:  # noqa: BLE001 - one failing configuration must not stop the run
                self.log(f"{job['id']} failed: {short_error(e)}")
                emit({"event": "result", "id": job["id"], "status": "error", "error": short_error(e),
                      "traceback": traceback.format_exc()[-2000:]})
            finally:
                prep = None
        self.pool.shutdown(wait=False, cancel_futures=True)


def worker_main(jobfile: str) -> None:
    import warnings

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", message=".*not actively being maintained.*")
    with open(jobfile, encoding="utf-8") as f:
        cfg = json.load(f)
    import jax

    jax.config.update("jax_compilation_cache_dir", cfg["cache_dir"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    dev = jax.devices()[0]
    emit({"event": "hello", "device_kind": dev.device_kind, "platform": dev.platform,
          "xla_flags": os.environ.get("XLA_FLAGS", ""), "jax": jax.__version__})
    worker = Worker(cfg)
    worker.run(cfg["jobs"])
    emit({"event": "done"})
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # do not wait for compile threads of skipped jobs


# =====================================================================================
# Parent: run workers, collect results
# =====================================================================================


class Runner:
    def __init__(self, args, deadline: float, env: dict[str, str]):
        self.args = args
        self.deadline = deadline
        self.base_env = env
        self.results: dict[str, dict] = {}
        self.workers: list[dict] = []
        self.t0 = _now()
        self.on_progress = None  # called (throttled) after results arrive, to save partial outputs
        self._last_progress = 0.0

    def log(self, msg: str) -> None:
        print(f"[{_now() - self.t0:6.1f}s] {msg}", flush=True)

    def run_worker(self, jobs: list[dict], xla_flags: str | None, label: str, grace_s: float = 45.0) -> None:
        attempts = 0
        todo = list(jobs)
        while todo:
            attempts += 1
            if _now() >= self.deadline - 5:
                for j in todo:
                    self.results.setdefault(j["id"], {"status": "skipped", "error": "skipped: time budget"})
                return
            cfg = {
                "jobs": todo, "deadline": self.deadline, "cache_dir": self.args.cache_dir, "steps": self.args.steps,
                "chunk": self.args.chunk, "repeats": self.args.repeats, "target_rep_s": self.args.target_rep_s,
                "compile_workers": self.args.compile_workers, "quiet_timing": self.args.quiet_timing,
            }
            fd, path = tempfile.mkstemp(prefix="bench_physics_jobs_", suffix=".json")
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(cfg, f)
            env = dict(self.base_env)
            if xla_flags is not None:
                env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + xla_flags).strip()
            self.log(f"worker '{label}' (attempt {attempts}): {len(todo)} jobs, XLA_FLAGS={env.get('XLA_FLAGS', '')!r}")
            info = {"label": label, "xla_flags": env.get("XLA_FLAGS", ""), "attempt": attempts}
            started, hello = [], None
            tail: collections.deque[str] = collections.deque(maxlen=30)
            proc = subprocess.Popen(
                [sys.executable, os.path.abspath(__file__), "--worker", path],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1, env=env, cwd=REPO,
            )

            def pump_stderr(stream=proc.stderr, tail=tail):
                for line in stream:
                    tail.append(line.rstrip())
                    print(line, end="", file=sys.stderr, flush=True)

            err_thread = threading.Thread(target=pump_stderr, daemon=True)
            err_thread.start()
            killer = threading.Timer(max(1.0, self.deadline + grace_s - _now()), proc.kill)
            killer.daemon = True
            killer.start()
            try:
                for line in proc.stdout:
                    if not line.startswith(MARK):
                        print(line, end="", flush=True)
                        continue
                    try:
                        msg = json.loads(line[len(MARK):])
                    except json.JSONDecodeError:
                        print(line, end="", flush=True)
                        continue
                    ev = msg.pop("event", None)
                    if ev == "hello":
                        hello = msg
                        info.update(msg)
                    elif ev == "start":
                        started.append(msg["id"])
                    elif ev == "result":
                        jid = msg.pop("id")
                        self.results[jid] = msg
                        if self.on_progress is not None and _now() - self._last_progress > 20:
                            self._last_progress = _now()
                            with contextlib.suppress(Exception):
                                self.on_progress()
            finally:
                rc = proc.wait()
                killer.cancel()
                err_thread.join(timeout=5)
                os.unlink(path)
            info["rc"] = rc
            self.workers.append(info)
            todo = [j for j in todo if j["id"] not in self.results]
            if not todo:
                return
            why = f"worker exited rc={rc}" + (" (killed at the time budget)" if _now() > self.deadline else "")
            if rc < 0:
                why += f" (signal {-rc})"
            last = _last_error_line(tail)
            crashed = [s for s in started if s not in self.results]
            for jid in crashed:  # the job that was running when the worker died: no retry
                self.results[jid] = {"status": "error", "error": f"{why} while running it: {last[:200]}"}
            todo = [j for j in todo if j["id"] not in self.results]
            if hello is None or attempts >= 3 or _now() > self.deadline:
                for j in todo:
                    self.results[j["id"]] = {
                        "status": "skipped" if _now() > self.deadline else "error",
                        "error": "skipped: time budget" if _now() > self.deadline else f"{why}: {last[:200]}",
                    }
                return
            self.log(f"{why}; restarting on the {len(todo)} remaining jobs")


def _last_error_line(lines) -> str:
    """The most telling line of a dead worker's stderr, without glog's prefix."""
    lines = [t.strip() for t in lines if t.strip()]
    keys = ("Unknown flag", "Error", "error", "Fatal", "Aborted", "Segmentation")
    pick = next((t for t in reversed(lines) if any(k in t for k in keys)), "")
    return re.sub(r"^[FEWI]\d{4} [\d:.]+\s+\d+ [\w./-]+:\d+\] ", "", pick)


# =====================================================================================
# Report
# =====================================================================================


def _cell(res: dict | None, key: str, fmt) -> str:
    if res is None:
        return "–"
    if res.get("status") != "ok":
        return (res.get("error") or res.get("status", "?"))[:70]
    return fmt(res.get(key))


def _ms(res):
    return _cell(res, "ms_per_step", lambda v: f"{v:.3g}" if v < 100 else f"{v:.0f}")


def _rate(res):
    return _cell(res, "steps_per_s", bu.fmt_rate)


def _ok(res) -> bool:
    return res is not None and res.get("status") == "ok"


def report(args, runner, tasks: list[str], batches: list[int], command: str, card: str, quick: bool,
           date: str | None = None, versions: dict | None = None) -> tuple[str, dict]:
    R = runner.results
    date = date or bu.utc_now()
    versions = versions or bu.versions()
    out: list[str] = []
    title = "## Physics throughput on MJX (experiments/bench_physics.py)"
    if quick:
        title += " - QUICK SMOKE TEST, not a measurement"
    out.append(title)
    out.append("")
    extra = {
        "Method": (
            f"jitted `lax.scan` of {args.chunk} vmapped steps, uniform random actions drawn in the scan, AOT-compiled; "
            f"2 warm-up calls, then the median of {args.repeats} runs of up to {args.steps} steps (chunks back to back, "
            f"state carried, `block_until_ready`); slow configurations use fewer chunks (about {args.target_rep_s:g} s per run)"
        ),
        "Compilation": (
            f"{args.compile_workers} compile thread(s) work ahead while the main thread times (tracing never overlaps "
            f"a timing); compile s is wall time under that load, about 0 on a persistent-cache hit"
        ),
        "XLA_FLAGS (main tables)": f"`{runner.base_env.get('XLA_FLAGS', '')}`" if runner.base_env.get("XLA_FLAGS") else "none",
    }
    out.append(bu.run_header(card=card, command=command, extra=extra, date=date, package_versions=versions))
    out.append("")

    # -- main table
    out.append("### Our tasks (training wrappers) against stock Brax (raw `env.step`)")
    out.append("")
    out.append(
        "Ours: `envs.wrap_for_training(task, 200)` (reward, termination, time limit, auto-reset with a fresh random start, "
        "episode metrics). Stock: `brax.envs.get_environment(name, backend='mjx')`, no wrappers, no reset "
        f"(start states: {RESET_POOL} stock resets tiled over the batch). "
        "Ratio = our env steps/s over stock env steps/s at the same batch (goal ≥ 0.95)."
    )
    out.append("")
    rows, ratios = [], {}
    for t in tasks:
        stock = stock_env_for(t)
        for b in batches:
            ro = R.get(f"{_phase_of(t, b, tasks, batches)}:ours:{t}:default:b{b}")
            rs = _find_stock(R, stock, b)
            if ro is None and rs is None:
                continue
            ratio = "–"
            if _ok(ro) and _ok(rs):
                ratios[(t, b)] = ro["steps_per_s"] / rs["steps_per_s"]
                ratio = f"{ratios[(t, b)]:.2f}"
            comp = f"{ro['compile_s']:.0f} / {rs['compile_s']:.0f}" if _ok(ro) and _ok(rs) else (
                f"{ro['compile_s']:.0f} / –" if _ok(ro) else "–")
            steps = (f"{ro['steps_timed']}" + (f" ({'; '.join(ro['notes'])})" if ro.get("notes") else "")) if _ok(ro) else "–"
            rows.append([t, f"{b:,}", _ms(ro), _rate(ro), stock or "–", _ms(rs), _rate(rs), ratio, comp, steps])
    out.append(bu.markdown_table(
        ["task", "batch", "ours ms/step", "ours env steps/s", "stock env", "stock ms/step", "stock env steps/s",
         "ours/stock", "compile s (ours / stock)", "steps timed"], rows))
    out.append("")
    lat = [(t, R.get(f"{_phase_of(t, 1, tasks, batches)}:ours:{t}:default:b1")) for t in tasks] if 1 in batches else []
    lat = [(t, r) for t, r in lat if _ok(r)]
    if lat:
        parts = [f"{t} {r['ms_per_step']:.2f} ms (≤ {1e3 / r['ms_per_step']:.0f} env steps/s)" for t, r in lat]
        out.append("**Batch-1 latency** (one env, bounds `preset=paper` before any learning): " + "; ".join(parts) + ".")
        out.append("")
    if ratios:
        worst = min(ratios.items(), key=lambda kv: kv[1])
        out.append(f"Overhead ratio: lowest {worst[1]:.2f} ({worst[0][0]} at batch {worst[0][1]:,}); "
                   f"{sum(v >= 0.95 for v in ratios.values())} of {len(ratios)} pairs reach ≥ 0.95.")
        out.append("")

    for b in [x for x in batches if x in PRIORITY_BATCHES][:1] or batches[-1:]:
        ant, others = _find_stock(R, "ant", b), [(m, _find_stock(R, m, b)) for m in ("walker2d", "humanoid", "humanoidstandup")]
        if _ok(ant):
            parts = [f"{m} {r['ms_per_step']:.3g} ms ({r['ms_per_step'] / ant['ms_per_step']:.1f}x)" for m, r in others if _ok(r)]
            if parts:
                out.append(f"Stock models at batch {b:,}, ms per step against the ant's {ant['ms_per_step']:.3g} ms: "
                           + "; ".join(parts) + ". The solver table below explains the slow ones.")
                out.append("")

    # -- model table
    info_rows = []
    for jid, r in R.items():
        if jid.startswith("info:") and _ok(r):
            _, impl, name = jid.split(":", 2)
            info_rows.append([f"{name} ({impl})", r["nq"], r["nv"], r["nu"], r["ngeom"], f"{r['ncon']} {tuple(r['contact_geom_shape'])}",
                              r["nefc"], r["solver"], r["iterations"], r["ls_iterations"], r["disableflags"],
                              f"{r['timestep']:g} x {r['n_frames']}"])
    if info_rows:
        out.append("### Model sizes, contacts and solver settings")
        out.append("")
        out.append("`ncon` is the size of MJX's contact array (`d.contact.geom.shape`): MJX evaluates every candidate "
                   "contact every substep, active or not, so the cost is set by these sizes; `nefc` is the number of "
                   "constraint rows.")
        out.append("")
        out.append(bu.markdown_table(["model", "nq", "nv", "nu", "ngeom", "ncon (geom shape)", "nefc", "solver", "iterations",
                                      "ls_iterations", "disableflags", "timestep x frames"], info_rows))
        out.append("")

    # -- solver tables
    solver_present = any(j.startswith("solver:") or j.startswith("traj:") for j in R)
    if solver_present:
        out.append("### Solver settings: speed and trajectory deviation")
        out.append("")
        out.append(
            f"Speed: our task at one batch, same process as the main tables. Deviation: {_traj_desc(args)} from the same "
            f"start states and the same random action sequence, qpos compared with the task's default settings: max abs "
            f"over envs and coordinates (median over envs of each env's max in brackets). The chaos row is the default "
            f"settings again with qpos0 perturbed by ±{CHAOS_EPS:g}: deviations of that size are float32 chaos, not "
            f"different dynamics. Newton iterations (last substep of each step, trajectory check): the mean over envs, "
            f"and the mean over steps of the maximum over the batch, which is what a vmapped while loop runs. Active "
            f"contacts: contacts with distance < 0 per env at the last step (of `ncon` evaluated)."
        )
        out.append("")
        for task, batch, _settings in (args._sweeps or []):
            jobs = [j for j in args._solver_jobs if j["name"] == task]
            if not jobs:
                continue
            default = next((j for j in jobs if j["kind"] == "rollout" and j.get("is_default")), None)
            base = R.get(default["id"]) if default else None
            rows = []
            report_steps = next((j["report_steps"] for j in jobs if j["kind"] == "traj"), [])
            for j in [j for j in jobs if j["kind"] == "rollout"]:
                r = R.get(j["id"])
                tr = R.get(f"traj:ours:{task}:{j['setting']}")
                speed = f"{base['ms_per_step'] / r['ms_per_step']:.2f}x" if _ok(r) and _ok(base) else "–"
                resolved = f"({r['iterations']}, {r['ls_iterations']})" if _ok(r) else "–"
                dev = _dev_cells(tr, "deviation", report_steps)
                niter = (f"{tr['newton_mean']:.2f} / {tr['newton_batch_max']:.2f}"
                         if _ok(tr) and tr.get("newton_mean") is not None else "–")
                name = j["setting"] + (" (default)" if j.get("is_default") else "")
                active = f"{tr['mean_active_contacts_last_step']:.1f}" if _ok(tr) else "–"
                rows.append([name, resolved, _ms(r), _rate(r), speed, niter, active, *dev])
                if j.get("is_default"):
                    rows.append([f"chaos: default, qpos0 ±{CHAOS_EPS:g}", "", "", "", "", "", "",
                                 *_dev_cells(tr, "chaos", report_steps)])
            out.append(f"**{task}** at batch {batch:,}:")
            out.append("")
            out.append(bu.markdown_table(
                ["setting (itN-lsM; X = the XML's)", "(iterations, ls_iterations)", "ms/step", "env steps/s", "speed-up",
                 "Newton its mean / batch max", "active contacts", *[f"max abs Δqpos @ step {s}" for s in report_steps]],
                rows))
            out.append("")
        out.append(
            "Why `iterations` and `ls_iterations` cost what they do (MJX source, `mjx/_src/solver.py`): with `iterations` > 1 "
            "the Newton loop is a `lax.while_loop` that stops at `iterations` or when the cost stops improving; under `vmap` it "
            "runs until the last env of the batch has stopped (the batch-max column), so a large batch nearly always pays all "
            "`iterations` (with 1 the loop body runs once, without a while loop). The line search is a fixed-length `lax.scan` "
            "of `ls_iterations` steps around a `lax.cond`; under `vmap` the cond becomes a select, so all `ls_iterations` "
            "steps are computed for every env, converged or not. Per substep the solver costs about "
            "`iterations × ls_iterations` line-search evaluations: 4 × 50 = 200 with the walker2d XML's settings "
            "(8 × 50 = 400 for humanoidstandup) against 1 × 4 = 4 with Brax's ant and humanoid settings."
        )
        out.append("")

    # -- flags table
    flag_ids = [j for j in R if j.startswith("flags[")]
    if flag_ids or args._flag_sets:
        out.append("### XLA flags (each set in its own process)")
        out.append("")
        pairs = [(t, b) for t, b in args._flag_pairs]
        base = {}
        for t, b in pairs:
            base[(t, b)] = R.get(f"flags[default]:ours:{t}:default:b{b}") or R.get(f"{_phase_of(t, b, tasks, batches)}:ours:{t}:default:b{b}")
        rows = []
        for name in args._flag_sets:
            row = [name, f"`{FLAG_SETS[name]}`" if FLAG_SETS[name] else "(none)"]
            for t, b in pairs:
                r = R.get(f"flags[{name}]:ours:{t}:default:b{b}")
                cell = _ms(r)
                if _ok(r) and _ok(base[(t, b)]) and name != "default":
                    cell += f" ({base[(t, b)]['ms_per_step'] / r['ms_per_step']:.2f}x)"
                row.append(cell)
            rows.append(row)
        out.append("ms per step (speed-up against the default set in brackets).")
        out.append("")
        out.append(bu.markdown_table(["flag set", "XLA_FLAGS", *[f"{t} @ {b:,}" for t, b in pairs]], rows))
        out.append("")

    workers = [w for w in runner.workers]
    bad = [w for w in workers if w.get("rc") not in (0, None)]
    if bad:
        out.append("Workers that exited abnormally: " + "; ".join(f"{w['label']} rc={w['rc']}" for w in bad) + ".")
        out.append("")
    text = "\n".join(out).rstrip() + "\n"
    raw = {
        "command": command, "card": card, "date": date, "versions": versions,
        "args": {k: v for k, v in vars(args).items() if not k.startswith("_")},
        "plan": {
            "tasks": tasks, "batches": batches, "quick": quick, "sweeps": args._sweeps, "flag_pairs": args._flag_pairs,
            "flag_sets": args._flag_sets, "solver_jobs": args._solver_jobs,
            "flag_set_defs": {k: FLAG_SETS[k] for k in args._flag_sets},
            "base_xla_flags": runner.base_env.get("XLA_FLAGS", ""),
        },
        "workers": workers, "results": R,
    }
    return text, raw


def _traj_desc(args) -> str:
    e, s = (8, 10) if args.quick else (TRAJ_ENVS, TRAJ_STEPS)
    return f"{e} envs, {s} steps"


def _dev_cells(tr, key, report_steps):
    if not _ok(tr):
        return [(tr or {}).get("error", "–")[:60] if tr else "–" for _ in report_steps]
    d = tr.get(key)
    if not d:
        return ["–" for _ in report_steps]
    return [f"{d[str(s)]['max']:.2g} ({d[str(s)]['median_env']:.2g})" for s in report_steps]


def _phase_of(task, b, tasks, batches) -> str:
    rep = "ant_far" if "ant_far" in tasks else tasks[0]
    if task == rep:
        return "1"
    prio = [x for x in batches if x in PRIORITY_BATCHES] or [max(batches)]
    return "2" if b in prio else "3"


def _find_stock(R, stock, b):
    if stock is None:
        return None
    for ph in ("1", "2", "3"):
        r = R.get(f"{ph}:stock:{stock}:default:b{b}")
        if r is not None:
            return r
    return None


def _sanitize(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitize(v) for v in obj]
    return obj


def _display_command(argv: list[str]) -> str:
    return bu.display_command("experiments/bench_physics.py", argv, REPO)


# =====================================================================================
# CLI
# =====================================================================================


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=lambda s: [int(x) for x in s.split(",")], default=None,
                   help="comma-separated batch sizes (default 1,1024,4096,16384,65536; --quick: 1,8)")
    p.add_argument("--steps", type=int, default=None, help="steps per timed run (default 100; --quick: 5)")
    p.add_argument("--chunk", type=int, default=None, help="steps per compiled scan (default 10; --quick: 5)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs; the median is reported")
    p.add_argument("--target-rep-s", type=float, default=0.5, help="a slow configuration is timed over fewer chunks, about this long per run")
    p.add_argument("--tasks", type=lambda s: [x for x in s.split(",") if x], default=None,
                   help="comma-separated tasks (default: every MuJoCo task; --quick: ant_far,walker_keep)")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke test")
    p.add_argument("--skip-main", action="store_true", help="skip the main tables (experiments only)")
    p.add_argument("--skip-solver", action="store_true", help="skip the solver experiments")
    p.add_argument("--skip-flags", action="store_true", help="skip the XLA flag experiments")
    p.add_argument("--flag-sets", type=lambda s: [x for x in s.split(",") if x], default=None,
                   help=f"comma-separated flag sets out of {', '.join(FLAG_SETS)} "
                        f"(default: {','.join(DEFAULT_FLAG_SETS)}; --quick: triton_gemm_any)")
    p.add_argument("--extra-flag-set", action="append", default=[], metavar="NAME=FLAGS",
                   help="an additional XLA flag set to try (repeatable), e.g. 'unroll=--xla_gpu_enable_while_loop_unrolling=...'")
    p.add_argument("--json", default=None, help="write the raw results here")
    p.add_argument("--doc", default=os.path.join(REPO, "docs", "performance.md"), help="Markdown file for the 'physics' section")
    p.add_argument("--section", default="physics", help="name of the doc section to write")
    p.add_argument("--no-doc", action="store_true", help="do not write the doc")
    p.add_argument("--time-budget", type=float, default=420.0, help="seconds; later configurations are skipped once exceeded")
    p.add_argument("--cache-dir", default=os.path.join(REPO, ".jax_cache"), help="JAX persistent compilation cache")
    p.add_argument("--compile-workers", type=int, default=max(1, min(8, (os.cpu_count() or 2) // 2)),
                   help="threads compiling ahead of the timing")
    p.add_argument("--quiet-timing", action="store_true",
                   help="wait for the compiles running ahead before each timing (slower; no overlap at all)")
    p.add_argument("--dry-run", action="store_true", help="print the job list and exit")
    p.add_argument("--from-json", default=None, metavar="PATH",
                   help="no benchmark: re-render the tables of an earlier run's --json file and write them to --doc")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    q = args.quick
    args.batches = args.batches or ([1, 8] if q else list(DEFAULT_BATCHES))
    args.steps = args.steps or (5 if q else 100)
    args.chunk = min(args.chunk or (5 if q else 10), args.steps)
    return args


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    if args.worker:
        worker_main(args.worker)
        return 0
    if args.from_json:
        return render_from_json(args)

    # This process only plans and reports: keep jax off the accelerator here (the workers get
    # the original environment).
    base_env = dict(os.environ)
    os.environ["JAX_PLATFORMS"] = "cpu"
    start = _now()
    deadline = start + args.time_budget
    command = _display_command(argv)
    all_tasks = mjx_tasks()
    tasks = args.tasks or (["ant_far", "walker_keep"] if args.quick else all_tasks)
    unknown = [t for t in tasks if t not in all_tasks]
    if unknown:
        raise SystemExit(f"unknown or non-MuJoCo task(s) {unknown}; choose from {', '.join(all_tasks)}")
    args.cache_dir = os.path.abspath(args.cache_dir)
    os.makedirs(args.cache_dir, exist_ok=True)

    if args.quick:
        b = max(args.batches)
        sweeps = [("walker_keep", b, [(None, None), (1, 4)])]
        traj = (8, 10, (1, 5, 10))
        flag_pairs = [("ant_far", b)]
        flag_sets = args.flag_sets or ["triton_gemm_any"]
    else:
        sweeps, traj, flag_pairs = SOLVER_SWEEPS, (TRAJ_ENVS, TRAJ_STEPS, TRAJ_REPORT), FLAG_JOBS
        flag_sets = args.flag_sets or list(DEFAULT_FLAG_SETS)
    for item in args.extra_flag_set:
        name, sep, flags = item.partition("=")
        if not sep or not name:
            raise SystemExit(f"--extra-flag-set wants NAME=FLAGS; got {item!r}")
        FLAG_SETS[name] = flags
        if name not in flag_sets:
            flag_sets = [*flag_sets, name]
    bad = [f for f in flag_sets if f not in FLAG_SETS]
    if bad:
        raise SystemExit(f"unknown flag set(s) {bad}; choose from {', '.join(FLAG_SETS)}")
    args._sweeps = [] if args.skip_solver else [s for s in sweeps if s[0] in tasks]
    args._flag_pairs = [] if args.skip_flags else [p for p in flag_pairs if p[0] in tasks]
    args._flag_sets = [] if args.skip_flags or not args._flag_pairs else flag_sets
    args._solver_jobs = solver_jobs(tasks, args._sweeps, *traj)

    main_list = [] if args.skip_main else main_jobs(tasks, args.batches)
    # The model table is cheap: run it right after the first two timings.
    infos = info_jobs(tasks)
    jobs = main_list[:2] + infos + main_list[2:] + args._solver_jobs
    if args.dry_run:
        for j in jobs:
            print(j["id"])
        for name in args._flag_sets:
            for j in flag_jobs(name, tasks, args._flag_pairs):
                print(j["id"])
        print(f"{len(jobs)} jobs in the main worker; {len(args._flag_sets)} flag sets x {len(args._flag_pairs)} jobs")
        return 0
    runner = Runner(args, deadline, base_env)
    card = bu.card_name(use_jax=False)
    print(f"bench_physics: {len(jobs)} jobs in the main worker, {len(args._flag_sets)} flag sets; "
          f"budget {args.time_budget:.0f}s; card {card}", flush=True)

    def write_outputs(final: bool) -> None:
        text, raw = report(args, runner, tasks, args.batches, command, card_for(runner, card), args.quick)
        if final:
            print("\n" + text, flush=True)
        if args.json:
            os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump(_sanitize(raw), f, indent=1, default=str)
        if not args.no_doc:
            bu.write_section(args.doc, args.section, text, title="Performance")

    runner.on_progress = lambda: write_outputs(final=False)
    try:
        runner.run_worker(jobs, None, "main")
        write_outputs(final=False)
        for name in args._flag_sets:
            fj = flag_jobs(name, tasks, args._flag_pairs)
            if _now() > deadline - 20:
                for j in fj:
                    runner.results[j["id"]] = {"status": "skipped", "error": "skipped: time budget"}
                continue
            runner.run_worker(fj, FLAG_SETS[name], f"flags:{name}")
            write_outputs(final=False)
    finally:
        write_outputs(final=True)
    runner.log(f"done in {_now() - start:.0f}s" + (f"; raw results in {args.json}" if args.json else ""))
    return 0


def render_from_json(args) -> int:
    """Writes the doc section from a saved --json file (for example one fetched from the GPU machine)."""
    import types

    with open(args.from_json, encoding="utf-8") as f:
        raw = json.load(f)
    plan = raw["plan"]
    saved = argparse.Namespace(**raw["args"])
    saved._sweeps = [(t, b, [tuple(x) for x in s]) for t, b, s in plan["sweeps"]]
    saved._flag_pairs = [tuple(p) for p in plan["flag_pairs"]]
    saved._flag_sets = plan["flag_sets"]
    saved._solver_jobs = plan["solver_jobs"]
    FLAG_SETS.update(plan["flag_set_defs"])
    runner = types.SimpleNamespace(
        results=raw["results"], workers=raw["workers"], base_env={"XLA_FLAGS": plan["base_xla_flags"]}
    )
    text, _ = report(saved, runner, plan["tasks"], plan["batches"], raw["command"], raw["card"], plan["quick"],
                     date=raw["date"], versions=raw["versions"])
    print(text, flush=True)
    if not args.no_doc:
        bu.write_section(args.doc, args.section, text, title="Performance")
        print(f"wrote section '{args.section}' of {args.doc}", flush=True)
    return 0


def card_for(runner: Runner, fallback: str) -> str:
    """nvidia-smi's name when there is one, else what the main worker's jax reported."""
    if not fallback.startswith("CPU"):
        return fallback
    for w in runner.workers:
        if w.get("device_kind"):
            return f"{w['device_kind']} ({w.get('platform', '?')}; jax {w.get('jax', '?')})"
    return fallback


if __name__ == "__main__":
    sys.exit(main())
