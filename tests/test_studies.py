"""CPU smoke test of experiments/studies.py and experiments/report.py: a tiny Table 1 on mountain_car."""

import csv
import dataclasses
import json

import pytest

from experiments import report, studies


@pytest.mark.slow  # a study smoke run: it trains programs of its own
def test_table1_smoke_then_report(tmp_path):
    out = tmp_path / "results"
    tiny = ["num_envs=4", "grad_steps=1", "chunk_steps=200", "policy_agent.batch_size=16",
            "reward_agent.batch_size=16", "policy_agent.burn_in=50", "reward_agent.burn_in=20",
            "policy_agent.buffer_size=1000", "reward_agent.buffer_size=1000",
            "env.overrides.episode_length=40"]  # short episodes, so that some end within 400 steps
    argv = ["table1", "--tasks", "mountain_car", "--seeds", "2", "--total-steps", "400", "--variants", "relara", "sac",
            "--extra", *tiny, "--out", str(out)]
    assert studies.main(argv) == 0
    for variant in ("relara", "sac"):
        path = out / "table1" / f"mountain_car__{variant}.csv"
        assert path.exists() and (out / "table1" / f"mountain_car__{variant}.json").exists()
        rows = list(csv.DictReader(path.open()))
        assert len(rows) == 2 * 2  # 2 chunks x 2 seeds
        assert {r["seed"] for r in rows} == {"0", "1"} and all(float(r["compile_s"]) > 0 for r in rows)
        assert all(r["episode_return_mean"] != "" for r in rows)
        assert 0 < float(rows[-1]["policy_agent/alpha"]) <= 1  # α is kept: it explains SAC-family results
        assert (rows[-1]["reward_agent/alpha"] != "") == (variant == "relara")
        meta = json.loads((out / "table1" / f"mountain_car__{variant}.json").read_text())
        assert meta["command"].startswith("python -m experiments.studies table1 --tasks mountain_car")
        assert meta["command"].endswith("--out '<dir>/results'") and str(tmp_path) not in meta["command"]
    # A second call skips the existing variants (a study continues where it stopped).
    mtime = (out / "table1" / "mountain_car__sac.csv").stat().st_mtime_ns
    assert studies.main(argv) == 0
    assert (out / "table1" / "mountain_car__sac.csv").stat().st_mtime_ns == mtime

    doc = tmp_path / "docs" / "results.md"
    doc.parent.mkdir()
    doc.write_text("# Results\n\nHand-written text.\n")
    assert report.main(["--results", str(out), "--doc", str(doc)]) == 0
    text = doc.read_text()
    assert "Hand-written text." in text and "<!-- BEGIN results-table1 -->" in text
    table1 = text[text.index("<!-- BEGIN results-table1 -->"):text.index("<!-- END results-table1 -->")]
    rows = {cells[1]: cells for cells in ([c.strip() for c in line.strip("|").split("|")] for line in table1.splitlines()
                                         if line.startswith("| `mountain_car` |")) if len(cells) == 11}
    relara, sac = rows["ReLara"], rows["SAC"]
    for cells in (relara, sac):  # runs, env steps, final return, mean return over training, goal metric
        assert cells[2:4] == ["2", "400"]
        float(cells[4].split()[0]), float(cells[5].split()[0])
        assert cells[6].startswith("success_rate") and "(goal 0.9)" in cells[6]
    # ReLara minus SAC at the env steps both trained, with its bootstrap interval
    diff = next(line for line in table1.splitlines() if line.startswith("| `mountain_car` | ReLara | 400 |"))
    assert diff.count("[") == 2
    assert (doc.parent / "plots" / "table1_mountain_car.png").stat().st_size > 0
    # tables 2-4, quirks and presets were not run: each is one line, no table of empty cells
    assert "not yet run" not in text and text.count("Not run: the command above produces this table.") >= 5
    wall = text[text.index("<!-- BEGIN results-wallclock -->"):text.index("<!-- END results-wallclock -->")]
    assert "| table1 | `mountain_car` | relara |" in wall and "| table1 | `mountain_car` | sac |" in wall

    # Several studies in one call: the R(s, a) and "always" columns reuse Table 1's ReLara runs
    # (same config), Figure 4 trains and records the suggestion field at every chunk.
    argv2 = ["table2", "table3", "figure4", "--tasks", "mountain_car", "--seeds", "2", "--total-steps", "400",
             "--variants", "sa", "always", "relara", "--extra", *tiny, "--out", str(out)]
    assert studies.main(argv2) == 0
    assert not (out / "table2" / "mountain_car__sa.csv").exists()
    assert json.loads((out / "table2" / "mountain_car__sa.json").read_text())["reused"] == "table1/relara"
    assert not (out / "table3" / "mountain_car__always.csv").exists()
    field = list(csv.DictReader((out / "figure4" / "mountain_car__relara.field.csv").open()))
    assert len(field) == 2 * 2 * len(studies.FIELD_POSITIONS)  # chunks x seeds x positions
    for r in field:
        assert -1.0 <= float(r["q10"]) <= float(r["q90"]) <= 1.0 and -1.0 <= float(r["mode"]) <= 1.0
    assert report.main(["--results", str(out), "--doc", str(doc)]) == 0
    text = doc.read_text()
    assert "`sa` reuses `table1/relara`" in text and "`always` reuses `table1/relara`" in text
    table2 = text[text.index("<!-- BEGIN results-table2 -->"):text.index("<!-- END results-table2 -->")]
    car2 = next(line for line in table2.splitlines() if line.startswith("| MountainCar (`mountain_car`)"))
    assert float(car2.strip("|").split("|")[2].split()[0]) == float(relara[5].split()[0])  # Table 1's ReLara figure
    assert "![Figure 4](plots/figure4_mountain_car.png)" in text
    assert (doc.parent / "plots" / "figure4_mountain_car.png").stat().st_size > 0


