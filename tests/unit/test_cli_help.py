"""The CLI's own conventions, over every subcommand build_parser() declares (one added later included):
its --help fits an 80-column terminal, its positional arguments are named in upper case, and every
example in its epilog parses with the real parser and names files that exist in the repository."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

import pytest
from cli_examples import examples, file_arguments

from deploy.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[2]
WIDTH = 80


def parsers() -> dict[str, argparse.ArgumentParser]:
    """`qfleet` itself and each subcommand, found on the parser (not listed here)."""
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {"qfleet": parser, **{f"qfleet {name}": sub for name, sub in action.choices.items()}}


NAMES = sorted(parsers())


def test_every_subcommand_is_covered():
    assert len(NAMES) > 8 and "qfleet train" in NAMES and "qfleet tune" in NAMES


@pytest.mark.parametrize("name", NAMES)
def test_help_fits_80_columns(name, monkeypatch):
    monkeypatch.setenv("COLUMNS", str(WIDTH))  # argparse's formatter reads it through shutil.get_terminal_size
    text = parsers()[name].format_help()
    long = [f"  {len(line)} chars: {line}" for line in text.splitlines() if len(line) > WIDTH]
    assert not long, f"{name} --help at COLUMNS={WIDTH} has lines over {WIDTH} characters:\n" + "\n".join(long)


@pytest.mark.parametrize("name", NAMES)
def test_positional_arguments_are_named_in_upper_case(name):
    for action in parsers()[name]._actions:
        if action.option_strings:
            continue
        shown = action.metavar if action.metavar is not None else action.dest
        assert isinstance(shown, str) and shown == shown.upper() and shown[:1].isalpha(), (
            f"{name}: positional argument {action.dest!r} is shown as {shown!r}; give it an upper-case metavar="
        )


def test_the_example_parser_finds_continued_lines_and_drops_comments():
    epilog = "examples:\n  # a note\n  qfleet train   # CartPole\n  qfleet tune a.toml \\\n      --space b.toml\n"
    assert examples(epilog) == ["qfleet train", "qfleet tune a.toml --space b.toml"]
    argv = ["tune", "a.toml", "--space=deploy/x", "--out", "runs/y.json", "s3://b/c.toml", "--set", "k=v"]
    assert file_arguments(argv) == ["a.toml", "deploy/x"]


@pytest.mark.parametrize("name", [n for n in NAMES if n != "qfleet"])
def test_every_example_parses_and_names_files_that_exist(name):
    epilog = parsers()[name].epilog or ""
    lines = examples(epilog)
    assert lines, f"{name} --help shows no example"
    for line in lines:
        argv = shlex.split(line)
        try:
            build_parser().parse_args(argv[1:])
        except SystemExit:
            pytest.fail(f"{name} --help example does not parse: {line}")
        for path in file_arguments(argv[1:]):
            assert (ROOT / path).exists(), f"{name} --help example names {path}, not in the repository: {line}"


# The examples that need no earlier run and no Ray, run as printed (the others need a run: the README's
# walkthrough, tests/integration/test_readme_walkthrough.py, types those; FrozenLake's 50,000 episodes take 10 s+).
RUNNABLE = [
    (name, line)
    for name in ("qfleet plan", "qfleet tabular")
    for line in examples(parsers()[name].epilog or "")
    if "FrozenLake" not in line
]


@pytest.mark.parametrize("name, line", RUNNABLE, ids=[line for _, line in RUNNABLE])
def test_the_examples_that_need_no_run_run_as_printed(name, line, tmp_path, monkeypatch, capsys):
    from deploy.cli.main import main

    monkeypatch.chdir(tmp_path)
    assert main(shlex.split(line)[1:]) == 0, capsys.readouterr().err
    assert capsys.readouterr().out.strip()  # it printed its result
