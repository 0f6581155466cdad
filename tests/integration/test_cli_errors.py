"""Bad input stops `qfleet train` with status 2 and one line, before Ray starts."""

import subprocess
import sys
import time

import pytest


def run_cli(*args):
    start = time.time()
    proc = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "train", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    return proc, time.time() - start


BAD_KEYS = [("learner.lr", "-1"), ("no.such.key", "3"), ("learner.no_such_key", "3"), ("actors.num_collectors", "two")]


@pytest.mark.parametrize(
    "args, names",
    [
        # A bad or unknown key: the line names it.
        *((["--set", f"{key}={value}"], key) for key, value in BAD_KEYS),
        (["--set", "env.id=MountainCarContinuous-v0"], "not Discrete"),
        (["--set", "env.id=NoSuchEnv-v9"], "NoSuchEnv-v9"),
        (["/nonexistent/config.toml"], "/nonexistent/config.toml"),
        (["/"], "is a directory"),
        ([sys.executable], "not a text file"),
        *((["--set", f"{key}=inf"], "finite") for key in ("learner.lr", "replay.alpha")),
        (["--set", "replay.capacity=1000000000"], "available memory"),
        (["--set", "learner.device=cuda"], "no CUDA device"),
        (["--set", "env.id=nosuchmodule:MyEnv-v0"], "No module named 'nosuchmodule'"),
        (["/dev/zero"], "not a regular file"),
        (["--set", "env.id=MinAtar/Seaquest-v1"], "cannot tell its channel axis"),  # 10x10x10: square maps
        (["--set", "learner.hidden=[65536, 65536]"], "learner.hidden: a network of 4,295,491,586 parameters"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, names):
    proc, _ = run_cli(*args)
    assert proc.returncode == 2, proc.stderr
    lines = [l for l in proc.stderr.splitlines() if l.strip()]
    assert len(lines) == 1, proc.stderr
    assert names in lines[0]
    assert "Traceback" not in proc.stderr
    assert "ray" not in proc.stdout.lower()  # nothing of Ray started or printed


def test_a_fifo_a_huge_file_and_a_deep_toml_as_config_are_one_line(tmp_path):
    """Each refused before anything is read whole (a FIFO would block run_cli until its timeout)."""
    import os

    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # reading it would block for ever
    huge = tmp_path / "huge.toml"
    huge.write_text("# " + "x" * (2 << 20) + "\n")
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")  # tomllib recurses once per level
    for config, names in (
        (fifo, "not a regular file"),
        (huge, "larger than a config can be"),
        (deep, "nested too deeply"),
    ):
        proc, _ = run_cli(str(config))
        lines = [l for l in proc.stderr.splitlines() if l.strip()]
        assert proc.returncode == 2 and len(lines) == 1 and names in lines[0], proc.stderr
        assert "Traceback" not in proc.stderr