def test_alias_is_refused_when_the_configs_differ(tmp_path):
    from relara_jax.cli import compose

    args = studies.parse_args(["table2", "--tasks", "mountain_car", "--out", str(tmp_path)])
    (tmp_path / "table1").mkdir()
    (tmp_path / "table1" / "mountain_car__relara.csv").write_text("variant\n")
    same = compose(studies.overrides_for(args, "mountain_car", dict(studies.STUDIES["table2"])["sa"]))
    assert studies.alias_of(args, "table2", "mountain_car", "sa", same) == str(tmp_path / "table1" / "mountain_car__relara.csv")
    assert studies.alias_of(args, "table2", "mountain_car", "sa", compose(studies.overrides_for(args, "mountain_car", ["beta=0.3"]))) is None
    assert studies.alias_of(args, "table2", "mountain_car", "s", same) is None  # no alias declared


def test_every_alias_composes_to_the_config_it_reuses_and_the_batch_study_has_its_stated_sizes():
    from relara_jax.cli import compose

    args = studies.parse_args(["table1", "--tasks", "ant_far"])
    config = {(study, variant): compose(studies.overrides_for(args, "ant_far", extra))
              for study, variants in studies.STUDIES.items() for variant, extra in variants}
    for alias, target in studies.ALIASES.items():
        assert config[alias] == config[target], (alias, target)
    # the batch study: each candidate composes to the sizes its name and the report's label state
    default = config[("batch", "default")]
    assert (default.num_envs, default.grad_steps, default.policy_agent.batch_size) == (2048, 12, 4096)
    assert {v for v, _ in studies.STUDIES["batch"]} == {"default"} | {
        f"e{e}_g{g}_b{b}" for e, g, b in studies.BATCH_CANDIDATES}
    for envs, grad_steps, batch in studies.BATCH_CANDIDATES:
        c = config[("batch", f"e{envs}_g{grad_steps}_b{batch}")]
        assert (c.num_envs, c.grad_steps, c.policy_agent.batch_size, c.reward_agent.batch_size) == (
            envs, grad_steps, batch, batch)
        assert c != config[("table1", "relara")]
        same_sizes = dataclasses.replace(
            c, num_envs=2048, grad_steps=12, policy_agent=dataclasses.replace(c.policy_agent, batch_size=4096),
            reward_agent=dataclasses.replace(c.reward_agent, batch_size=4096))
        assert same_sizes == default  # nothing else differs
    # preset=sweep has the sizes of the candidate e2048_g16_b128 (TD3's batch follows the SAC agents'),
    # without the parallel preset's recipe
    sweep = compose(studies.overrides_for(args, "ant_far", ["beta=0.2", "preset=sweep"]))
    assert sweep.preset == "sweep" and sweep.td3.batch_size == 128
    candidate = config[("batch", "e2048_g16_b128")]
    assert (sweep.num_envs, sweep.grad_steps, sweep.policy_agent.batch_size) == (
        candidate.num_envs, candidate.grad_steps, candidate.policy_agent.batch_size)
    assert (sweep.n_step, sweep.normalize_obs, sweep.policy_agent.alpha_init) == (1, False, 1.0)


