"""docs/config.md, the configuration reference, generated from the schema in common/config.py. More: docs/modules.md."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.config import describe

COMMAND = "python -m deploy.cli.config_doc"
DOC_PATH = Path(__file__).resolve().parents[2] / "docs" / "config.md"

HEADER = f"""\
# Configuration reference

Every key of a qfleet config: its type, default and meaning. Generated from
the schema in `common/config.py`, where each field is declared once; do not
edit by hand, regenerate with `{COMMAND}`.

A config file (TOML, see `deploy/configs/`) sets only the keys it changes, as
`[section]` tables; `qfleet train --set section.key=value` overrides any key
from the command line. An unknown key, a wrong type or an impossible value
stops the command before anything starts, naming the key.

A config may share its settings with others: a top-level
`include = "parts/base.toml"` (a path relative to the including file) names
a base whose keys it sets over, table by table (a table in both, such as
`env.kwargs`, key by key); the base may include its own, up to 4 files in
all, and `--set` goes over the merged result. Each file's sections and keys
are checked on their own (an error names the file); `deploy/configs/parts/`
holds the shared parts, which are not configs to run on their own (the five
`minatar-*.toml` include `parts/minatar.toml`).

"""


def _cell(text: str) -> str:
    """Markdown table cell: a '|' in a doc (e.g. |TD error|) would end the cell."""
    return text.replace("|", "\\|")


def table() -> str:
    """One row per key, in the schema's order (common.config.describe())."""
    lines = ["| key | type | default | meaning |", "|---|---|---|---|"]
    lines += [f"| `{key}` | {typ} | `{_cell(repr(default))}` | {_cell(doc)} |" for key, typ, default, doc in describe()]
    return "\n".join(lines)


def render() -> str:
    """The whole of docs/config.md."""
    return HEADER + table() + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.cli.config_doc", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--check", action="store_true", help="exit 1 if the file differs from the schema, write nothing"
    )
    parser.add_argument("--out", type=Path, default=DOC_PATH, help=f"the file (default {DOC_PATH})")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != text:
            print(f"{args.out} is out of date; regenerate with: {COMMAND}", file=sys.stderr)
            return 1
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
