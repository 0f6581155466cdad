"""The docs describe the code as it is: the config reference, the README's commands, every --help."""

import argparse
import re
import shlex
from pathlib import Path

import pytest

from common.config import describe
from deploy.cli import config_doc
from deploy.cli.main import build_parser

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()


def test_config_reference_matches_the_schema():
    doc = (ROOT / "docs" / "config.md").read_text()
    assert doc == config_doc.render(), (
        f"docs/config.md differs from common/config.py; regenerate with: {config_doc.COMMAND}"
    )
    for key, *_ in describe():
        assert f"| `{key}` |" in doc


def test_readme_links_to_the_config_reference_instead_of_a_copy():
    section = README[README.index("## Configuration reference") :]
    section = section[: section.index("\n## ", 1)]
    assert "](docs/config.md)" in section and config_doc.COMMAND in section
    assert "| key | type |" not in README


def test_readme_opens_with_the_two_commands():
    quick = README[README.index("## Quick start") :][:400]
    assert "make train" in quick and "make test" in quick


def subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def examples(text: str, command: str) -> list[str]:
    """The `qfleet COMMAND ...` example lines in a help epilog or the README, without comments or prompts
    (a line ending in a backslash goes on on the next)."""
    found = []
    for line in re.sub(r"\\\n\s*", " ", text).splitlines():
        line = line.strip().removeprefix("$ ")
        if line.startswith(f"qfleet {command}") and "[" not in line and "..." not in line:
            found.append(line.split(" #")[0].strip())
    return found


def parses(line: str) -> bool:
    try:
        build_parser().parse_args(shlex.split(line)[1:])
    except SystemExit:
        return False
    return True


@pytest.mark.parametrize("name", sorted(subcommands()))
def test_every_subcommand_help_ends_with_examples_that_parse(name):
    sub = subcommands()[name]
    assert sub.formatter_class is argparse.RawDescriptionHelpFormatter, (
        f"qfleet {name}: epilog needs RawDescriptionHelpFormatter"
    )
    assert sub.epilog and sub.epilog.startswith("examples:\n"), f"qfleet {name} --help has no examples epilog"
    assert sub.epilog in sub.format_help()  # printed as written, not re-wrapped
    lines = examples(sub.epilog, name)
    assert lines, f"qfleet {name}: the epilog shows no `qfleet {name} ...` line"
    for line in lines:
        assert parses(line), f"qfleet {name} --help example does not parse: {line}"


@pytest.mark.parametrize("name", sorted(subcommands()))
def test_the_readme_shows_every_subcommand_and_its_examples_parse(name):
    assert f"qfleet {name}" in README, f"README: no section shows qfleet {name}"
    for block in re.findall(r"```(?:sh|console)?\n(.*?)```", README, flags=re.DOTALL):
        for line in examples(block, name):
            assert parses(line), f"README example does not parse: {line}"


def readme_section(title: str) -> str:
    """The README's `## title` section, to the next `## ` heading."""
    section = README[README.index(f"\n## {title}\n") + 1 :]
    return section[: section.index("\n## ", 1)] if "\n## " in section[1:] else section


def test_the_readmes_command_paragraphs_are_the_commands_qfleet_help_lists():
    """One `### `qfleet NAME`` paragraph in the README's Commands section for each subcommand of the real
    parser, and none for a command it does not have."""
    described = re.findall(r"^### `qfleet ([a-z]+)`", readme_section("Commands"), flags=re.MULTILINE)
    assert len(described) == len(set(described)), f"README: a command has two paragraphs: {sorted(described)}"
    missing, extra = set(subcommands()) - set(described), set(described) - set(subcommands())
    assert not missing, f"README's Commands section has no `### `qfleet NAME`` paragraph for: {sorted(missing)}"
    assert not extra, f"README's Commands section describes commands `qfleet --help` lacks: {sorted(extra)}"
    for name in described:
        paragraph = readme_section("Commands").split(f"### `qfleet {name}`", 1)[1].split("\n### ", 1)[0]
        assert re.search(rf"```(?:sh)?\n(?:\$ )?qfleet {name}\b", paragraph), f"README: qfleet {name}: no example"


def test_the_readme_tables_every_shipped_config():
    """The README's table of configs has a row for each deploy/configs/*.toml, and no row for one that
    is gone."""
    table = readme_section("Shipped configs")
    rows = set(re.findall(r"^\| `(deploy/configs/[^`]+\.toml)`", table, flags=re.MULTILINE))
    shipped = {str(p.relative_to(ROOT)) for p in (ROOT / "deploy" / "configs").glob("*.toml")}
    assert not shipped - rows, f"README's Shipped configs table has no row for: {sorted(shipped - rows)}"
    assert not rows - shipped, f"README's Shipped configs table names configs that are gone: {sorted(rows - shipped)}"


def test_the_readme_stays_short():
    lines = README.count("\n")
    assert lines <= 320, f"README.md is {lines} lines, over 320: move the detail to a page of docs/ and link it"


def anchor(heading: str) -> str:
    """GitHub's id for a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_every_link_between_the_docs_reaches_a_file_and_a_heading():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    for page in pages:
        text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.MULTILINE | re.DOTALL)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if "://" in target:
                continue
            path, _, fragment = target.partition("#")
            linked = (page.parent / path).resolve() if path else page
            assert linked.exists(), f"{page.relative_to(ROOT)}: the link ({target}) reaches no file"
            if fragment and linked.suffix == ".md":
                headings = re.findall(r"^#+ (.+)$", linked.read_text(), flags=re.MULTILINE)
                assert fragment in {anchor(h) for h in headings}, (
                    f"{page.relative_to(ROOT)}: the link ({target}) names no heading of {linked.name}"
                )


def test_scaling_doc_figures_are_the_bench_results():
    """docs/scaling.md's generated blocks are exactly what tests/bench/scaling_doc.py writes from
    docs/bench-results/: a bench rerun without regenerating the doc, or a hand edit, fails here."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("scaling_doc", ROOT / "tests" / "bench" / "scaling_doc.py")
    scaling_doc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scaling_doc)
    doc = (ROOT / "docs" / "scaling.md").read_text()
    assert doc == scaling_doc.render(doc), "docs/scaling.md is stale: run python tests/bench/scaling_doc.py"