def test_field_probe_reads_the_reward_actor_at_velocity_and_action_zero():
    import jax
    import jax.numpy as jnp
    import numpy as np

    from relara_jax import runner
    from relara_jax.algos import make_train
    from relara_jax.cli import compose
    from relara_jax.loop import select_run

    config = compose(["env=mountain_car", "seed=[0,1]", "num_envs=4", "chunk_steps=4", "policy_agent.buffer_size=64",
                      "reward_agent.buffer_size=64", "policy_agent.batch_size=8", "reward_agent.batch_size=8",
                      "reward_agent.width=16", "reward_agent.blocks=1", "policy_agent.hidden=[16,16]"])
    import dataclasses

    from relara_jax.normalization import RunningStats, normalize

    assert config.normalize_obs  # the default preset normalises: the probe must see what the actor sees
    trainer = make_train(config)
    state = runner.init_state(trainer, None)
    stats = RunningStats(jnp.array([[-0.5, 0.01]] * 2), jnp.array([[0.09, 1e-4]] * 2), jnp.full((2,), 100.0))
    state = dataclasses.replace(state, runs=dataclasses.replace(state.runs, obs_norm=stats))
    field = {k: np.asarray(v) for k, v in studies.make_field_probe(trainer)(state).items()}
    positions = jnp.asarray(studies.FIELD_POSITIONS, jnp.float32)
    obs = jnp.stack([positions, jnp.zeros_like(positions)], axis=-1)  # (x, v = 0)
    for run in range(2):
        seen = normalize(RunningStats(stats.mean[run], stats.var[run], stats.count[run]), obs)
        inputs = jnp.concatenate([seen, jnp.zeros_like(positions)[:, None]], axis=-1)  # the action input 0, raw
        params = select_run(state.runs.reward_agent.actor_params, run)
        mean, log_std = trainer.reward_networks.inner.actor.apply(params, inputs)
        np.testing.assert_allclose(field["mode"][run], np.tanh(np.asarray(mean[:, 0])), atol=1e-5)
        # The sampled quantiles follow the tanh-Gaussian's: tanh(mean + std * z_q), z_0.1 = -1.2816.
        for key, z in (("q10", -1.2816), ("q90", 1.2816)):
            expected = np.tanh(np.asarray(mean[:, 0] + jnp.exp(log_std[:, 0]) * z))
            np.testing.assert_allclose(field[key][run], expected, atol=0.12)
    assert not np.allclose(field["mode"][0], field["mode"][1])  # two seeds, two reward agents
    assert jax.tree.leaves(state.runs.reward_agent.actor_params)[0].shape[0] == 2


@pytest.mark.slow  # a study smoke run: it trains programs of its own
def test_variants_of_several_studies_train_as_one_program(tmp_path):
    """Table 3's halves, Table 4's βs and the batch-mean quirk differ only in per-run settings:
    one program of seeds x 8 variants; each CSV gets its own runs, numbered as if alone."""
    out = tmp_path / "results"
    tiny = ["num_envs=4", "grad_steps=1", "chunk_steps=200", "policy_agent.batch_size=16",
            "reward_agent.batch_size=16", "policy_agent.burn_in=50", "reward_agent.burn_in=20",
            "policy_agent.buffer_size=1000", "reward_agent.buffer_size=1000", "env.overrides.episode_length=40"]
    argv = ["table3", "table4", "quirks", "--tasks", "mountain_car", "--seeds", "2", "--total-steps", "400",
            "--variants", "first_half", "second_half", "beta_sweep", "batch_mean", "--extra", *tiny, "--out", str(out)]
    args = studies.parse_args(argv)
    from relara_jax.cli import compose

    items = [studies.Item(s, "mountain_car", v, o, compose(studies.overrides_for(args, "mountain_car", o)))
             for s, v in (("table3", "first_half"), ("table3", "second_half"), ("table4", "beta_sweep"),
                          ("quirks", "batch_mean")) for o in [dict(studies.STUDIES[s])[v]]]
    programs = studies.plan_programs(items, max_runs=64)
    assert len(programs) == 1 and programs[0][0].num_runs == 2 * 8
    assert len(studies.plan_programs(items, max_runs=10)) == 3  # whole items per program, at most 10 runs each

    assert studies.main(argv) == 0
    expected = {("table3", "first_half"): 1, ("table3", "second_half"): 1, ("table4", "beta_sweep"): 5,
                ("quirks", "batch_mean"): 1}
    for (study, variant), count in expected.items():
        rows = list(csv.DictReader((out / study / f"mountain_car__{variant}.csv").open()))
        assert len(rows) == 2 * 2 * count  # chunks x seeds x its variants
        assert sorted({int(r["run"]) for r in rows}) == list(range(2 * count))
        for r in rows:
            run = int(r["run"])
            assert int(r["seed"]) == run // count and r["variant"] == variant
            assert float(r["beta"]) == (studies.BETAS[run % count] if count > 1 else 0.2)
            assert float(r["aggregate_steps_per_s"]) > 15 * float(r["steps_per_s"])  # the program's 16 runs
        meta = json.loads((out / study / f"mountain_car__{variant}.json").read_text())
        assert meta["num_runs"] == 2 * count and meta["program"]["num_runs"] == 16
        assert len(meta["program"]["items"]) == 4 and meta["config"]["variants"] == []
    # the report's wall-clock table gives the shared program's runs, and Table 4 its five βs
    doc = tmp_path / "results.md"
    doc.write_text("# Results\n")
    assert report.main(["--results", str(out), "--doc", str(doc)]) == 0
    text = doc.read_text()
    wall = text[text.index("<!-- BEGIN results-wallclock -->"):text.index("<!-- END results-wallclock -->")]
    assert "| table4 | `mountain_car` | beta_sweep (one program of 16 runs with 3 other variants) |" in wall
    table4 = text[text.index("<!-- BEGIN results-table4 -->"):text.index("<!-- END results-table4 -->")]
    car = next(line for line in table4.splitlines() if line.startswith("| MountainCar (`mountain_car`)"))
    assert "–" not in [c.strip() for c in car.strip("|").split("|")]  # every cell measured


