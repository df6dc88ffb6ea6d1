"""Turns the study CSVs (experiments/studies.py) into the sections of docs/results.md.

    python -m experiments.report [--results experiments/results] [--doc docs/results.md]

Statistics, as the paper's tables: per run, the mean over its chunks of `episode_return_mean`
(the average episodic return over the whole of training, an area under the learning curve);
then the mean and the standard error (sample std / sqrt(n)) over seeds. The final return is
the mean over the last 10% of the chunks (at least one) of each run, then over seeds. Learning
curves (mean ± s.e. across seeds) go to `plots/` next to the document. A table leaves out the
rows without data and names them once below it (`folded_table`); a study not run is one line.
Sections are written with `write_section`, so text outside the markers is kept.
"""

from __future__ import annotations

import argparse
import csv
import functools
import glob
import json
import math
import os
import sys
from collections import defaultdict

from experiments import _bench_util as bu
from experiments import studies

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOT_RUN = "not yet run"  # a cell no study has measured; `folded_table` cuts it before a table is written
TABLE_NOT_RUN = "Not run: the command above produces this table."  # what stands for a table of no figure
# Table 1's variants (experiments/studies.py) and their labels, in plotting order.
BASELINE_LABELS = (("relara", "ReLara"), ("relara_batch_mean", "ReLara, batch-mean r_S"),
                   ("relara_constant", "ReLara, r_S = +1"), ("sac", "SAC"), ("sac_cleanrl", "SAC, CleanRL's settings"),
                   ("td3", "TD3"), ("ppo", "PPO"), ("rnd", "RND"), ("explors", "ExploRS"), ("rosa", "ROSA"))

# Our task -> the paper's name, for the tables (robot_reach and robot_push have no learning runs yet).
PAPER_NAMES = {
    "ant_stand": "AntStand", "ant_speed": "AntSpeed", "ant_far": "AntFar", "ant_very_far": "AntVeryFar",
    "walker_keep": "WalkerKeep", "humanoid_keep": "HumanKeep", "humanoid_stand": "HumanStand",
    "mountain_car": "MountainCar",
}
TASKS = tuple(PAPER_NAMES)
ROBOT_NAMES = {"robot_reach": "RobotReach", "robot_push": "RobotPush"}  # in Table 1's study, not in the ablations'
MISSING_TASKS = tuple(ROBOT_NAMES.values())

# The paper's Table 1: average episodic return ± standard error (MountainCar scaled by 1/100).
PAPER_T1_COLS = ("ReLara", "ROSA", "ExploRS", "SAC", "TD3", "RND", "PPO")
PAPER_T1 = {
    "AntStand": ("28.66 ± 1.82", "3.80 ± 0.03", "4.52 ± 0.04", "15.93 ± 0.69", "0.00 ± 0.00", "4.23 ± 0.03", "4.54 ± 0.04"),
    "AntSpeed": ("0.33 ± 0.02", "0.02 ± 0.00", "0.01 ± 0.00", "0.00 ± 0.00", "0.00 ± 0.00", "0.02 ± 0.00", "0.00 ± 0.00"),
    "AntFar": ("67.77 ± 4.30", "4.71 ± 0.28", "5.42 ± 0.22", "9.64 ± 0.57", "0.81 ± 0.02", "6.66 ± 0.25", "6.33 ± 0.24"),
    "AntVeryFar": ("64.07 ± 4.17", "0.64 ± 0.07", "1.67 ± 0.10", "20.73 ± 2.87", "0.81 ± 0.02", "1.00 ± 0.09", "1.80 ± 0.11"),
    "WalkerKeep": ("77.14 ± 8.77", "32.14 ± 1.19", "2.47 ± 0.13", "70.96 ± 8.10", "18.62 ± 0.75", "44.78 ± 1.39", "33.77 ± 1.11"),
    "HumanKeep": ("160.31 ± 7.30", "152.38 ± 4.98", "158.09 ± 4.42", "4.59 ± 0.84", "0.55 ± 0.03", "159.79 ± 4.27", "138.13 ± 12.64"),
    "HumanStand": ("29.72 ± 1.85", "8.55 ± 0.03", "8.63 ± 0.03", "9.31 ± 0.05", "5.72 ± 0.04", "8.67 ± 0.03", "8.36 ± 0.03"),
    "RobotReach": ("103.56 ± 7.18", "0.27 ± 0.03", "0.79 ± 0.04", "45.03 ± 4.92", "0.00 ± 0.00", "28.18 ± 2.53", "110.44 ± 15.00"),
    "RobotPush": ("58.71 ± 6.98", "0.00 ± 0.00", "0.20 ± 0.08", "0.55 ± 0.21", "0.00 ± 0.00", "0.04 ± 0.04", "0.00 ± 0.00"),
    "MountainCar": ("0.89 ± 0.01", "-0.90 ± 0.02", "-0.99 ± 0.02", "-0.05 ± 0.02", "0.00 ± 0.00", "0.94 ± 0.00", "0.93 ± 0.00"),
}
# Table 2: R(s, a), R(s).
PAPER_T2 = {
    "AntStand": ("28.66 ± 1.82", "25.87 ± 1.47"), "AntSpeed": ("0.33 ± 0.02", "0.00 ± 0.00"),
    "AntFar": ("67.77 ± 4.30", "56.12 ± 3.50"), "AntVeryFar": ("64.07 ± 4.17", "41.95 ± 3.23"),
    "WalkerKeep": ("77.14 ± 8.77", "79.27 ± 6.38"), "HumanKeep": ("160.31 ± 7.30", "108.89 ± 7.95"),
    "HumanStand": ("29.72 ± 1.85", "31.89 ± 1.89"), "RobotReach": ("103.56 ± 7.18", "48.42 ± 6.43"),
    "RobotPush": ("58.71 ± 6.98", "2.22 ± 0.68"), "MountainCar": ("0.89 ± 0.01", "0.78 ± 0.04"),
}
# Table 3: always, only the first half (pre-stage), only the second half (post-stage).
PAPER_T3 = {
    "AntStand": ("28.66 ± 1.82", "24.72 ± 1.64", "19.74 ± 0.97"), "AntSpeed": ("0.33 ± 0.02", "0.01 ± 0.00", "0.00 ± 0.00"),
    "AntFar": ("67.77 ± 4.30", "40.94 ± 3.98", "26.49 ± 2.99"), "AntVeryFar": ("64.07 ± 4.17", "34.60 ± 3.85", "28.69 ± 3.03"),
    "WalkerKeep": ("77.14 ± 8.77", "69.28 ± 5.63", "68.63 ± 6.37"), "HumanKeep": ("160.31 ± 7.30", "156.93 ± 7.42", "146.64 ± 8.01"),
    "HumanStand": ("29.72 ± 1.85", "18.22 ± 1.51", "10.26 ± 0.36"), "RobotReach": ("103.56 ± 7.18", "52.52 ± 6.25", "49.39 ± 5.45"),
    "RobotPush": ("58.71 ± 6.98", "40.04 ± 5.31", "12.27 ± 2.64"), "MountainCar": ("0.89 ± 0.01", "0.77 ± 0.04", "0.66 ± 0.05"),
}
# Table 4: beta = 0.1, 0.2 (default), 0.3, 0.4, 0.5.
BETAS = (0.1, 0.2, 0.3, 0.4, 0.5)
PAPER_T4 = {
    "AntStand": ("18.76 ± 0.90", "28.66 ± 1.82", "29.75 ± 1.68", "28.39 ± 1.83", "41.23 ± 2.79"),
    "AntSpeed": ("0.48 ± 0.03", "0.33 ± 0.02", "0.00 ± 0.00", "0.01 ± 0.00", "1.43 ± 0.06"),
    "AntFar": ("56.00 ± 3.54", "67.77 ± 4.30", "37.20 ± 2.70", "49.17 ± 3.27", "37.32 ± 2.57"),
    "AntVeryFar": ("5.41 ± 0.49", "64.07 ± 4.17", "39.06 ± 3.69", "1.51 ± 0.21", "13.93 ± 1.88"),
    "WalkerKeep": ("75.48 ± 6.02", "77.14 ± 8.77", "78.76 ± 6.30", "73.45 ± 5.92", "71.50 ± 5.91"),
    "HumanKeep": ("150.38 ± 7.60", "160.31 ± 7.30", "147.79 ± 7.72", "156.46 ± 7.51", "153.67 ± 7.45"),
    "HumanStand": ("15.66 ± 0.96", "29.72 ± 1.85", "36.95 ± 3.01", "23.85 ± 2.59", "17.36 ± 1.08"),
    "RobotReach": ("92.92 ± 7.16", "103.56 ± 7.18", "49.72 ± 5.34", "68.49 ± 7.26", "66.64 ± 7.72"),
    "RobotPush": ("0.31 ± 0.11", "58.71 ± 6.98", "5.58 ± 0.88", "0.41 ± 0.19", "0.11 ± 0.06"),
    "MountainCar": ("0.88 ± 0.02", "0.89 ± 0.01", "0.82 ± 0.02", "0.89 ± 0.02", "0.78 ± 0.03"),
}

