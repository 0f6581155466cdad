"""On a terminal the live progress line fits its width: read through a pseudo-terminal of 80 columns."""

import os
import re
import subprocess
import sys


def test_the_live_line_never_exceeds_80_columns(tmp_path):
    leader, follower = os.openpty()
    env = {**os.environ, "COLUMNS": "80", "LINES": "24"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "train",
            "--local",
            "--out",
            str(tmp_path / "run"),
            "--set",
            "run.max_wall_s=15",
            "--set",
            "run.target_return=1e9",
            "--set",
            "run.progress_period_s=0.2",
        ],
        stdin=subprocess.DEVNULL,
        stdout=follower,
        stderr=follower,
        env=env,
    )
    os.close(follower)
    out = b""
    while True:
        try:
            chunk = os.read(leader, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not chunk:
            break
        out += chunk
    os.close(leader)
    assert proc.wait(timeout=120) == 0
    text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", out.decode(errors="replace"))
    shown = [piece for line in text.split("\n") for piece in line.split("\r") if piece.strip()]
    progress = [p for p in shown if p.startswith("[")]
    assert len(progress) >= 2, text[-2000:]  # the line was redrawn
    assert max(map(len, progress)) <= 80, max(progress, key=len)
    assert any("steps" in p and "eval" in p for p in progress)
