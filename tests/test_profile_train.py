"""experiments/profile_train.py: kernel kinds, the summary arithmetic, and a tiny traced chunk on CPU."""

from _experiments import load


def test_kinds_and_summary():
    pt = load("profile_train")
    assert pt.kind_of("sm90_xmma_gemm_f32f32_tf32f32") == "matmul"
    assert pt.kind_of("loop_add_fusion_3") == "fusion"
    assert pt.kind_of("input_reduce_fusion") == "reduction"  # reduction wins over fusion
    assert pt.kind_of("scatter_update") == "gather/scatter" and pt.kind_of("MemcpyD2D") == "copy"
    assert pt.kind_of("rng_bit_generator") == "other"
    events = [("gemm_a", 2_000_000), ("gemm_a", 2_000_000), ("loop_fusion", 1_000_000), ("memcpy", 500_000)]
    out = pt.summarise(events, wall_s=0.01, iterations=2, top=2)
    assert out["wall_ms_per_iteration"] == 5.0 and out["busy_ms_per_iteration"] == 2.75
    assert out["kernels_per_iteration"] == 2.0
    assert out["by_kind_ms_per_iteration"] == {"matmul": 2.0, "fusion": 0.5, "copy": 0.25}
    assert [t["name"] for t in out["top"]] == ["gemm_a", "loop_fusion"] and out["top"][0]["calls_per_iteration"] == 1.0


def test_tiny_traced_chunk_writes_its_section(tmp_path):
    pt = load("profile_train")
    doc = tmp_path / "performance.md"
    doc.write_text("# Performance\n")
    tiny = ["num_envs=8", "grad_steps=2", "policy_agent.batch_size=16", "reward_agent.batch_size=16",
            "policy_agent.burn_in=8", "reward_agent.burn_in=8", "policy_agent.buffer_size=800",
            "reward_agent.buffer_size=800"]
    assert pt.main(["--env", "mountain_car", "--runs", "2", "--iterations", "3", "--traces", str(tmp_path / "t"),
                    "--doc", str(doc), "--extra", *tiny]) == 0
    assert list((tmp_path / "t" / "runs2").rglob("*.xplane.pb"))
    text = doc.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| 2 |"))
    untraced, wall, busy, kernels = (float(c) for c in row.strip("|").split("|")[1:5])
    assert untraced > 0 and wall > 0 and busy > 0 and kernels > 0
    assert "Top kernels, 2 run(s)" in text
