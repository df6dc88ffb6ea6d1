"""The report's tables: unmeasured cells are cut, and a study reuses only runs of its own recipe."""

import json

from experiments import report


def test_rows_without_a_figure_are_named_once_and_empty_cells_read_a_dash():
    header = ["Task", "variant", "return", "paper"]
    nr = report.NOT_RUN
    rows = [["`ant_far`", "a", "1.0", "9"], ["`ant_far`", "b", nr, "9"], ["`walker_keep`", "a", nr, "8"],
            ["`walker_keep`", "b", nr, "8"], ["`mountain_car`", "b", nr, "7"]]
    text = report.folded_table(header, rows, keys=2)
    assert nr not in text
    assert text.splitlines()[2] == "| `ant_far` | a | 1.0 | 9 |"  # the paper's column alone is not a figure of ours
    assert len([line for line in text.splitlines() if line.startswith("| `")]) == 1
    # a task none of whose rows ran is named alone; a variant missing on some tasks, with them
    assert text.endswith("Rows not run: b (ant_far); walker_keep, mountain_car.")
    partly = report.folded_table(["Task", "x", "y"], [["t", "1", nr]])
    assert "| t | 1 | – |" in partly and partly.endswith('"–": not run.')
    assert report.folded_table(header, [["`a`", nr, nr, "1"]], keys=2) == "Not run: the command above produces this table."


def _write(results, study, task, variant, config, steps=100):
    folder = results / study
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{task}__{variant}.json").write_text(json.dumps({"config": config}))
    return [{"env_steps": float(steps), "episode_return_mean": 1.0}]


def test_an_alias_is_filled_only_from_runs_of_the_studys_own_recipe(tmp_path):
    base = {"n_step": 1, "policy_agent": {"alpha_init": 1.0}}
    newer = {"n_step": 3, "policy_agent": {"alpha_init": 0.01}, "normalize_obs": True}
    data = {"table2": {("ant_far", "s"): _write(tmp_path, "table2", "ant_far", "s", {"policy_agent": {}})},
            "table1": {("ant_far", "relara"): _write(tmp_path, "table1", "ant_far", "relara", newer),
                       ("walker_keep", "relara"): _write(tmp_path, "table1", "walker_keep", "relara", newer)},
            "table1_1m": {("ant_far", "relara"): _write(tmp_path, "table1_1m", "ant_far", "relara", base)}}
    filled = report.resolve_aliases(data, str(tmp_path))
    # the study's own runs predate the recipe's fields: they match the older runs (BASE's values), not the newer
    assert filled == {("table2", "ant_far", "sa"): ("table1_1m", "relara")}
    assert data["table2"][("ant_far", "sa")] is data["table1_1m"][("ant_far", "relara")]
    assert ("walker_keep", "sa") not in data["table2"]  # the newer recipe's runs fill no cell of it
    # a study never run borrows nothing
    data = {"table1": {("ant_far", "relara"): _write(tmp_path, "table1", "ant_far", "relara", newer)}}
    assert report.resolve_aliases(data, str(tmp_path)) == {}