def test_report_compares_the_presets_at_equal_wall_clock(tmp_path):
    """Synthetic presets CSVs (no training): the equal-wall-clock table of the presets section."""
    out = tmp_path / "results"
    nan = float("nan")

    def write(study, variant, chunks):  # chunks: (env_steps, wall_time, (return of run 0, return of run 1))
        (out / study).mkdir(parents=True, exist_ok=True)
        with (out / study / f"mountain_car__{variant}.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["variant", "task", "run", "seed", "beta", "chunk", "env_steps", "wall_time", "steps_per_s",
                        "episode_return_mean", "compile_s", "card", "date"])
            for chunk, (steps, wall, returns) in enumerate(chunks):
                for run, ret in enumerate(returns):
                    w.writerow([variant, "mountain_car", run, run, 0.2, chunk, steps, wall, 100.0,
                                "" if ret != ret else ret, 5.0, "test card", "2026-01-01 00:00 UTC"])

    # the paper preset: T = 40 s; the parallel preset: T2 = 20 s, exactly the paper preset's second chunk
    write("presets", "paper", [(2048, 10.0, (nan, 2.0)), (4096, 20.0, (1.0, nan)), (6144, 30.0, (3.0, 4.0)),
                               (8192, 40.0, (5.0, 6.0))])
    write("presets", "parallel", [(4096, 12.0, (0.5, 2.0)), (8192, 20.0, (1.5, 4.0))])
    write("table1_1m", "relara", [(102400 * k, 15.0 * k, (float(k), k + 2.0)) for k in range(1, 5)])
    doc = tmp_path / "results.md"
    assert report.main(["--results", str(out), "--doc", str(doc)]) == 0
    text = doc.read_text()
    section = text[text.index("<!-- BEGIN results-presets -->"):text.index("<!-- END results-presets -->")]
    clock = section[section.index("### At equal wall clock"):]
    cells = {}
    for line in clock.splitlines():
        if line.startswith("| `mountain_car`"):
            _, budget, variant, card, steps, ret = [c.strip() for c in line.strip("|").split("|")]
            assert card == "test card"
            cells[(budget.split()[0], variant)] = (steps, ret.split(" (/100")[0])
    paper, parallel, long = "preset=paper", "preset=parallel", "preset=parallel, Table 1's 1M-step runs"
    assert cells == {
        # at T = 40 s: the paper preset's whole run (run means 3 and 4); the parallel preset had
        # finished at 20 s (run means 1 and 3); Table 1's runs had ended 2 chunks (run means 1.5 and 3.5)
        ("T", paper): ("8,192 (finished at 40.0 s)", "3.50 ± 0.50"),
        ("T", parallel): ("8,192 (finished at 20.0 s)", "2.00 ± 1.00"),
        ("T", long): ("204,800", "2.50 ± 1.00"),
        # at T2 = 20 s: the paper preset's first two chunks, one finite return each (1 and 2)
        ("T2", paper): ("4,096", "1.50 ± 0.50"),
        ("T2", parallel): ("8,192 (finished at 20.0 s)", "2.00 ± 1.00"),
        ("T2", long): ("102,400", "2.00 ± 1.00"),
    }
    assert "T = the paper preset's train wall time, 40.0 s" in clock
    assert "T2 = the parallel preset's train wall time, 20.0 s" in clock
    # the equal-env-steps table is still there, above it
    assert "| `mountain_car` | preset=paper | 8192 | 3.50 ± 0.50" in section
    # and the curves of both presets and of Table 1's runs, against env steps and wall clock
    assert "![mountain_car presets](plots/presets_mountain_car.png)" in section
    png = tmp_path / "plots" / "presets_mountain_car.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000

    paper_rows = report.load(str(out))["presets"][("mountain_car", "paper")]
    assert report.at_wall_clock("mountain_car", paper_rows, 9.9) == ("no chunk finished by 9.9 s", "–")

    # a task without presets data has no rows; no presets data at all: one line for the table
    assert "`ant_far`" not in clock
    for path in (out / "presets").iterdir():
        path.unlink()
    assert report.main(["--results", str(out), "--doc", str(doc)]) == 0
    text = doc.read_text()
    section = text[text.index("<!-- BEGIN results-presets -->"):text.index("<!-- END results-presets -->")]
    assert "### At equal wall clock" in section and "Not run: the command above produces this table." in section
    assert "presets_mountain_car.png" not in section


