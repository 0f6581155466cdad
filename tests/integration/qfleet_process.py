"""`qfleet train` started as its own process, as from a shell, for the tests that signal or watch it."""

import subprocess
import sys


def start_train(out, *overrides: str) -> subprocess.Popen:
    """`qfleet train --out OUT --set OVERRIDE ...`, its stdout dropped and its stderr kept (text) to read."""
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "train", "--out", str(out), *[a for o in overrides for a in ("--set", o)]],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
