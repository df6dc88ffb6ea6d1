"""CPU smoke test of experiments/studies.py and experiments/report.py: a tiny Table 1 on mountain_car."""

import csv
import importlib.util
import os
import sys

_EXP = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments")


def _load(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(_EXP, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, module)
    spec.loader.exec_module(module)
    return module


def test_table1_smoke_then_report(tmp_path):
    studies, report = _load("studies"), _load("report")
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
    lines = text.splitlines()
    car = next(line for line in lines if line.startswith("| MountainCar (`mountain_car`)"))
    cells = [c.strip() for c in car.strip("|").split("|")]
    assert cells[1] == "400"
    for cell in (cells[2], cells[3], cells[5], cells[6]):  # ReLara and SAC, whole training and final
        float(cell.split()[0])
        assert "/100:" in cell
    assert cells[4] == "0.89 ± 0.01" and cells[7] == "-0.05 ± 0.02"
    assert cells[8].startswith("not yet run")  # TD3
    ant = next(line for line in lines if line.startswith("| AntFar (`ant_far`)"))
    assert ant.count("not yet run") >= 5 and "67.77 ± 4.30" in ant
    assert (doc.parent / "plots" / "table1_mountain_car.png").stat().st_size > 0
    assert text.count("not yet run") > 50  # tables 2-4, quirks, presets are all empty