@pytest.mark.slow  # a study smoke run: it trains programs of its own
def test_a_program_whose_estimated_training_does_not_fit_the_time_limit_is_not_started(tmp_path, capsys):
    """--time-limit-min: the estimate scales the slowest earlier run of the same task and sizes
    (a merged program's sidecar counts the program's runs) by runs x env steps."""
    from relara_jax.cli import compose

    out = tmp_path / "results"
    tiny = ["num_envs=4", "grad_steps=1", "chunk_steps=200", "policy_agent.batch_size=16", "reward_agent.batch_size=16",
            "policy_agent.buffer_size=1000", "reward_agent.buffer_size=1000"]
    config = compose(["env=mountain_car", "seed=[0,1]", "total_steps=400", *tiny])
    (out / "old").mkdir(parents=True)

    def sidecar(name, config, runs, train_s, program_runs=None):
        meta = {"config": config.to_dict(), "num_runs": runs, "trained_steps": config.trained_steps, "train_s": train_s}
        if program_runs:
            meta["program"] = {"num_runs": program_runs}
        (out / "old" / f"mountain_car__{name}.json").write_text(json.dumps(meta))

    sidecar("a", config, 2, 8.0)  # 8 s / (2 runs x 400 steps) = 0.01 s per run-step
    sidecar("b", config, 2, 36.0, program_runs=6)  # 36 s / (6 x 400) = 0.015: the slowest, so it counts
    sidecar("sac", compose(["env=mountain_car", "reward_agent=off", *tiny]), 1, 1000.0)  # another speed key
    speeds = studies.measured_speeds(str(out))
    three = compose(["env=mountain_car", "seed=[0,1,2]", "total_steps=400", *tiny])
    assert studies.estimated_train_s(speeds, three) == pytest.approx(0.015 * 3 * 400)
    assert studies.estimated_train_s(speeds, compose(["env=ant_far", *tiny])) is None  # nothing like it measured

    # 18 s estimated for the table2 'sa' program of 3 seeds; 0.05 min (3 s) allowed: it must not start.
    argv = ["table2", "--tasks", "mountain_car", "--seeds", "3", "--total-steps", "400", "--variants", "sa",
            "--extra", *tiny, "--out", str(out), "--time-limit-min", "0.05", "--compile-workers", "0"]
    assert studies.main(argv) == 0
    assert "not started: its training is estimated at 18 s" in capsys.readouterr().out
    assert not (out / "table2" / "mountain_car__sa.csv").exists()
    # With room for the estimate it trains.
    argv[argv.index("--time-limit-min") + 1] = "10"
    assert studies.main(argv) == 0
    assert (out / "table2" / "mountain_car__sa.csv").exists()


