"""`make train` adds `env=ant_far` only when ARGS names neither a task nor a run to resume, and
`make test` says what it installs with apt-get, and why."""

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


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
def test_make_says_what_it_installs_with_apt_and_why(tmp_path):
    """With the rendering libraries missing and apt-get present, `make render-deps` (a step of
    `make test`) prints which packages it installs and why before apt-get runs."""
    calls = tmp_path / "apt-get.calls"
    for name, body in (("ldconfig", "exit 0"),  # lists no library: both are missing
                       ("apt-get", f'echo "$@" >> {calls}')):
        tool = tmp_path / name
        tool.write_text(f"#!/bin/sh\n{body}\n")
        tool.chmod(0o755)
    env = {**os.environ, "PATH": f"{tmp_path}:{os.environ['PATH']}"}
    if os.getuid() != 0:
        (tmp_path / "sudo").write_text('#!/bin/sh\nshift\nexec "$@"\n')  # `sudo -n cmd`: run cmd
        (tmp_path / "sudo").chmod(0o755)
    out = subprocess.run(["make", "-s", "render-deps"], cwd=REPO, env=env, capture_output=True, text=True, check=True).stdout
    assert ("make: installing libosmesa6 libegl1 with apt-get: MuJoCo's offscreen rendering needs them "
            "(evaluate render=true, tests/test_render.py)") in out
    assert calls.read_text().splitlines() == ["update -qq", "install -y -qq libosmesa6 libegl1"]
