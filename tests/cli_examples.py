"""The `qfleet ...` example lines of a text (a command's --help epilog, a page of docs/) and the repository
files they name: what tests/unit/test_cli_help.py checks in every epilog and
tests/integration/test_readme_walkthrough.py in the README and docs/."""

from __future__ import annotations

import re

PATH_SUFFIXES = (".toml", ".json", ".yaml", ".yml")
PATH_PREFIXES = ("deploy/", "tests/")
OUTPUT_PREFIXES = ("runs/",)  # a run's own outputs: made by the example, not shipped


def examples(epilog: str) -> list[str]:
    """The `qfleet ...` lines of an epilog, a trailing backslash joining the next line, `# comment`s removed."""
    found: list[str] = []
    joined = ""
    for raw in epilog.splitlines():
        line = raw.strip()
        if joined:
            line = f"{joined} {line}"
            joined = ""
        elif not line.startswith("qfleet "):
            continue
        if line.endswith("\\"):
            joined = line[:-1].rstrip()
            continue
        found.append(re.sub(r"\s+#.*$", "", line).strip())
    assert not joined, f"an example ends in a backslash with nothing after it: {joined}"
    return found


def file_arguments(argv: list[str]) -> list[str]:
    """The arguments that name a file or folder of the repository (not a run's outputs, not a URI)."""
    found = []
    for arg in argv:
        value = arg.split("=", 1)[1] if arg.startswith("--") and "=" in arg else arg
        if "://" in value or value.startswith(OUTPUT_PREFIXES):
            continue
        if value.endswith(PATH_SUFFIXES) or value.startswith(PATH_PREFIXES):
            found.append(value)
    return found