def test_sweep_preset_study_composes_both_presets_and_its_report_compares_them_at_equal_steps_and_time(tmp_path):
    """The sweep_preset study: 32 seeds by default, preset=sweep trained STEP_FACTORS x the env
    steps; its report section from synthetic CSVs (no training), every cell computed by hand."""
    from relara_jax.cli import compose

    args = studies.parse_args(["sweep_preset", "--tasks", "ant_far"])
    variants = dict(studies.STUDIES["sweep_preset"])
    default = compose(studies.overrides_for(args, "ant_far", variants["parallel"], "sweep_preset", "parallel"))
    sweep = compose(studies.overrides_for(args, "ant_far", variants["sweep"], "sweep_preset", "sweep"))
    assert default.seeds == tuple(range(32)) and sweep.seeds == tuple(range(32))
    assert (default.preset, default.num_envs, default.grad_steps, default.policy_agent.batch_size) == ("parallel", 2048, 12, 4096)
    assert (sweep.preset, sweep.num_envs, sweep.grad_steps, sweep.policy_agent.batch_size) == ("sweep", 2048, 16, 128)
    # without --total-steps: the task's budget under --preset, and 2.4 x that for preset=sweep
    assert (default.total_steps, sweep.total_steps) == (3_072_000, int(3_072_000 * 2.4))
    # --seeds still wins, and the other studies keep 5 seeds and --total-steps
    assert compose(studies.overrides_for(studies.parse_args(["sweep_preset", "--seeds", "3"]), "ant_far",
                                         variants["sweep"], "sweep_preset", "sweep")).seeds == (0, 1, 2)
    table1 = compose(studies.overrides_for(args, "ant_far", ["beta=0.2"], "table1", "relara"))
    # without --total-steps a variant trains the task's own budget, the train command's default
    assert table1.seeds == tuple(range(5)) and table1.total_steps == compose(["env=ant_far"]).total_steps == 3_072_000
    given = studies.parse_args(["table1", "--total-steps", "2e6"])
    assert compose(studies.overrides_for(given, "ant_far", ["beta=0.2"], "table1", "relara")).total_steps == 2_000_000

    out = tmp_path / "results"
    (out / "sweep_preset").mkdir(parents=True)

    def write(variant, chunks, task="ant_far"):  # chunks: (env_steps, wall_time, (return of run 0, of run 1))
        with (out / "sweep_preset" / f"{task}__{variant}.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["variant", "task", "run", "seed", "beta", "chunk", "env_steps", "wall_time", "steps_per_s",
                        "aggregate_steps_per_s", "episode_return_mean", "compile_s", "card", "date"])
            for chunk, (steps, wall, returns) in enumerate(chunks):
                for run, ret in enumerate(returns):
                    w.writerow([variant, task, run, run, 0.2, chunk, steps, wall, 1000.0 * (chunk + 1),
                                2000.0 * (chunk + 1), "" if ret != ret else ret, 30.0, "test card",
                                "2026-01-01 00:00 UTC"])

    # the default: 2 chunks, T = 20 s; the sweep: 4 chunks of the same env steps, 8 s each
    write("parallel", [(100, 10.0, (1.0, 3.0)), (200, 20.0, (2.0, 4.0))])
    write("sweep", [(100, 8.0, (0.0, 2.0)), (200, 16.0, (2.0, 2.0)), (300, 24.0, (4.0, 6.0)), (400, 32.0, (5.0, 9.0))])
    # the sweep's label states the sizes of its sidecar's config
    (out / "sweep_preset" / "ant_far__sweep.json").write_text(json.dumps(
        {"config": {"num_envs": 64, "grad_steps": 3, "policy_agent": {"batch_size": 32}}}))
    # a task on which no episode ended: its rows say so, and it has no curve (a log axis over no points)
    nan = float("nan")
    write("parallel", [(100, 10.0, (nan, nan))], task="humanoid_keep")
    write("sweep", [(100, 4.0, (nan, nan)), (200, 8.0, (nan, nan))], task="humanoid_keep")
    doc = tmp_path / "results.md"
    assert report.main(["--results", str(out), "--doc", str(doc)]) == 0
    text = doc.read_text()
    section = text[text.index("<!-- BEGIN results-sweep_preset -->"):text.index("<!-- END results-sweep_preset -->")]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in section.splitlines()
            if line.startswith("| `ant_far`")]
    trained = [r for r in rows if len(r) == 9]
    budgets = {(r[1].split(":")[0], r[2].split(":")[0].split(" ")[0]): r[3:] for r in rows if len(r) == 7}
    # what each trained: runs, env steps, train wall time, median steps/s (chunk 2 of 2; 3 of 4), compile
    assert [r[3:] for r in trained] == [["2", "200", "20.0", "2k", "4k", "30.0"],
                                        ["2", "400", "32.0", "3k", "6k", "30.0"]]
    # equal env steps (200): default runs (1.5, 3.5) whole, (2, 4) final; sweep runs (1, 2) whole, (2, 2) final
    assert budgets[("equal env steps", "default")] == ["200", "2.50 ± 1.00", "3.00 ± 1.00", "–"]
    assert budgets[("equal env steps", "`preset=sweep`")] == ["200", "1.50 ± 0.50", "2.00 ± 0.00", "-1.00 (-1.0 s.e.)"]
    # equal wall clock (T = 20 s): the sweep's chunks that ended by 20 s are the same two
    assert budgets[("equal wall clock", "`preset=sweep`")] == ["200", "1.50 ± 0.50", "2.00 ± 0.00", "-1.00 (-1.0 s.e.)"]
    assert "equal wall clock: the default's T = 20.0 s" in section
    assert "| `ant_far` | `preset=sweep`: 64 envs, 3 gradient steps at batch 32 | test card |" in section
    assert "| `ant_far` | default (`preset=parallel`) | test card |" in section  # no sidecar: no sizes
    assert "| `humanoid_keep` | equal env steps: 100 | `preset=sweep` | 100 | n/a (no episode ended) |" in section
    assert "(`humanoid_keep`: no curve: no episode ended in any chunk)" in section
    assert not (tmp_path / "plots" / "sweep_preset_humanoid_keep.png").exists()
    assert "![ant_far: default vs preset=sweep](plots/sweep_preset_ant_far.png)" in section
    png = tmp_path / "plots" / "sweep_preset_ant_far.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # a longer wall clock budget reaches more of the sweep: T = 25 s takes its first 3 chunks
    (out / "sweep_preset" / "ant_far__parallel.csv").unlink()
    write("parallel", [(100, 12.5, (1.0, 3.0)), (200, 25.0, (2.0, 4.0))])
    assert report.main(["--results", str(out), "--doc", str(doc)]) == 0
    text = doc.read_text()
    line = next(x for x in text.splitlines() if x.startswith("| `ant_far` | equal wall clock") and "preset=sweep" in x)
    # runs (0, 2, 4) and (2, 2, 6): whole 2 and 3.33; final 10% = the last chunk: 4 and 6
    assert "| 300 | 2.67 ± 0.67 | 5.00 ± 1.00 | +2.00 (+1.4 s.e.) |" in line


