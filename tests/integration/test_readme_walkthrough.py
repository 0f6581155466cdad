"""The commands of the README and of docs/, typed as printed, work.

Every `qfleet ...` line of the README's code blocks (a `$ ` prompt taken
off; synopsis lines with [OPTIONS] or placeholders left out) runs in a
shell whose PATH has this virtualenv's bin/ first, as after
`source .venv/bin/activate`, in a copy of the repository (so runs/ and the
files the examples write land there); then those of the pages under docs/
that the README's did not already run, in the same copy (so they find the
README's runs). The long trainings and what needs a cluster, a server or
a Ctrl-C are left out and named, with the reason; an example shown failing
must fail as shown.

Every command any of those pages shows, in a code block or inline, run or
not (`qfleet ...`, `python -m deploy.cli ...`, with or without an
environment assignment before it), is parsed by the real parser, and every
repository file it names, or that a shell line of a code block names
(`ray up deploy/cluster/ray-up.yaml`), must exist.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cli_examples import examples, file_arguments

from deploy.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# Typed in CI too, but not run there, each with the reason.
NOT_RUN = {
    "qfleet train deploy/configs/gridworld-pixels.toml": "up to 4 minutes of training",
    "qfleet train deploy/configs/minatar-breakout.toml": "20 minutes of training",
    "qfleet train deploy/configs/pong.toml --set run.max_wall_s=120": "2 minutes of Atari, and a GPU's work",
    "qfleet serve runs/CartPole-v1-local --port 8000": "serves until Ctrl-C (tests/integration/test_serve.py)",
    "qfleet tune deploy/configs/cartpole.toml --space deploy/spaces/cartpole-lr-spi.toml --trials 8 "
    "--scheduler asha --budget-s 60": "2.5 minutes of sweep (tests/integration/test_tune.py runs a small one)",
    "MLFLOW_TRACKING_URI=http://127.0.0.1:5000 qfleet train --set run.tracking=mlflow": "needs an MLflow server",
    "MLFLOW_TRACKING_URI=http://127.0.0.1:5000 qfleet tune deploy/configs/cartpole.toml "
    "--space deploy/spaces/cartpole-lr-spi.toml --set run.tracking=mlflow": "an MLflow server and a sweep",
}
# What a page shows failing, and the exit status it shows.
FAILS_AS_SHOWN = {"qfleet train --set learner.lr=-1": 2, "qfleet resume runs/CartPole-v1-local": 2}
PLACEHOLDERS = ("[", "...", "RUN_DIR", "CHECKPOINT_FILE", "CONFIG", "ENV ", "DIR ", "FILE", "ADDR", "KEY", "BUCKET")
# A path with an upper-case word in it stands for one (runs/NAME, deploy/configs/minatar-GAME.toml).
PLACEHOLDER_PATH = re.compile(r"(^|[/_.-])[A-Z][A-Z0-9_]+([/_.-]|$)")
BLOCK = re.compile(r"^```([^\n]*)\n(.*?)^```", re.MULTILINE | re.DOTALL)
SHELL = ("sh", "bash", "shell", "console")
SPAN = re.compile(r"`([^`]+?)`")  # inline code, which may go on over a line break
# An inline command: `qfleet NAME ARG...`, or one quoted inside a span (`VAR="qfleet ..." script`);
# `qfleet eval` alone names the command in a sentence, and `qfleet tabular: ...` is a message it prints.
INLINE = re.compile(r'(?:^|")((?:python -m deploy\.cli|qfleet) [a-z]+ [^"]+)')
ENV_ASSIGNMENT = re.compile(r"^(?:[A-Z_][A-Z0-9_]*=\S+\s+)+")


def as_qfleet(text: str) -> str:
    """`python -m deploy.cli X` is `qfleet X`, and `VAR=value qfleet X` runs `qfleet X` with VAR set."""
    lines = (ENV_ASSIGNMENT.sub("", line.strip()).removeprefix("$ ") for line in text.splitlines())
    return "\n".join(line.replace("python -m deploy.cli ", "qfleet ") for line in lines)


def blocks(page: Path, languages: tuple[str, ...] | None = None) -> list[str]:
    """A page's fenced code blocks (the README's and docs/ pages' examples are fenced), or those in
    `languages` (the word after the opening fence)."""
    return [body for lang, body in BLOCK.findall(page.read_text()) if languages is None or lang.strip() in languages]


def runnable(page: Path) -> list[str]:
    """The page's `qfleet` lines of its code blocks (`VAR=value qfleet ...` too; a line ending in a backslash
    goes on on the next), in order, as they would be typed, without synopses and placeholders."""
    found = []
    for block in blocks(page):
        for line in re.sub(r"\s*\\\n\s*", " ", block).splitlines():
            text = line.strip().removeprefix("$ ")
            if ENV_ASSIGNMENT.sub("", text).startswith("qfleet ") and not any(p in text for p in PLACEHOLDERS):
                found.append(re.sub(r"\s+#.*$", "", text).strip())
    return found


def shown(page: Path) -> list[str]:
    """Every command the page shows: the `qfleet` lines of its code blocks and its inline `qfleet X ARG...`
    (an inline `qfleet eval` alone is the command's name in a sentence, not a command)."""
    text = BLOCK.sub("", page.read_text())  # the prose, where inline code is
    found = [line for block in blocks(page) for line in examples(as_qfleet(block))]
    spans = [" ".join(span.split()) for span in SPAN.findall(text) if "\n\n" not in span]
    found += [as_qfleet(command) for span in spans for command in INLINE.findall(span)]
    return [line for line in found if "[" not in line and "..." not in line and "|" not in line]


def shell_files(page: Path) -> list[str]:
    """The repository files named by the shell lines (not `qfleet`) of a page's shell code blocks."""
    found = []
    for block in blocks(page, SHELL):
        for line in as_qfleet(block).splitlines():
            if line and not line.startswith(("qfleet ", "#", "[", "|")) and "=" not in line.split()[0]:
                try:
                    found += file_arguments(shlex.split(line, comments=True))
                except ValueError:  # not a shell line (a TOML or Python block's)
                    continue
    return found


def repository_files(argv: list[str]) -> list[str]:
    return [path for path in file_arguments(argv) if not PLACEHOLDER_PATH.search(path)]


def page_commands() -> list[str]:
    """What the walkthrough runs: the README's commands, then each page's it has not run yet."""
    commands: list[str] = []
    for page in PAGES:
        commands += [c for c in runnable(page) if c not in commands]
    return commands


def test_the_pages_have_commands_to_type():
    readme = runnable(ROOT / "README.md")
    assert len(readme) >= 12, readme
    every = {c for page in PAGES for c in runnable(page)}
    stale = (set(NOT_RUN) | set(FAILS_AS_SHOWN)) - every
    assert not stale, f"listed here but no page shows them any more: {sorted(stale)}"
    for page in ("cluster.md", "training.md", "sweeps.md", "envs.md", "benchmarks.md"):
        assert shown(ROOT / "docs" / page), f"docs/{page} shows no qfleet command: is the finder broken?"


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_command_a_page_shows_parses_and_names_files_that_exist(page):
    parser = build_parser()
    for line in shown(page):
        argv = shlex.split(line)
        try:
            parser.parse_args(argv[1:])
        except SystemExit:
            pytest.fail(f"{page.name}: a command does not parse with qfleet's parser: {line}")
        for path in repository_files(argv[1:]):
            assert (ROOT / path).exists(), f"{page.name}: {line} names {path}, not in the repository"
    for path in shell_files(page):
        if not PLACEHOLDER_PATH.search(path):
            assert (ROOT / path).exists(), f"{page.name}: a shell line names {path}, not in the repository"


def test_the_finders_find_what_a_page_shows():
    """The parsers of this file, on a page written here: a block's commands (a continued line, a prompt, an
    environment assignment, `python -m deploy.cli`), an inline command, and a shell line's file."""
    page = Path(os.environ.get("TMPDIR", "/tmp")) / f"qfleet-walkthrough-{os.getpid()}.md"
    page.write_text(
        "Run `qfleet eval RUN --seed 3` (not `qfleet eval`).\n\n```sh\n$ qfleet train --local \\\n"
        "    --out runs/x   # short\nK=v python -m deploy.cli runs\nray up deploy/cluster/ray-up.yaml\n```\n"
    )
    try:
        assert runnable(page) == ["qfleet train --local --out runs/x"]  # as it would be typed, comment aside
        assert shown(page) == ["qfleet train --local --out runs/x", "qfleet runs", "qfleet eval RUN --seed 3"]
        assert shell_files(page) == ["deploy/cluster/ray-up.yaml"]
        assert repository_files(["deploy/configs/minatar-GAME.toml", "deploy/configs/pong.toml"]) == [
            "deploy/configs/pong.toml"
        ]
    finally:
        page.unlink()


def test_every_command_works_as_printed(tmp_path):
    repo = tmp_path / "qfleet"
    shutil.copytree(
        ROOT, repo, ignore=shutil.ignore_patterns(".venv", ".git", "runs", "__pycache__", "*.onnx", "*.mp4")
    )
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}", "COLUMNS": "100"}
    env.pop("RAY_ADDRESS", None)
    ran = []
    for command in page_commands():
        if command in NOT_RUN:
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