COMMANDS = {
    "table1": "python -m experiments.studies table1 --seeds 8",
    "table1_1m": "python -m experiments.studies table1 --seeds 5 --total-steps 1e6 (with the earlier parallel preset)",
    "table2": "python -m experiments.studies table2 --seeds 5 --total-steps 1e6",
    "table3": "python -m experiments.studies table3 --seeds 5 --total-steps 1e6",
    "table4": "python -m experiments.studies table4 --seeds 5 --total-steps 1e6",
    "quirks": "python -m experiments.studies quirks --seeds 5 --total-steps 1e6",
    "presets": "python -m experiments.studies presets --tasks mountain_car ant_far --seeds 5 --total-steps 102400",
    "figure4": "python -m experiments.studies figure4 --seeds 5 --total-steps 1e6",
    "alpha": "python -m experiments.studies alpha --seeds 5 --total-steps 1e6",
    "batch": "python -m experiments.studies batch --tasks ant_far mountain_car --seeds 5 --total-steps 1e6",
    "sweep_preset": ("python -m experiments.studies sweep_preset --tasks ant_far ant_stand "
                     f"--seeds {studies.STUDY_SEEDS['sweep_preset']} --total-steps 1e6"),
    "recipe": "python -m experiments.studies recipe --seeds 5 --tasks <task> --total-steps <the task's budget>",
}
# Figure 4's five stages: the recorded chunk nearest to each of these env steps (the paper names
# two of its stages in the text, the reward agent's burn-in before 50,000 steps and 100,000).
FIELD_STAGES = (20_000, 100_000, 250_000, 500_000, 1_000_000)
# Filled by `main`: {(study, task, variant): (study, variant)} of the cells that reuse another study's runs.
ALIASED: dict[tuple[str, str, str], tuple[str, str]] = {}


# -- reading ---------------------------------------------------------------------------------------


def _num(text):
    if text is None or text == "":
        return float("nan")
    try:
        return float(text)
    except ValueError:
        return text


def load(results: str) -> dict[str, dict[tuple[str, str], list[dict]]]:
    """{study: {(task, variant): rows}} from `<results>/<study>/<task>__<variant>.csv`."""
    out: dict[str, dict[tuple[str, str], list[dict]]] = defaultdict(dict)
    for path in sorted(glob.glob(os.path.join(results, "*", "*__*.csv"))):
        if path.endswith(".field.csv"):
            continue
        study = os.path.basename(os.path.dirname(path))
        task, _, variant = os.path.basename(path)[:-4].partition("__")
        with open(path, newline="") as f:
            rows = [{k: (v if k in ("variant", "task", "preset", "card", "date") else _num(v)) for k, v in r.items()}
                    for r in csv.DictReader(f)]
        if rows:
            out[study][(task, variant)] = rows
    return out