def test_aggregate_rate_reads_the_program_column_or_falls_back_to_rate_times_runs():
    """The aggregate cell of both comparison tables: the program's median aggregate where the CSV has
    it (a merged program's, larger than this variant's runs alone), else per-run rate x runs."""
    with_column = [{"run": r, "steps_per_s": 100.0 + r, "aggregate_steps_per_s": a}
                   for r, a in ((0, 900.0), (1, 1000.0), (2, 1100.0))]
    assert report.aggregate_rate(with_column) == 1000.0
    without = [{"run": r, "env_steps": e, "steps_per_s": s}
               for r, e, s in ((0, 1, 100.0), (1, 1, 110.0), (0, 2, 120.0), (1, 2, 130.0))]
    assert report.aggregate_rate(without) == 120.0 * 2  # upper median of the rates x 2 runs
    blank = [dict(row, aggregate_steps_per_s=float("nan")) for row in without]
    assert report.aggregate_rate(blank) == 240.0


def test_log_axis_ticks_are_short_numbers_at_1_2_5_and_minor_ticks_are_unlabelled():
    """The presets plots' log axes: an axis about a decade wide (the wall clock of a 70 s run) gets
    labelled 1-2-5 ticks and no minor labels, which matplotlib's default draws on top of each
    other; an axis wider than 2.5 decades gets labels at the decades only."""
    assert [report.bu.fmt_rate(x) for x in (0.5, 20, 1000, 2e5, 1.5e6)] == ["0.5", "20", "1k", "200k", "1.5M"]
    plt = report._pyplot()
    fig, (narrow, wide) = plt.subplots(1, 2)
    narrow.plot([3.0, 70.0], [0, 1])
    wide.plot([2e3, 1e6], [0, 1])
    for ax in (narrow, wide):
        report._log_x(ax)
    fig.canvas.draw()

    def labels(ax, which):
        ticks = ax.xaxis.get_minorticklabels() if which == "minor" else ax.xaxis.get_majorticklabels()
        low, high = ax.get_xlim()
        return [t.get_text() for t in ticks if t.get_text() and low <= t.get_position()[0] <= high]

    assert labels(narrow, "major") == ["5", "10", "20", "50"]
    assert labels(wide, "major") == ["10k", "100k", "1M"]
    assert labels(narrow, "minor") == labels(wide, "minor") == []
    plt.close(fig)


def test_recipe_study_composes_every_candidate_on_the_tuning_tasks(capsys):
    assert studies.main(["recipe", "--dry-run", "--seeds", "5"]) == 0
    printed = capsys.readouterr().out
    for task in studies.RECIPE_TASKS:
        for recipe in studies.RECIPES:
            for algo, _ in studies.RECIPE_ALGOS:
                assert f"recipe {task} {studies.recipe_variant(recipe, algo)}: env={task}" in printed
    assert "ant_stand" not in printed  # the held-out tasks are not tuned on
    modern = [line for line in printed.splitlines() if line.startswith("recipe ant_far modern_rr48__sac:")][0]
    assert "reward_agent=off" in modern and "num_envs=1024" in modern and "policy_agent.alpha_init=0.01" in modern
    # `base` undoes the preset's recipe: the parallel preset before the study
    base = [line for line in printed.splitlines() if line.startswith("recipe ant_far base__relara:")][0]
    assert "n_step=1" in base and "normalize_obs=false" in base and "policy_agent.batch_size=1024" in base


