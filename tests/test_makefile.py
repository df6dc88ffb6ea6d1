"""`make train` adds `env=ant_far` only when ARGS names neither a task nor a run to resume."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def train_command(args: str | None) -> str:
    """The command `make train` would run (make -n prints it without running anything)."""
    cmd = ["make", "-n", "-s", "train"] + ([f"ARGS={args}"] if args is not None else [])
    # The venv stamp is a prerequisite: point it at an existing file so make plans only the command.
    out = subprocess.run(cmd + ["STAMP=Makefile"], cwd=REPO, capture_output=True, text=True, check=True).stdout
    return out.strip().splitlines()[-1]


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
@pytest.mark.parametrize(
    "args, expected",
    [
        (None, "env=ant_far"),
        ("seed=[0,1]", "env=ant_far seed=[0,1]"),
        ("env=walker_keep total_steps=2e6", "env=walker_keep total_steps=2e6"),
        ("resume=runs/ant_far-1", "resume=runs/ant_far-1"),
        ("resume=runs/ant_far-1 total_steps=4e6", "resume=runs/ant_far-1 total_steps=4e6"),
    ],
)
def test_make_train_adds_the_default_task_only_when_none_is_named(args, expected):
    command = train_command(args)
    assert command.split("relara_jax.train", 1)[1].split() == expected.split()
