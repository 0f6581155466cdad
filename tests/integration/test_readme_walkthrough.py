"""The README's commands, typed as printed and in its order, work.

Every `qfleet ...` line of the README's code blocks (a `$ ` prompt taken
off; synopsis lines with [OPTIONS] or placeholders left out) runs in a
shell whose PATH has this virtualenv's bin/ first, as after
`source .venv/bin/activate`, in a copy of the repository (so runs/ and the
files the examples write land there). The long trainings are left out and
named, with the reason; an example the README shows failing must fail as
shown.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# Typed in CI too, but not run there: minutes of training each.
TOO_LONG = {
    "qfleet train deploy/configs/gridworld-pixels.toml": "up to 4 minutes of training",
    "qfleet train deploy/configs/minatar-breakout.toml": "20 minutes of training",
    "qfleet train deploy/configs/pong.toml --set run.max_wall_s=120": "2 minutes of Atari, and a GPU's work",
}
# What the README shows failing, and the exit status it shows.
FAILS_AS_SHOWN = {"qfleet train --set learner.lr=-1": 2}
PLACEHOLDERS = ("[", "...", "RUN_DIR", "CHECKPOINT_FILE", "CONFIG", "ENV ", "DIR ", "FILE", "ADDR", "KEY", "BUCKET")


def readme_commands() -> list[str]:
    commands, in_block = [], False
    for line in (ROOT / "README.md").read_text().splitlines():
        if line.startswith("```"):
            in_block = not in_block
            continue
        text = line.strip().removeprefix("$ ")
        if in_block and text.startswith("qfleet ") and not any(p in text for p in PLACEHOLDERS):
            commands.append(text.split("  #")[0].strip())
    return commands


def test_the_readme_has_commands_to_type():
    commands = readme_commands()
    assert len(commands) >= 12, commands
    assert set(TOO_LONG) <= set(commands) and set(FAILS_AS_SHOWN) <= set(commands)  # the lists are not stale


def test_every_readme_command_works_as_printed(tmp_path):
    repo = tmp_path / "qfleet"
    shutil.copytree(
        ROOT, repo, ignore=shutil.ignore_patterns(".venv", ".git", "runs", "__pycache__", "*.onnx", "*.mp4")
    )
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}", "COLUMNS": "100"}
    env.pop("RAY_ADDRESS", None)
    ran = []
    for command in readme_commands():
        if command in TOO_LONG:
            continue
        proc = subprocess.run(command, shell=True, cwd=repo, env=env, capture_output=True, text=True, timeout=600)
        expected = FAILS_AS_SHOWN.get(command, 0)
        assert proc.returncode == expected, (
            f"{command}: exit {proc.returncode}\n{proc.stdout[-1500:]}\n{proc.stderr[-1500:]}"
        )
        assert "Traceback" not in proc.stderr, f"{command}\n{proc.stderr[-3000:]}"
        ran.append(command)
    assert any(re.match(r"qfleet (eval|export) runs/CartPole-v1-local", c) for c in ran)
    assert (repo / "cartpole.onnx").exists() and (repo / "out.mp4").exists()