def test_recipe_report_times_each_run_to_its_goal_from_the_start(tmp_path):
    """Synthetic recipe CSVs: time to the goal counts the compile; the area is over the shortest run."""
    out = tmp_path / "results" / "recipe"
    out.mkdir(parents=True)
    columns = ["variant", "task", "run", "seed", "beta", "chunk", "env_steps", "wall_time", "steps_per_s",
               "episode_return_mean", "success_rate", "compile_s", "card", "date"]

    def write(variant, success, returns, walls, compile_s):
        with (out / f"mountain_car__{variant}.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(columns)
            for chunk, wall in enumerate(walls):
                for run in range(2):
                    w.writerow([variant, "mountain_car", run, run, 0.2, chunk, 1000 * (chunk + 1), wall, 500.0,
                                returns[run][chunk], success[run][chunk], compile_s, "test card", "2026-01-01 00:00 UTC"])

    # run 0 reaches 0.9 at its second chunk (wall 20 s), run 1 never
    write("base__relara", [[0.1, 0.95, 1.0], [0.0, 0.2, 0.5]], [[0.0, 10.0, 20.0], [0.0, 0.0, 4.0]], [10.0, 20.0, 30.0], 40.0)
    write("modern__sac", [[0.9, 1.0], [0.95, 1.0]], [[0.0, 30.0], [10.0, 30.0]], [5.0, 10.0], 30.0)
    doc = tmp_path / "results.md"
    assert report.main(["--results", str(tmp_path / "results"), "--doc", str(doc)]) == 0
    text = doc.read_text()
    section = text[text.index("<!-- BEGIN results-recipe -->"):text.index("<!-- END results-recipe -->")]
    assert "## The parallel recipe" in section and "`modern_rr48`" in section
    rows = {}
    for line in section.splitlines():
        if line.startswith("| `mountain_car`"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[(cells[1], cells[2])] = cells
    base, modern = rows[("`base`", "relara")], rows[("`modern`", "sac")]
    assert base[4] == "1 of 2" and modern[4] == "2 of 2"  # final success (last chunk) at least 0.9
    assert base[7] == "60 s (1 of 2)"  # compile 40 s + 20 s of training
    assert modern[7] == "35 s (2 of 2)"  # the upper median of 35 and 35
    # the mean return over the first T = 10 s: base has one chunk by then (run 0: 0, run 1: 0); modern
    # (5 s, 0) to (10 s, 30) gives 15, and (10, 30) gives 20
    assert base[6].startswith("0.00") and modern[6] == "17.50 ± 2.50"
    assert (tmp_path / "plots" / "recipe_mountain_car.png").stat().st_size > 0


@pytest.mark.slow  # a study smoke run: it trains programs of its own
def test_a_program_told_to_stop_keeps_the_chunks_it_trained_and_says_where_it_stopped(tmp_path):
    """The first signal or --time-limit-min stops a program at the end of its chunk: its CSV is
    final (compile time filled in) with the chunks trained, and the sidecar records the stop."""
    import argparse

    from relara_jax.cli import compose

    tiny = ["env=mountain_car", "seed=[0,1]", "total_steps=600", "num_envs=4", "grad_steps=1", "chunk_steps=200",
            "policy_agent.batch_size=16", "reward_agent.batch_size=16", "policy_agent.burn_in=50",
            "reward_agent.burn_in=20", "policy_agent.buffer_size=1000", "reward_agent.buffer_size=1000"]
    config = compose(tiny)
    args = argparse.Namespace(out=str(tmp_path), command="python -m experiments.studies table1")
    item = studies.Item("table1", "mountain_car", "relara", tiny, config)
    partial = tmp_path / "table1" / "mountain_car__relara.csv.partial"

    def after_first_chunk() -> bool:  # rows are written (and flushed) before the runner asks
        return partial.exists() and len(partial.read_text().splitlines()) > 1

    studies.run_program(args, config, [item], card="cpu", should_stop=after_first_chunk)
    rows = list(csv.DictReader((tmp_path / "table1" / "mountain_car__relara.csv").open()))
    assert [(r["chunk"], r["seed"]) for r in rows] == [("0", "0"), ("0", "1")]
    assert all(float(r["compile_s"]) > 0 for r in rows) and not partial.exists()
    meta = json.loads((tmp_path / "table1" / "mountain_car__relara.json").read_text())
    assert meta["stopped"] == {"env_steps": 200, "of": 600} and meta["trained_steps"] == 200
