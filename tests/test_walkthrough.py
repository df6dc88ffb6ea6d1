"""docs/walkthrough.md's table of failure paths names, for each, a test that exists."""

from __future__ import annotations

import glob
import os
import re

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_every_test_the_failure_table_names_exists():
    with open(os.path.join(REPO, "docs", "walkthrough.md")) as f:
        page = f.read()
    table = page.split("## When something is wrong", 1)[1]
    rows = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| ---")][1:]
    assert len(rows) >= 15
    defined = set()
    for path in glob.glob(os.path.join(REPO, "tests", "test_*.py")):
        with open(path) as f:
            defined.update(re.findall(r"^def (test_\w+)\(", f.read(), flags=re.M))
    for row in rows:
        named = re.findall(r"\btest_\w+(?=`)", row.rsplit("|", 2)[1])
        assert named, f"a row names no test: {row}"
        assert set(named) <= defined, f"not a test: {set(named) - defined}"