def _flat(config: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in config.items():
        out.update(_flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {prefix + key: value})
    return out


def recipe_of(results: str, study: str, task: str, variant: str) -> tuple | None:
    """The settings the recipe study changed (`studies.BASE`'s fields), from a variant's sidecar,
    as (field, value) pairs; a field its config lacks was trained before the field existed, at
    BASE's value. None without a recorded config."""
    config = load_meta(results, study, task, variant).get("config")
    if not config:
        return None
    flat, base = _flat(config), dict(o.split("=", 1) for o in studies.BASE)
    return tuple((key, str(flat.get(key, value)).lower()) for key, value in base.items())


def resolve_aliases(data, results: str) -> dict[tuple[str, str, str], tuple[str, str]]:
    """Fills each aliased (study, variant) of `studies.ALIASES` that has no CSV of its own with
    the rows of the variant it reuses (`studies.py` trains it only once: same config): the runs
    its sidecar names (`studies.record_reuse`), or, for runs from before such records, those of
    the other study or of its earlier 1M-step runs (`<other>_1m`) trained with the study's own
    recipe (`recipe_of`: the same settings of the recipe study as the study's own runs of the
    task, or of any task where it has none) and, on a task the study ran, as many env steps.
    Returns {(study, task, variant): (other study, other variant)} of the cells filled."""
    from experiments import studies

    def steps(rows):
        return max(r["env_steps"] for r in rows)

    filled = {}
    for path in sorted(glob.glob(os.path.join(results, "*", "*__*.json"))):  # the reuses studies.py recorded
        with open(path) as f:
            meta = json.load(f)
        if "reused" in meta:
            other, other_variant = meta["reused"].split("/")
            rows = data.get(other, {}).get((meta["task"], other_variant))
            if rows:
                data.setdefault(meta["study"], {})[(meta["task"], meta["variant"])] = rows
                filled[(meta["study"], meta["task"], meta["variant"])] = (other, other_variant)
    recipe = functools.cache(functools.partial(recipe_of, results))  # each sidecar read once per call
    for (study, variant), (other, other_variant) in studies.ALIASES.items():  # runs from before the records
        own_cells = list(data.get(study, {}))
        for source in (other, f"{other}_1m"):
            for (task, v), rows in list(data.get(source, {}).items()):
                if v != other_variant or (task, variant) in data.get(study, {}):
                    continue
                own = [(t, w) for t, w in own_cells if t == task]
                if own and steps(data[study][own[0]]) != steps(rows):
                    continue
                if recipe(source, task, v) not in {recipe(study, t, w) for t, w in own or own_cells}:
                    continue
                data[study][(task, variant)] = rows
                filled[(study, task, variant)] = (source, other_variant)
    return filled


def load_field(results: str) -> list[dict]:
    """Figure 4's rows (`<results>/figure4/<task>__<variant>.field.csv`), numbers parsed."""
    rows = []
    for path in sorted(glob.glob(os.path.join(results, "figure4", "*.field.csv"))):
        with open(path, newline="") as f:
            rows += [{k: (v if k in ("variant", "task") else float(v)) for k, v in r.items()} for r in csv.DictReader(f)]
    return rows


def load_meta(results: str, study: str, task: str, variant: str) -> dict:
    path = os.path.join(results, study, f"{task}__{variant}.json")
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


# -- statistics ------------------------------------------------------------------------------------


def _finite(xs):
    return [x for x in xs if isinstance(x, float) and math.isfinite(x)]


def mean_se(xs):
    xs = _finite(xs)
    if not xs:
        return float("nan"), float("nan"), 0
    m = sum(xs) / len(xs)
    if len(xs) < 2:
        return m, float("nan"), 1
    var = sum((x - m) ** 2 for x in xs) / (len(xs) - 1)
    return m, math.sqrt(var / len(xs)), len(xs)


def _mean(xs):
    """The mean of the finite values of `xs`; NaN when there are none."""
    xs = _finite(xs)
    return sum(xs) / len(xs) if xs else float("nan")


def median(xs):
    """The median (upper, for an even count) of the finite values of `xs`; NaN when there are none."""
    xs = sorted(_finite(xs))
    return xs[len(xs) // 2] if xs else float("nan")


def fmt_seconds(value):
    """A seconds cell: one decimal, or '–' where the CSV has none (an empty or non-finite cell)."""
    return f"{value:.1f}" if isinstance(value, float) and math.isfinite(value) else "–"


def aggregate_rate(rows):
    """The median aggregate env steps/s of the program that trained `rows` (a merged program trains
    other variants' runs alongside); for a CSV without that column, the median per-run rate times
    these rows' runs."""
    aggregate = median([r.get("aggregate_steps_per_s", float("nan")) for r in rows])
    if aggregate != aggregate:
        aggregate = median([r["steps_per_s"] for r in rows]) * len(by_run(rows))
    return aggregate


def by_run(rows, beta=None):
    runs = defaultdict(list)
    for r in rows:
        if beta is not None and not math.isclose(float(r["beta"]), beta, abs_tol=1e-6):
            continue
        runs[int(r["run"])].append(r)
    return {k: sorted(v, key=lambda r: r["env_steps"]) for k, v in runs.items()}


def last_tenth(chunks):
    """The last 10% of a run's chunks (at least one): what every "final" figure averages."""
    return chunks[-max(1, math.ceil(0.1 * len(chunks))):]


def run_stats(rows, beta=None):
    """(whole-training mean ± s.e., final mean ± s.e., env steps per run) across seeds."""
    runs = by_run(rows, beta)
    if not runs:
        return None
    whole, final = [], []
    for chunks in runs.values():
        values = [c["episode_return_mean"] for c in chunks]
        whole.append(_mean(values))
        final.append(_mean(last_tenth(values)))
    steps = max(c["env_steps"] for chunks in runs.values() for c in chunks)
    return mean_se(whole), mean_se(final), int(steps)


def ended_chunks(rows):
    """'k of n': the (run, chunk) rows whose chunk saw at least one episode end. A return is
    only measured where an episode ended, so a small k means few (and possibly only
    successful, i.e. early-ending) episodes behind the figure."""
    if not rows:
        return NOT_RUN
    ended = sum(1 for r in rows if isinstance(r["episode_return_mean"], float)
                and math.isfinite(r["episode_return_mean"]))
    return f"{ended} of {len(rows)}"


def fmt(ms, scale=1.0):
    m, se, n = ms
    if n == 0:
        return "n/a (no episode ended)"
    if se != se:
        return f"{m * scale:.2f} (n={n})"
    return f"{m * scale:.2f} ± {se * scale:.2f}"


def fmt_task(task, ms):
    """Ours, raw; MountainCar also /100 (the paper's scale)."""
    if task == "mountain_car" and ms[2]:
        return f"{fmt(ms)} (/100: {fmt(ms, 0.01)})"
    return fmt(ms)


def header_lines(results, study, data, command):
    metas = [load_meta(results, study, t, v) for (t, v) in sorted(data)]
    cards = sorted({r.get("card", "") for rows in data.values() for r in rows[:1]} - {""})
    dates = sorted({r.get("date", "") for rows in data.values() for r in rows[:1]} - {""})
    lines = [f"- **Command:** `{command}`"]
    if cards:
        lines.append(f"- **Card:** {', '.join(cards)}")
    if dates:
        lines.append(f"- **Date:** {(dates[0] + ' … ' + dates[-1]) if len(dates) > 1 else dates[0]}")
    produced = sorted({m["command"] for m in metas if m.get("command")})
    for command_used in produced:
        lines.append(f"- **Data produced by:** `{command_used}`")
    versions = next((m["versions"] for m in metas if m.get("versions")), None)
    if versions:
        lines.append("- **Versions:** " + ", ".join(f"{k} {v}" for k, v in versions.items()))
    return lines, cards


def discussion(results, study):
    """The hand-written discussion of a study: `<results>/<study>/DISCUSSION.md`, kept beside its data."""
    path = os.path.join(results, study, "DISCUSSION.md")
    if os.path.exists(path):
        with open(path) as f:
            return f.read().strip()
    return None


def honesty(cards, results=None, study=None):
    written = discussion(results, study) if results and study else None
    if written and cards:
        return written
    if not cards:  # not run: its tables say so, once each
        return ""
    if all(c.startswith("CPU") or "(cpu)" in c for c in cards):
        return ("_No GPU results exist yet: the numbers in this section come from a tiny CPU smoke run that only "
                "proves the pipeline works; they say nothing about the algorithm._")
    return "_Discussion: not yet written (to be filled by hand after reading the numbers)._"


# -- plots -----------------------------------------------------------------------------------------


def curve(rows, beta=None):
    runs = by_run(rows, beta)
    steps = sorted({c["env_steps"] for chunks in runs.values() for c in chunks})
    means, ses = [], []
    for s in steps:
        m, se, _ = mean_se([c["episode_return_mean"] for chunks in runs.values() for c in chunks if c["env_steps"] == s])
        means.append(m)
        ses.append(0.0 if se != se else se)
    return steps, means, ses


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_curve(ax, rows, label=None, marker=None, markersize=3, wall_clock=False):
    """Mean ± s.e. of the episodic return across seeds, over env steps, or with `wall_clock` over
    train seconds: a chunk ends at the same wall time for every run of a program (they train
    vmapped), so a chunk's wall time is the mean over its rows."""
    x, m, se = curve(rows)
    if wall_clock:
        x = [_mean([r["wall_time"] for r in rows if r["env_steps"] == s]) for s in x]
    (line,) = ax.plot(x, m, label=label, marker=marker, markersize=markersize)
    ax.fill_between(x, [a - b for a, b in zip(m, se, strict=True)], [a + b for a, b in zip(m, se, strict=True)],
                    alpha=0.25, facecolor=line.get_color())
    ax.set_xlabel("train wall clock, s" if wall_clock else "env steps per run")
    ax.set_ylabel("episodic return")


def _save(plt, fig, path, rect=(0, 0, 1, 1)):
    fig.tight_layout(rect=rect)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def plot_curves(path, title, series):
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    for label, rows in series:
        _draw_curve(ax, rows, label)
    ax.set_title(title)
    ax.legend()
    _save(plt, fig, path)


def _log_x(ax):
    """A log x axis, set after its curves are drawn: ticks at 1, 2 and 5 of each decade (at 1 alone
    over more than about 2.5 decades), written as the tables write rates (200k, 1M, 20), and
    unlabelled minor ticks. Matplotlib's default labels the minor ticks of an axis that spans about
    a decade or less, in scientific notation, and they overlap."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.set_xscale("log")
    low, high = ax.get_xlim()  # read on the log scale, so both are positive
    subs = (1, 2, 5) if high <= 300 * low else (1,)  # over 2.5 decades, 1-2-5 labels crowd
    axis = ax.xaxis
    axis.set_major_locator(LogLocator(base=10, subs=subs))
    axis.set_major_formatter(FuncFormatter(lambda x, _: bu.fmt_rate(x)))
    axis.set_minor_formatter(NullFormatter())


def plot_presets(path, title, series):
    """Mean ± s.e. of the return against env steps (left) and against train wall clock (right),
    both on log scales, one line per preset. Chunks in which no episode ended have no return and
    leave gaps. Returns False, and writes nothing, when no series has a return at all (a log
    axis over no points cannot be drawn)."""
    if not any(_finite([r["episode_return_mean"] for r in rows]) for _, rows in series):
        return False
    plt = _pyplot()
    fig, (by_steps, by_wall) = plt.subplots(1, 2, figsize=(9, 3.6), dpi=100)
    for label, rows in series:
        if not _finite([r["episode_return_mean"] for r in rows]):
            label += " (no episode ended)"
        _draw_curve(by_steps, rows, label, marker="o", markersize=2)
        _draw_curve(by_wall, rows, marker="o", markersize=2, wall_clock=True)
    by_steps.set_xlabel("env steps per run (log scale)")
    by_wall.set_xlabel("train wall clock, s (log scale; compare one card)")
    for ax in (by_steps, by_wall):
        _log_x(ax)
    fig.suptitle(title)
    fig.legend(loc="lower center", ncol=1, fontsize=7, frameon=False)
    _save(plt, fig, path, rect=(0, 0.05 + 0.05 * len(series), 1, 1))
    return True


def presets_image(doc_dir, png, title, alt, task, series):
    """The Markdown line of a `plot_presets` PNG under `<doc_dir>/plots/`, or, when no series has a
    return, the line that says there is no curve."""
    if plot_presets(os.path.join(doc_dir, "plots", png), title, series):
        return f"![{alt}](plots/{png})"
    return f"(`{task}`: no curve: no episode ended in any chunk)"


# -- sections --------------------------------------------------------------------------------------


def folded_table(header, rows, keys=1):
    """`rows` as Markdown without the cells no study measured, then one line naming what was not run.

    A row none of whose own cells (after the first `keys`, the paper's columns aside) holds a
    figure is left out and named once in that line (a first column all of whose rows are left
    out, by that column alone); in the other rows an unmeasured cell reads "–". With no row
    left, the line stands for the whole table."""
    ours = [i for i, h in enumerate(header) if i >= keys and "paper" not in h.lower()]
    rows = [[str(c) for c in row] for row in rows]
    unrun = [all(row[i].startswith(NOT_RUN) or row[i] in ("–", "") for i in ours) for row in rows]
    if all(unrun):
        return TABLE_NOT_RUN
    left: dict[str, list[str]] = {}  # the rest of a row's key (its variant) -> the first columns (its tasks)
    for row, out in zip(rows, unrun, strict=True):
        if not out:
            continue
        whole = all(u for r, u in zip(rows, unrun, strict=True) if r[0] == row[0])
        first = row[0].replace("`", "")
        rest = "" if whole else " ".join(c.replace("`", "") for c in row[1:keys] if not c.startswith(NOT_RUN))
        if first not in left.setdefault(rest, []):
            left[rest].append(first)
    left = [", ".join(firsts) if not rest else f"{rest} ({', '.join(firsts)})" for rest, firsts in left.items()]
    kept = [row for row, out in zip(rows, unrun, strict=True) if not out]
    dashed = any(c.startswith(NOT_RUN) for row in kept for c in row)
    notes = ([f"Rows not run: {'; '.join(left)}."] if left else []) + (['"–": not run.'] if dashed else [])
    table = bu.markdown_table(header, [[c.replace(NOT_RUN, "–") for c in row] for row in kept])
    return table + ("\n\n" + " ".join(notes) if notes else "")


def bootstrap_difference(a, b, resamples=10_000, seed=0):
    """(mean(a) - mean(b), 2.5% and 97.5% percentiles of the same difference over `resamples`
    resamplings of each group's runs with replacement): a 95% percentile bootstrap interval."""
    import numpy as np

    a, b = np.asarray(_finite(a)), np.asarray(_finite(b))
    if len(a) < 2 or len(b) < 2:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    diffs = (rng.choice(a, (resamples, len(a))).mean(1) - rng.choice(b, (resamples, len(b))).mean(1))
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return float(a.mean() - b.mean()), float(lo), float(hi)


def until(rows, env_steps):
    """The rows of chunks that end at or before `env_steps`."""
    return [r for r in rows if r["env_steps"] <= env_steps]


def table1_cells(task, rows):
    """One Table 1 cell: final return (last 10%), mean return over training, final value of the task's
    goal metric, how many runs reach the goal, and the medians of their env steps and seconds to it
    (compile plus train seconds of the program, which trains all its runs at once)."""
    metric, threshold = studies.goal_of(task)
    runs = by_run(rows)
    finals, wholes, metric_final, steps_to, seconds_to = [], [], [], [], []
    for chunks in runs.values():
        tail = last_tenth(chunks)
        finals.append(_mean([c["episode_return_mean"] for c in tail]))
        wholes.append(_mean([c["episode_return_mean"] for c in chunks]))
        metric_final.append(_mean([c.get(metric, float("nan")) for c in tail]))
        hit = next((c for c in chunks if isinstance(c.get(metric), float) and c[metric] >= threshold), None)
        if hit is not None:
            steps_to.append(float(hit["env_steps"]))
            seconds_to.append(time_to_goal(chunks, metric, threshold))
    return {"final": finals, "whole": wholes, "metric": metric_final, "reached": len(steps_to), "runs": len(runs),
            "steps_to": median(steps_to), "seconds_to": median(seconds_to)}


TABLE1_REFERENCE = "sac"  # the differences are each column minus SAC on our recipe


def section_table1(results, data, doc_dir):
    """Table 1 at each task's budget: every column's figures, and each column minus SAC with a 95%
    bootstrap interval at the env steps both trained; plots against wall clock and env steps."""
    data = data.get("table1", {})
    lines, cards = header_lines(results, "table1", data, COMMANDS["table1"])
    out = ["## Table 1: ReLara vs the baselines at each task's budget", "", *lines, ""]
    if not data:
        return "\n".join(out + [TABLE_NOT_RUN, ""])
    labels = dict(BASELINE_LABELS)
    header = ["task", "column", "runs", "env steps per run", "final return (last 10%)", "mean return over training",
              "goal metric (last 10%)", "runs at the goal", "env steps to the goal (median)",
              "seconds to the goal (median, compile included)", "program: runs, train s, aggregate env steps/s"]
    diff_header = ["task", "column", "at env steps", "final return: column - SAC [95% interval]",
                   "mean return over training: column - SAC [95% interval]", "paper: ReLara - SAC"]
    table, diffs, plots = [], [], []
    for task in studies.TASKS:
        present = [v for v, _ in BASELINE_LABELS if (task, v) in data]
        if not present:
            continue
        metric, threshold = studies.goal_of(task)
        for v in present:
            rows, meta = data[(task, v)], load_meta(results, "table1", task, v)
            c = table1_cells(task, rows)
            stopped = meta.get("stopped")
            steps = f"{int(max(r['env_steps'] for r in rows)):,}" + (f" of {stopped['of']:,} (stopped at the time limit)"
                                                                       if stopped else "")
            program = (f"{bu.program_runs(meta)}, {meta['train_s']:.0f} s, {bu.fmt_rate(aggregate_rate(rows))}"
                       if meta.get("train_s") else "–")
            table.append([f"`{task}`", labels[v], str(c["runs"]), steps, fmt(mean_se(c["final"])),
                          fmt(mean_se(c["whole"])), f"{metric.replace('episode_return_mean', 'return')} "
                          f"{fmt(mean_se(c['metric']))} (goal {threshold:g})", f"{c['reached']} of {c['runs']}",
                          f"{c['steps_to']:,.0f}" if c["reached"] else "not reached",
                          f"{c['seconds_to']:.0f}" if c["reached"] else "not reached", program])
        if TABLE1_REFERENCE in present:
            ref = data[(task, TABLE1_REFERENCE)]
            for v in present:
                if v == TABLE1_REFERENCE:
                    continue
                common = min(max(r["env_steps"] for r in data[(task, v)]), max(r["env_steps"] for r in ref))
                a, b = table1_cells(task, until(data[(task, v)], common)), table1_cells(task, until(ref, common))
                cells = []
                for key in ("final", "whole"):
                    d, lo, hi = bootstrap_difference(a[key], b[key])
                    cells.append(f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]")
                paper = PAPER_T1.get({**PAPER_NAMES, **ROBOT_NAMES}.get(task, ""))
                paper_diff = "–"
                if paper and v == "relara":
                    relara_p, sac_p = (float(paper[PAPER_T1_COLS.index(k)].split(" ")[0]) for k in ("ReLara", "SAC"))
                    paper_diff = f"{relara_p - sac_p:+.2f} (whole training)"
                diffs.append([f"`{task}`", labels[v], f"{int(common):,}", *cells, paper_diff])
        png = os.path.join("plots", f"table1_{task}.png")
        plot_recipe(os.path.join(doc_dir, png), task, [(labels[v], data[(task, v)]) for v in present])
        plots.append(f"![{task}: return against wall clock and env steps]({png})")
    note = ("Each column's runs are seeds 0-7 vmapped in one program; columns that differ only in the shaping "
            "share one (the program column gives its runs: on `ant_far` the three ReLara columns trained as 24). Final: the last 10% of chunks; mean over training: the mean over "
            "all chunks, the paper's statistic; both mean ± s.e. over seeds. Goal: the recipe study's goal on its "
            "four tuning tasks, a success rate of 0.6 elsewhere; the steps and seconds to it are the medians over "
            "the runs that reach it, the seconds from the program's start (its compile included), so they depend on "
            "how many runs the program trains. The differences compare each column with SAC on our recipe at the "
            "env steps both trained, with a 95% percentile bootstrap interval over seeds (10,000 resamples).")
    return "\n".join(out + [note, "", bu.markdown_table(header, table), "", bu.markdown_table(diff_header, diffs), "",
                             *plots, "", section_reward_agent(data, doc_dir), honesty(cards, results, "table1"), ""])


DIAGNOSTIC = ("reward_agent/critic_slope_suggestion", "reward_agent/critic_slope_action", "collected_suggestion_mean",
              "collected_suggestion_std")


def section_reward_agent(data, doc_dir):
    """What the reward agent learns: its critic's mean |dQ/dr_S| against its mean |dQ/da| on the
    batch, and the mean and spread of the suggestions collected, per ReLara column, median over
    runs at a few chunks; one plot per task."""
    header = ["task", "column", "env steps", "|dQ/dr_S|", "|dQ/da|", "ratio", "suggestion mean", "suggestion std"]
    table, plots = [], []
    for task in studies.TASKS:
        present = [v for v in ("relara", "relara_batch_mean", "relara_constant") if (task, v) in data]
        if not present:
            continue
        series = {}
        for v in present:
            by_steps = defaultdict(list)
            for r in data[(task, v)]:
                by_steps[r["env_steps"]].append(r)
            steps = sorted(by_steps)
            series[v] = (steps, {k: [median([r.get(k, float("nan")) for r in by_steps[s]]) for s in steps]
                                 for k in DIAGNOSTIC})
            for i in sorted({0, len(steps) // 3, 2 * len(steps) // 3, len(steps) - 1}):
                s, q = steps[i], {k: series[v][1][k][i] for k in DIAGNOSTIC}
                table.append([f"`{task}`", dict(BASELINE_LABELS)[v], f"{int(s):,}", f"{q[DIAGNOSTIC[0]]:.3f}",
                              f"{q[DIAGNOSTIC[1]]:.3f}", f"{q[DIAGNOSTIC[0]] / q[DIAGNOSTIC[1]]:.2f}",
                              f"{q[DIAGNOSTIC[2]]:+.3f}", f"{q[DIAGNOSTIC[3]]:.3f}"])
        png = os.path.join("plots", f"reward_agent_{task}.png")
        plot_reward_agent(os.path.join(doc_dir, png), task, series)
        plots.append(f"![{task}: the reward agent's critic slopes and suggestions]({png})")
    if not table:
        return ""
    return "\n".join(["### What the reward agent learns", "",
                       "The reward agent's critic Q(s, a, r_S) on a batch at each chunk's end: the mean |dQ/dr_S| "
                       "(its slope in its own action) against the mean |dQ/da| (its slope in the policy agent's "
                       "action), and the mean and standard deviation of the suggestions r_S collected in the chunk; "
                       "medians over runs. A uniform suggestion on [-1, 1] has a standard deviation of 0.577.", "",
                       bu.markdown_table(header, table), "", *plots, ""])


def plot_reward_agent(path, task, series):
    """Left: |dQ/dr_S| and |dQ/da| against env steps per column; right: the suggestions' mean and std."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4), dpi=100)
    for v, (steps, q) in series.items():
        label = dict(BASELINE_LABELS)[v]
        (line,) = axes[0].plot(steps, q[DIAGNOSTIC[0]], label=f"{label}: |dQ/dr_S|")
        axes[0].plot(steps, q[DIAGNOSTIC[1]], "--", color=line.get_color(), label=f"{label}: |dQ/da|")
        (line,) = axes[1].plot(steps, q[DIAGNOSTIC[2]], label=f"{label}: mean")
        axes[1].plot(steps, q[DIAGNOSTIC[3]], "--", color=line.get_color(), label=f"{label}: std")
    axes[0].set_title(f"{task}: the reward agent's critic slopes")
    axes[1].set_title(f"{task}: the suggestions collected")
    for ax in axes:
        ax.set_xlabel("env steps per run")
        ax.legend(fontsize=6)
    _save(plt, fig, path)


def section_table1_1m(results, data, doc_dir):
    """The 1M-step table of the earlier parallel preset (2048 envs, 12 gradient steps at batch 1024,
    α from 1, one-step targets), the paper's seven columns beside it."""
    data = data.get("table1_1m", {})
    lines, cards = header_lines(results, "table1_1m", data, COMMANDS["table1_1m"])
    header = ["Task", "env steps/run", "ReLara ours (whole training)", "ReLara ours (final 10%)", "ReLara paper",
              "SAC ours (whole training)", "SAC ours (final 10%)", "SAC paper"]
    header += [f"{b} ours (paper)" for b in ("TD3", "PPO", "RND")]
    labels = [(v, lb) for v, lb in BASELINE_LABELS if v in ("relara", "sac", "td3", "ppo", "rnd")]
    header += ["run-chunks with an ended episode (" + " / ".join(lb for _, lb in labels) + ")"]
    table = []
    for task in TASKS:
        name = PAPER_NAMES.get(task, task)
        paper = dict(zip(PAPER_T1_COLS, PAPER_T1[name], strict=True))
        stats = {v: run_stats(data[(task, v)]) if (task, v) in data else None for v in ("relara", "sac")}
        steps = max((s[2] for s in stats.values() if s), default=None)
        row = [f"{name} (`{task}`)", str(steps) if steps else NOT_RUN]
        for v, col in (("relara", "ReLara"), ("sac", "SAC")):
            s = stats[v]
            row += [fmt_task(task, s[0]) if s else NOT_RUN, fmt_task(task, s[1]) if s else NOT_RUN, paper[col]]
        for b in ("TD3", "PPO", "RND"):
            rows = data.get((task, b.lower()))
            if rows:
                whole, final, _ = run_stats(rows)
                row.append(f"{fmt_task(task, whole)}; final {fmt_task(task, final)} (paper {paper[b]})")
            else:
                row.append(f"{NOT_RUN} ({paper[b]})")
        row.append(" / ".join(ended_chunks(data.get((task, v), [])) for v, _ in labels))
        table.append(row)
    body = ["## Table 1 at 1M env steps, with the earlier parallel preset", "", *lines, "",
            "Ours: average episodic return over the whole of training (the mean over chunks of each run's "
            "`episode_return_mean`, then mean ± standard error across seeds, as the paper's Table 1), and the "
            "final return (the last 10% of training). The paper's MountainCar row is scaled by 1/100 (its "
            "success reward is 100); ours is shown raw and /100. TD3, PPO and RND (`algo=td3|ppo|rnd`, CleanRL "
            "defaults) show our whole-training and final figures beside the paper's. A return is "
            "measured only from episodes that ended inside a chunk: the last column counts the (run, chunk) rows "
            "that saw one, so a low count (long time limits, few env steps per env) means a figure from few "
            "episodes, biased towards the episodes that end early.", "",
            folded_table(header, table), "", honesty(cards, results, "table1_1m"), ""]
    return "\n".join(body)


def alias_note(study: str) -> str:
    reused = sorted({(v, other) for (s, _t, v), other in ALIASED.items() if s == study})
    if not reused:
        return ""
    parts = [f"`{v}` reuses `{o[0]}/{o[1]}`" for v, o in reused]
    return ("Reused runs: " + "; ".join(parts) + " (the same composed config, checked by `studies.py` before "
            "it skips training; the runs are not repeated).")


def _ablation(results, data, study, title, variants, paper, note, beta_mode=False):
    data = data.get(study, {})
    lines, cards = header_lines(results, study, data, COMMANDS[study])
    note = " ".join(x for x in (note, alias_note(study)) if x)
    header = ["Task", "env steps/run"]
    for label in variants.values():
        header += [f"{label} ours", f"{label} paper"]
    table = []
    for task in TASKS + MISSING_TASKS:
        name = PAPER_NAMES.get(task, task)
        row = [name if task in MISSING_TASKS else f"{name} (`{task}`)"]
        cells, steps = [], None
        for i, key in enumerate(variants):
            if task in MISSING_TASKS:
                s = None
            elif beta_mode:
                rows = data.get((task, "beta_sweep"))
                s = run_stats(rows, beta=key) if rows else None
            else:
                s = run_stats(data[(task, key)]) if (task, key) in data else None
            if s:
                steps = s[2]
            ours = fmt_task(task, s[0]) if s else NOT_RUN
            cells += [ours, paper[name][i]]
        row.append("–" if task in MISSING_TASKS else (str(steps) if steps else NOT_RUN))
        table.append(row + cells)
    return "\n".join([f"## {title}", "", *lines, "", note, "", folded_table(header, table), "", honesty(cards, results, study), ""])


def section_table2(results, data, _doc_dir):
    return _ablation(results, data, "table2", "Table 2: reward agent input R(s, a) vs R(s)",
                     {"sa": "R(s,a)", "s": "R(s)"}, PAPER_T2,
                     "Average episodic return over the whole of training ± s.e. across seeds (`reward_agent.input`).")


def section_table3(results, data, _doc_dir):
    return _ablation(results, data, "table3", "Table 3: reward agent only in the first or second half",
                     {"always": "always", "first_half": "first half only", "second_half": "second half only"},
                     PAPER_T3, "Average episodic return over the whole of training ± s.e. across seeds "
                               "(`reward_agent.active`).")


def section_table4(results, data, _doc_dir):
    return _ablation(results, data, "table4", "Table 4: the suggested-reward weight β",
                     {b: f"β={b}" for b in BETAS}, PAPER_T4,
                     "Average episodic return over the whole of training ± s.e. across seeds; all β and seeds of a "
                     "task are one vmapped program.", beta_mode=True)


def _comparison(results, data, study, title, variants, note, extra=()):
    data = data.get(study, {})
    lines, cards = header_lines(results, study, data, COMMANDS[study])
    note = " ".join(x for x in (note, "Steps/s is the median over chunks; the train wall time excludes compilation.",
                                alias_note(study)) if x)
    header = ["Task", "variant", "env steps/run", "return (whole training)", "return (final 10%)",
              "steps/s per run", "aggregate steps/s", "compile s", "train wall s"]
    table = []
    for task in TASKS:
        for key, label in variants.items():
            rows = data.get((task, key))
            if not rows:
                if any((task, k) in data for k in variants):
                    table.append([f"`{task}`", label] + [NOT_RUN] * 7)
                continue
            s = run_stats(rows)
            last = max(rows, key=lambda r: r["env_steps"])
            table.append([f"`{task}`", label, str(s[2]), fmt_task(task, s[0]), fmt_task(task, s[1]),
                          bu.fmt_rate(median([r["steps_per_s"] for r in rows])), bu.fmt_rate(aggregate_rate(rows)),
                          fmt_seconds(last["compile_s"]), f"{last['wall_time']:.1f}"])
    return "\n".join([f"## {title}", "", *lines, "", note, "", folded_table(header, table, keys=2), "", *extra,
                      honesty(cards, results, study), ""])


def section_quirks(results, data, _doc_dir):
    return _comparison(results, data, "quirks", "Quirks of the authors' code",
                       {"default": "per-sample shaping, bootstrapped truncation (ours)",
                        "batch_mean": "shaping=batch_mean (authors' code)",
                        "no_bootstrap": "bootstrap_truncation=false (authors' code)"},
                       "The two departures of the authors' code from the paper (docs: the spec's quirks 1 and 2), "
                       "each switched on alone.")


def section_batch(results, data, _doc_dir):
    def label(envs, grad_steps, batch):
        return f"{envs} envs, {grad_steps} gradient steps at batch {batch}, {grad_steps * batch / envs:g} samples/transition"

    labels = {"default": label(2048, 12, 1024) + " (default)",
              **{studies.batch_variant(*sizes): label(*sizes) for sizes in studies.BATCH_CANDIDATES}}
    return _comparison(results, data, "batch", "Less work per gradient step against the default preset (not in the paper)",
                       labels,
                       "The default preset against the candidates of docs/performance.md (section "
                       "\"Choosing the preset before the recipe study\") that scale better over vmapped runs: does less work "
                       "per gradient step cost learning at equal env steps?")


def difference(a, b):
    """'a - b (z combined s.e.)' of two (mean, s.e., n) triples."""
    if not (a[2] and b[2]) or a[1] != a[1] or b[1] != b[1]:
        return "–"
    combined = math.sqrt(a[1] ** 2 + b[1] ** 2)
    z = (a[0] - b[0]) / combined if combined > 0 else float("nan")
    return f"{a[0] - b[0]:+.2f} ({z:+.1f} s.e.)"


def section_sweep_preset(results, data, doc_dir):
    """A many-seed sweep on one card: the default preset against preset=sweep, which trains more
    env steps per run in the same program size. Compared at the default's env steps per run and
    at its train wall time T (each run's chunks up to then)."""
    study = data.get("sweep_preset", {})
    lines, cards = header_lines(results, "sweep_preset", study, COMMANDS["sweep_preset"])
    base = {"parallel": "default (`preset=parallel`)", "sweep": "`preset=sweep`"}
    trained_header = ["Task", "variant", "card", "runs", "env steps/run", "train wall s", "steps/s per run",
                      "aggregate env steps/s", "compile s"]
    budget_header = ["Task", "budget", "variant", "env steps/run by then", "return (whole training so far)",
                     "return (final 10% so far)", "final 10%: sweep - default"]
    trained, budgets, plots = [], [], []
    for task in TASKS:
        present = {v: study[(task, v)] for v in base if (task, v) in study}
        if not present:
            continue
        names = dict(base)  # with the sizes each variant trained at, from its sidecar
        for variant in present:
            config = load_meta(results, "sweep_preset", task, variant).get("config")
            if config:
                names[variant] += (f": {config['num_envs']} envs, {config['grad_steps']} gradient steps at batch "
                                   f"{config['policy_agent']['batch_size']}")
        for variant, rows in present.items():
            last = max(rows, key=lambda r: r["env_steps"])
            trained.append([f"`{task}`", names[variant], rows[0].get("card", ""), str(len(by_run(rows))),
                            f"{int(last['env_steps']):,}", f"{max(r['wall_time'] for r in rows):.1f}",
                            bu.fmt_rate(median([r["steps_per_s"] for r in rows])),
                            bu.fmt_rate(aggregate_rate(rows)), fmt_seconds(last["compile_s"])])
        default = present.get("parallel")
        if default is None:
            budgets.append([f"`{task}`", "the default's", NOT_RUN, NOT_RUN, NOT_RUN, NOT_RUN, "–"])
        else:
            steps, seconds = max(r["env_steps"] for r in default), max(r["wall_time"] for r in default)
            for label, column, limit in ((f"equal env steps: {int(steps):,}", "env_steps", steps),
                                         (f"equal wall clock: the default's T = {seconds:.1f} s", "wall_time", seconds)):
                finals = {}
                for variant in base:
                    rows = present.get(variant)
                    done = [r for r in rows if r[column] <= limit] if rows else []
                    if not done:
                        budgets.append([f"`{task}`", label, names[variant], NOT_RUN if not rows else "no chunk by then",
                                        "–", "–", "–"])
                        continue
                    whole, final, reached = run_stats(done)
                    finals[variant] = final
                    budgets.append([f"`{task}`", label, names[variant], f"{reached:,}", fmt_task(task, whole),
                                    fmt_task(task, final),
                                    difference(final, finals["parallel"]) if variant == "sweep" and "parallel" in finals
                                    else "–"])
        plots.append(presets_image(doc_dir, f"sweep_preset_{task}.png",
                                   f"{PAPER_NAMES.get(task, task)}: default vs preset=sweep",
                                   f"{task}: default vs preset=sweep", task,
                                   [(f"{base[v].replace('`', '')}, {len(by_run(r))} runs, {r[0].get('card', '')}", r)
                                    for v, r in present.items()]))
    note = ("Not in the paper. A sweep of many seeds in one vmapped program, as a researcher would run it on one "
            "card: the default preset for `--total-steps` env steps per run, and `preset=sweep` for "
            f"{studies.STEP_FACTORS[('sweep_preset', 'sweep')]:g}x as many (its 32-run aggregate was about 2.2x "
            "the default's in docs/performance.md), so that its curve covers the default's train wall time. Both "
            "are compared at the default's env steps per run, and at its train wall time T: each run's chunks "
            "that had ended by then (the wall clock is training time from the first chunk and excludes "
            "compilation). Returns as Table 1: per run the mean over chunks (whole training) and over the last "
            "10% of chunks, then mean ± s.e. across seeds; the last column is the sweep preset's final-10% "
            "return minus the default's, in units of their combined standard error.")
    seeds = studies.STUDY_SEEDS["sweep_preset"]
    return "\n".join([f"## A {seeds}-seed sweep: the default preset against `preset=sweep` at equal wall clock (not in the paper)",
                      "", *lines, "", note, "", folded_table(trained_header, trained, keys=2), "",
                      folded_table(budget_header, budgets, keys=3), "",
                      *([("Learning curves (mean ± s.e. across seeds) against env steps and against train wall "
                          "clock:"), "", *plots, ""] if plots else []),
                      honesty(cards, results, "sweep_preset"), ""])


def rows_until(rows, seconds):
    """The rows of the chunks that had ended by `seconds` of training (`wall_time` <= seconds)."""
    return [r for r in rows if r["wall_time"] <= seconds]


def at_wall_clock(task, rows, seconds):
    """(env steps per run reached by `seconds` of training, the return over the chunks so far:
    the whole-training statistic of `run_stats` restricted to those chunks)."""
    done = rows_until(rows, seconds)
    if not done:
        return f"no chunk finished by {seconds:.1f} s", "–"
    steps = f"{int(max(r['env_steps'] for r in done)):,}"
    if len(done) == len(rows):
        steps += f" (finished at {max(r['wall_time'] for r in rows):.1f} s)"
    return steps, fmt_task(task, run_stats(done)[0])


def presets_wall_clock(data):
    """The presets at equal wall clock: at the paper preset's train wall time T, and at the
    parallel preset's T2, the env steps each had reached and its return so far."""
    presets, table1 = data.get("presets", {}), data.get("table1_1m", {})
    header = ["Task", "budget", "variant", "card", "env steps/run by then", "return (chunks so far)"]
    table = []
    for task in TASKS:
        sources = [("preset=paper", presets.get((task, "paper"))), ("preset=parallel", presets.get((task, "parallel"))),
                   ("preset=parallel, Table 1's 1M-step runs", table1.get((task, "relara")))]
        if not (sources[0][1] or sources[1][1]):
            continue
        for (_, rows), budget in zip(sources[:2], ("T = the paper preset's", "T2 = the parallel preset's"), strict=True):
            if not rows:
                table.append([f"`{task}`", f"{budget} train wall time", NOT_RUN, "", NOT_RUN, NOT_RUN])
                continue
            seconds = max(r["wall_time"] for r in rows)
            for label, other in sources:
                cells = at_wall_clock(task, other, seconds) if other else (NOT_RUN, NOT_RUN)
                table.append([f"`{task}`", f"{budget} train wall time, {seconds:.1f} s", label,
                              other[0].get("card", "") if other else "", *cells])
    return ["### At equal wall clock", "",
            "T is the paper preset's train wall time, T2 the parallel preset's (this study's runs). At each: "
            "the env steps per run of the last chunk that had ended by then, and the average episodic return "
            "over the chunks so far (per run, then mean ± s.e. across seeds); a run that ended before the "
            "budget is marked finished, with its own time. Compare seconds only between rows of the same card.", "",
            folded_table(header, table, keys=3), ""]


def presets_plots(data, doc_dir):
    """One PNG per task with presets data: both presets, and Table 1's 1M-step parallel runs."""
    presets, table1 = data.get("presets", {}), data.get("table1_1m", {})

    def series_of(name, rows):
        return f"{name}, {int(max(r['env_steps'] for r in rows)):,} steps, {rows[0].get('card', '')}", rows

    lines = []
    for task in TASKS:
        series = [series_of(f"preset={v}", presets[(task, v)]) for v in ("paper", "parallel") if (task, v) in presets]
        if not series:
            continue
        if (task, "relara") in table1:
            series.append(series_of("preset=parallel, Table 1", table1[(task, "relara")]))
        lines.append(presets_image(doc_dir, f"presets_{task}.png", f"{PAPER_NAMES.get(task, task)}: presets",
                                   f"{task} presets", task, series))
    if lines:
        lines = ["Learning curves (mean ± s.e. across seeds) against env steps and against train wall clock:", "",
                 *lines, ""]
    return lines


def section_presets(results, data, doc_dir):
    return _comparison(results, data, "presets", "Presets: parallel vs paper at equal env steps and at equal wall clock",
                       {"parallel": "preset=parallel", "paper": "preset=paper"},
                       "The same env steps per run with the default massively parallel preset and the paper's "
                       "one-env, one-update-per-step preset; the wall clock of each is recorded (the chunk sizes "
                       "are chosen so that both train the same env steps). The wall clock is training time from "
                       "the first chunk's start and excludes compilation; the parallel preset's 1M-step figures "
                       "come from Table 1's ReLara runs (the same preset and β, trained longer).",
                       extra=presets_wall_clock(data) + presets_plots(data, doc_dir))


def final_value(rows, key):
    """Mean over runs of `key` in each run's last chunk (NaN when absent)."""
    values = _finite([chunks[-1].get(key) for chunks in by_run(rows).values()])
    return sum(values) / len(values) if values else float("nan")


def section_alpha(results, data, _doc_dir):
    study, table1 = data.get("alpha", {}), data.get("table1_1m", {})
    lines, cards = header_lines(results, "alpha", study, COMMANDS["alpha"])
    columns = (("SAC, α lr 1e-4 (Table 1)", table1, "sac"), ("SAC, α lr 3e-3", study, "sac"),
               ("ReLara, α lr 1e-4 (Table 1)", table1, "relara"), ("ReLara, α lr 3e-3", study, "relara"),
               ("ReLara, α lr 3e-3, reward agent without entropy", study, "relara_ra_no_entropy"))
    header = ["Task"] + [label for label, _, _ in columns] + ["policy agent's α at the end (3e-3: SAC / ReLara / ReLara, RA without entropy)"]
    table = []
    for task in TASKS:
        row = [f"`{task}`"]
        for _, source, variant in columns:
            rows = source.get((task, variant))
            if rows:
                whole, final, _ = run_stats(rows)
                row.append(f"{fmt_task(task, whole)}; final {fmt_task(task, final)}")
            else:
                row.append(NOT_RUN)
        alphas = [final_value(study[(task, v)], "policy_agent/alpha") if (task, v) in study else float("nan")
                  for v in ("sac", "relara", "relara_ra_no_entropy")]
        row.append(" / ".join("–" if a != a else f"{a:.3g}" for a in alphas))
        table.append(row)
    note = ("Not in the paper. The default preset makes about 5,950 gradient steps per agent in a run of "
            "1,024,000 env steps; "
            "an Adam step moves log α by about the learning rate, so at the paper's `alpha_lr` 1e-4 α can fall "
            "only from 1 to about 0.55 (measured: 0.59 at 1M env steps in the CLI run of `ant_far`), and the "
            "entropy bonus outweighs sparse rewards of at most 1 per step. This study trains the SAC-family "
            "agents of Table 1 again with `alpha_lr` 3e-3 (policy agent; the reward agent's too, or the paper's "
            "reward agent without an entropy term), everything else equal. Returns: whole training; final 10%.")
    return "\n".join(["## The entropy coefficient's learning rate at the default preset", "", *lines, "", note, "",
                      folded_table(header, table), "", honesty(cards, results, "alpha"), ""])


def section_wallclock(results, data, _doc_dir):
    """Every trained variant's wall clock next to its env steps, from the JSON sidecars."""
    header = ["study", "task", "variant", "card", "runs", "env steps per run", "train s", "compile s",
              "env steps/s per run", "aggregate env steps/s"]
    table = []
    for path in sorted(glob.glob(os.path.join(results, "*", "*__*.json"))):
        study = os.path.basename(os.path.dirname(path))
        task, _, variant = os.path.basename(path)[:-5].partition("__")
        meta = load_meta(results, study, task, variant)
        if not meta.get("train_s"):
            continue
        steps, runs, train_s = meta["trained_steps"], bu.program_runs(meta), meta["train_s"]
        if meta.get("program"):  # trained in a merged program: the seconds are the program's
            variant = f"{variant} (one program of {runs} runs with {len(meta['program']['items']) - 1} other variants)"
        table.append([study, f"`{task}`", variant, meta.get("card", "?"), runs, f"{steps:,}", f"{train_s:.1f}",
                      f"{meta['compile_s']:.1f}" if meta.get("compile_s") is not None else "not recorded", bu.fmt_rate(steps / train_s),
                      bu.fmt_rate(steps * runs / train_s)])
    body = ["## Wall clock of every run", "",
            "Not in the paper (its runs took about 20 hours each in the authors' code, 13.8 env steps/s on an "
            "H100). Each row is one compiled program: all its runs (seeds, and β for Table 4) train together, so "
            "every run of a row took the row's train seconds, after one compile. Variants that differ only in "
            "per-run settings (β, shaping, truncation rule, shaping window, α's learning rate) share one program; "
            "their rows give that program's runs and seconds. From the JSON sidecar of each "
            "study CSV; compile seconds are wall time while up to 8 other programs compiled at once.", "",
            folded_table(header, table, keys=3), ""]
    return "\n".join(body)


def stage_rows(field, stages=FIELD_STAGES):
    """{stage target: (env steps, rows)}: the recorded chunk nearest to each target."""
    recorded = sorted({r["env_steps"] for r in field})
    out = {}
    for target in stages:
        steps = min(recorded, key=lambda s: abs(s - target))
        out[target] = (steps, [r for r in field if r["env_steps"] == steps])
    return out


def _field_curve(rows, key):
    """Positions, and the mean over runs of `key` at each."""
    positions = sorted({r["position"] for r in rows})
    return positions, [sum(r[key] for r in rows if r["position"] == p) / max(1, sum(1 for r in rows if r["position"] == p))
                       for p in positions]


def plot_field(path, field, curve_rows):
    plt = _pyplot()
    stages = stage_rows(field)
    fig = plt.figure(figsize=(12, 5.4), dpi=100)
    grid = fig.add_gridspec(2, len(stages), height_ratios=(1.1, 1))
    for i, (steps, rows) in enumerate(stages.values()):
        ax = fig.add_subplot(grid[0, i])
        x, lo = _field_curve(rows, "q10")
        _, hi = _field_curve(rows, "q90")
        _, mode = _field_curve(rows, "mode")
        ax.fill_between(x, lo, hi, alpha=0.3, label="10-90% of draws")
        ax.plot(x, mode, label="mode")
        ax.axvline(0.45, color="k", lw=0.8, ls="--")
        ax.set_ylim(-1.05, 1.05)
        ax.set_title(f"{int(steps):,} steps", fontsize=9)
        ax.set_xlabel("car position", fontsize=8)
        if i == 0:
            ax.set_ylabel("suggested reward")
            ax.legend(fontsize=7, loc="lower left")
    ax = fig.add_subplot(grid[1, :])
    _draw_curve(ax, curve_rows, marker="o")  # returns exist only where episodes ended: show single points
    for steps, _ in stages.values():
        ax.axvline(steps, color="grey", lw=0.6, ls=":")
    _save(plt, fig, path)


def section_figure4(results, data, doc_dir):
    study = data.get("figure4", {})
    lines, cards = header_lines(results, "figure4", study, COMMANDS["figure4"])
    field = load_field(results)
    body = ["## Figure 4: the suggested reward over the MountainCar position", "", *lines, "",
            "The reward agent's suggestion r_S(s, a) at 37 car positions from -1.2 to 0.6, velocity 0 and "
            "action input 0 (the paper sets the action input to 0), at five stages of training: the recorded "
            "chunk nearest to " + ", ".join(f"{s:,}" for s in FIELD_STAGES) + " env steps. Mode: the tanh of the "
            "actor's Gaussian mean; band: the 10% and 90% quantiles of 256 draws from its policy (what the "
            "policy agent's update samples). Both are averaged over seeds. The dashed line is the flag (0.45). "
            "Below: the learning curve (mean ± s.e. across seeds), the stages dotted.", ""]
    if not field or ("mountain_car", "relara") not in study:
        body += ["Not run: the command above produces it.", ""]
        return "\n".join(body)
    png = "figure4_mountain_car.png"
    plot_field(os.path.join(doc_dir, "plots", png), field, study[("mountain_car", "relara")])
    header = ["stage (env steps)", "mode, x < -0.6", "mode, -0.6 <= x < 0.45", "mode, x >= 0.45 (flag)",
              "10-90% band width (mean over x)"]
    table = []
    for steps, rows in stage_rows(field).values():
        def region(lo, hi, rows=rows):
            values = [r["mode"] for r in rows if lo <= r["position"] < hi]
            return f"{sum(values) / len(values):+.3f}" if values else "–"

        width = [r["q90"] - r["q10"] for r in rows]
        table.append([f"{int(steps):,}", region(-9, -0.6), region(-0.6, 0.45), region(0.45, 9),
                      f"{sum(width) / len(width):.3f}"])
    body += [f"![Figure 4](plots/{png})", "", bu.markdown_table(header, table), "",
             honesty(cards, results, "figure4"), ""]
    return "\n".join(body)


def time_to_goal(chunks, metric, threshold):
    """Seconds from the command's start (compile included) to the first chunk whose `metric`
    reaches `threshold`; NaN if none does. A run stopped before its compile time was written
    counts its training seconds alone (`recipe_cells` says so)."""
    for c in chunks:
        value = c.get(metric, float("nan"))
        if isinstance(value, float) and value >= threshold:
            compile_s = c["compile_s"] if isinstance(c["compile_s"], float) and math.isfinite(c["compile_s"]) else 0.0
            return compile_s + c["wall_time"]
    return float("nan")


def wall_clock_area(chunks, horizon):
    """The mean return over the first `horizon` train seconds: the area under the return curve
    against wall clock (trapezoids over the chunks, NaN chunks left out), divided by the
    seconds it covers."""
    points = [(c["wall_time"], c["episode_return_mean"]) for c in chunks
              if c["wall_time"] <= horizon and math.isfinite(c["episode_return_mean"])]
    if len(points) < 2:
        return points[0][1] if points else float("nan")
    area = sum((t1 - t0) * (v0 + v1) / 2 for (t0, v0), (t1, v1) in zip(points, points[1:], strict=False))
    return area / (points[-1][0] - points[0][0])


def recipe_cells(task, rows, horizon):
    """One recipe row's figures on one task: final metric and return, wall-clock area, time to the
    goal (median over seeds, and how many reached it), env steps/s per run, env steps."""
    metric, threshold = studies.RECIPE_GOALS[task]
    runs = by_run(rows)
    final_metric, reached, times, areas = [], 0, [], []
    for chunks in runs.values():
        tail = last_tenth(chunks)
        value = _mean([c.get(metric, float("nan")) for c in tail])
        final_metric.append(value)
        reached += int(value >= threshold)
        times.append(time_to_goal(chunks, metric, threshold))
        areas.append(wall_clock_area(chunks, horizon))
    _, final, steps = run_stats(rows)
    reached_times = _finite(times)
    compiled = all(isinstance(r["compile_s"], float) and math.isfinite(r["compile_s"]) for r in rows)
    return {
        "final": fmt(mean_se(final_metric)) if metric != "episode_return_mean" else fmt(final),
        "return": fmt(final), "goal": f"{reached} of {len(runs)}", "area": fmt(mean_se(areas)),
        "time": (f"{median(reached_times):.0f} s ({len(reached_times)} of {len(runs)})"
                 + ("" if compiled else ", training only: compile not recorded")) if reached_times else "not reached",
        "rate": bu.fmt_rate(median([r["steps_per_s"] for r in rows])), "steps": steps,
    }


def section_recipe(results, data, doc_dir):
    study = data.get("recipe", {})
    lines, cards = header_lines(results, "recipe", study, COMMANDS["recipe"])
    candidates = bu.markdown_table(["candidate", "overrides on the default preset"],
                                   [[f"`{name}`", " ".join(f"`{o}`" for o in overrides) or "none"]
                                    for name, overrides in studies.RECIPES.items()])
    out = ["## The parallel recipe", "", *lines, "", candidates, ""]
    if not study:
        return "\n".join(out)
    header = ["task", "candidate", "algo", "final goal metric", "goal met (last 10%)", "final return",
              "mean return over the first T s", "time to goal, from the start", "env steps/s per run", "env steps"]
    table, plots = [], []
    for task in studies.RECIPE_TASKS:
        present = [(name, algo) for name in studies.RECIPES for algo, _ in studies.RECIPE_ALGOS
                   if (task, studies.recipe_variant(name, algo)) in study]
        if not present:
            continue
        series = [(f"{name} {algo}", study[(task, studies.recipe_variant(name, algo))]) for name, algo in present]
        horizon = min(max(r["wall_time"] for r in rows) for _, rows in series)
        for (name, algo), (_, rows) in zip(present, series, strict=True):
            cells = recipe_cells(task, rows, horizon)
            stopped = load_meta(results, "recipe", task, studies.recipe_variant(name, algo)).get("stopped")
            steps = f"{cells['steps']:,}" + (f" of {stopped['of']:,} (stopped)" if stopped else "")
            table.append([f"`{task}`", f"`{name}`", algo, cells["final"], cells["goal"], cells["return"],
                          cells["area"], cells["time"], cells["rate"], steps])
        png = os.path.join("plots", f"recipe_{task}.png")
        plot_recipe(os.path.join(doc_dir, png), task, series)
        plots.append(f"![{task}: return against wall clock and env steps]({png})")
    metric_note = ("Goals (issue: the default command solves the task): " + "; ".join(
        f"`{t}` {m.replace('episode_return_mean', 'return').replace('_rate', '')} ≥ {v:g}"
        for t, (m, v) in studies.RECIPE_GOALS.items()) + ". Final figures: the last 10% of chunks, mean ± s.e. over "
        "seeds. T is the shortest training time among a task's rows. Time to goal: compile plus training seconds to the "
        "first chunk at the goal, the median over the seeds that reached it. A program stopped before its budget "
        "(`stopped`) counts the chunks it trained.")
    return "\n".join([*out, metric_note, "", bu.markdown_table(header, table), "", *plots, "",
                      honesty(cards, results, "recipe"), ""])


def plot_recipe(path, task, series):
    """Return against train wall clock (left) and env steps (right), one line per candidate."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4), dpi=100)
    for label, rows in series:
        _draw_curve(axes[0], rows, label, wall_clock=True)
        _draw_curve(axes[1], rows, label)
    axes[0].set_title(f"{task}: against wall clock")
    axes[1].set_title(f"{task}: against env steps")
    axes[1].legend(fontsize=7)
    _save(plt, fig, path)


SECTIONS = (("results-table1", section_table1), ("results-table1_1m", section_table1_1m),
            ("results-table2", section_table2),
            ("results-table3", section_table3), ("results-table4", section_table4),
            ("results-quirks", section_quirks), ("results-presets", section_presets),
            ("results-figure4", section_figure4), ("results-alpha", section_alpha), ("results-batch", section_batch),
            ("results-sweep_preset", section_sweep_preset), ("results-wallclock", section_wallclock),
            ("results-recipe", section_recipe))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", default=os.path.join(ROOT, "experiments", "results"))
    p.add_argument("--doc", default=os.path.join(ROOT, "docs", "results.md"))
    args = p.parse_args(argv)
    data = load(args.results)
    ALIASED.clear()
    ALIASED.update(resolve_aliases(data, args.results))
    doc_dir = os.path.dirname(os.path.abspath(args.doc))
    for name, make in SECTIONS:
        bu.write_section(args.doc, name, make(args.results, data, doc_dir), title="Paper-reproduction results")
    print(f"wrote {args.doc} ({sum(len(v) for v in data.values())} variant CSVs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
