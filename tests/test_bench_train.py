"""experiments/bench_train.py end to end at tiny sizes on CPU: the baselines, the compute-dtype and
XLA-option rows and the section it writes, without touching the rest of the page."""

import json

import pytest

from experiments import _bench_util as bu
from experiments import bench_train as bt


@pytest.mark.slow
def test_quick_bench_writes_dtype_rows_next_to_their_float32_baselines(tmp_path):
    doc = tmp_path / "performance.md"
    doc.write_text("# Performance\n\nhand-written text\n\n<!-- BEGIN physics -->\nkept\n<!-- END physics -->\n")
    out = tmp_path / "bench.json"
    assert bt.main(["--quick", "--env", "mountain_car", "--runs", "1,2", "--paper-runs", "", "--grid", "",
                    "--precisions", "", "--dtypes", "bfloat16", "--section", "train-dtype", "--repeats", "1",
                    "--compile-workers", "2", "--doc", str(doc), "--json", str(out)]) in (0, None)
    text = doc.read_text()
    assert "hand-written text" in text and "<!-- BEGIN physics -->\nkept\n<!-- END physics -->" in text
    assert "<!-- BEGIN train-dtype -->" in text and "<!-- END train-dtype -->" in text
    labels = {c["label"]: c for c in json.loads(out.read_text())["configs"]}
    for label in ["parallel, 1 run", "parallel, 2 runs", "parallel, 1 run, compute_dtype=bfloat16",
                  "parallel, 2 runs, compute_dtype=bfloat16"]:
        assert labels[label]["aggregate_steps_per_s"] > 0, label
        assert f"| {label} |" in text
    assert labels["parallel, 2 runs, compute_dtype=bfloat16"]["compute_dtype"] == "bfloat16"
    assert labels["parallel, 2 runs"]["compute_dtype"] == "float32" and labels["parallel, 2 runs"]["runs"] == 2
    assert "1 run with compute_dtype=bfloat16" in text and "2 runs with compute_dtype=bfloat16" in text


@pytest.mark.slow
def test_quick_bench_times_each_grid_point_at_every_grid_run_count(tmp_path):
    doc, out = tmp_path / "performance.md", tmp_path / "bench.json"
    assert bt.main(["--quick", "--env", "mountain_car", "--runs", "1", "--paper-runs", "", "--precisions", "",
                    "--grid", "8:3:32", "--grid-runs", "1,2", "--section", "train-grid", "--repeats", "1",
                    "--compile-workers", "2", "--doc", str(doc), "--json", str(out)]) in (0, None)
    labels = {c["label"]: c for c in json.loads(out.read_text())["configs"]}
    one, two = labels["grid 8:3:32"], labels["grid 8:3:32, 2 runs"]
    # The grid point's sizes win over --quick's tiny ones, at both run counts.
    for entry, runs in ((one, 1), (two, 2)):
        assert (entry["num_envs"], entry["grad_steps"], entry["batch"], entry["runs"]) == (8, 3, 32, runs)
        assert entry["aggregate_steps_per_s"] > 0
    # The default preset's rows keep --quick's sizes, so the grid's did not leak into them.
    assert labels["parallel, 1 run"]["num_envs"] == 4
    ratio = two["aggregate_steps_per_s"] / one["aggregate_steps_per_s"]
    text = doc.read_text()
    assert f"grid 8:3:32: 2 runs {ratio:.1f}× one run of the same point" in text
    assert "| grid 8:3:32, 2 runs |" in text


def test_compiler_options_parse_to_typed_values_and_misspelt_names_fail_before_compiling():
    assert bu.parse_compiler_options("xla_gpu_enable_triton_gemm=false  xla_gpu_autotune_level=2 "
                                     "xla_gpu_enable_command_buffer=FUSION,CUBLAS") == {
        "xla_gpu_enable_triton_gemm": False, "xla_gpu_autotune_level": 2,
        "xla_gpu_enable_command_buffer": "FUSION,CUBLAS"}
    for bad in ("xla_gpu_enable_triton_gemm", "=true", "   "):
        with pytest.raises(ValueError):
            bu.parse_compiler_options(bad)
    bu.check_compiler_options({"xla_gpu_enable_triton_gemm": False})  # a real name passes on any backend
    with pytest.raises(ValueError, match="No such compile option"):
        bu.check_compiler_options({"xla_gpu_enable_trition_gemm": False})
    # the script says it in one line, before any trainer compiles (the physics is timed first)
    for bad in ("xla_gpu_enable_trition_gemm=false", "xla_gpu_enable_triton_gemm"):
        with pytest.raises(SystemExit, match="^error: --xla-options: "):
            bt.main(["--quick", "--xla-options", bad, "--doc", "/nonexistent/performance.md"])


@pytest.mark.slow
def test_quick_bench_compiles_xla_option_rows_with_their_options(tmp_path):
    """The option set reaches the compile of its rows only: `xla_dump_to` writes the HLO of exactly
    the programs compiled with it (one run and two runs), and none of the baselines'."""
    doc, out, dump = tmp_path / "performance.md", tmp_path / "bench.json", tmp_path / "dump"
    assert bt.main(["--quick", "--env", "mountain_car", "--runs", "1,2", "--paper-runs", "", "--grid", "",
                    "--precisions", "", "--xla-options", f"xla_dump_to={dump}", "--section", "train-xla",
                    "--repeats", "1", "--compile-workers", "2", "--doc", str(doc), "--json", str(out)]) in (0, None)
    labels = {c["label"]: c for c in json.loads(out.read_text())["configs"]}
    option_rows = [label for label in labels if "XLA" in label]
    assert option_rows == [f"parallel, 1 run, XLA xla_dump_to={dump}", f"parallel, 2 runs, XLA xla_dump_to={dump}"]
    for label in option_rows:
        assert labels[label]["aggregate_steps_per_s"] > 0 and labels[label]["xla_options"] == {"xla_dump_to": str(dump)}
    assert labels["parallel, 2 runs"]["xla_options"] == {}
    # two training chunks compiled with the options (the rest of the dump is the check's tiny program)
    chunks = [p.name for p in dump.iterdir() if "jit_chunk" in p.name and p.name.endswith("after_optimizations.txt")]
    assert len(chunks) == 2, sorted(p.name for p in dump.iterdir())
    assert f"2 runs with XLA `xla_dump_to={dump}`" in doc.read_text()
