"""The calibration report: merged rows keep the machine and the episodes they were measured with."""

import json

from experiments import calibrate_tasks


def _row(task, episodes, measured_on=None):
    row = {"label": f"{task} (default)", "task": task, "episodes": episodes, "mean_return": 1.0,
           "mean_length": 200.0, "any_reward": 0.25, "seconds": 1.0, "terminated": 0.0, "terminated_high": 0.0,
           "return_se": 0.1, "sweep": {}}
    if measured_on is not None:
        row["measured_on"] = measured_on
    return row


def test_merged_rows_are_reported_with_their_own_machine_and_episodes(tmp_path):
    rows, doc = tmp_path / "rows.json", tmp_path / "tasks.md"
    json.dump([_row("robot_reach", 400, "GPU SOME CARD, jax 9.9, 2000-01-01, seed 3")], open(rows, "w"))
    doc.write_text("kept above\n<!-- fetch-calibration:begin -->\nold\n<!-- fetch-calibration:end -->\nkept below\n")
    calibrate_tasks.main(["--tasks", "none", "--merge", str(rows), "--out", str(doc), "--section", "fetch-calibration"])
    text = doc.read_text()
    assert text.startswith("kept above\n") and text.endswith("kept below\n") and "old" not in text
    assert "rows measured on GPU SOME CARD, jax 9.9, 2000-01-01, seed 3." in text
    assert calibrate_tasks.this_machine() not in text  # the merging process is not where the row was measured
    assert "| `robot_reach (default)` | 400 |" in text
    assert "the authors' Fetch tasks" in text


def test_a_row_kept_without_its_machine_is_credited_to_the_merging_process(tmp_path):
    rows, doc = tmp_path / "rows.json", tmp_path / "tasks.md"
    json.dump([_row("walker_keep", 256)], open(rows, "w"))
    calibrate_tasks.main(["--tasks", "none", "--merge", str(rows), "--out", str(doc), "--section", "calibration"])
    assert f"rows measured on {calibrate_tasks.this_machine()}, seed 0." in doc.read_text()
