"""docs/modules.md and docs/DESIGN.md held to the tree: every product module (a .py under actors/,
learner/, replay/, common/, deploy/ that holds code of its own) has a section in modules.md and every
section names a module that exists; DESIGN.md's map names files that exist and decisions that
docs/decisions.md has. A failure names what to add, rename or remove, so that moving code and fixing
the docs is one step."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("actors", "learner", "replay", "common", "deploy")
MODULES_DOC = ROOT / "docs" / "modules.md"
DESIGN = ROOT / "docs" / "DESIGN.md"
DECISIONS = ROOT / "docs" / "decisions.md"


def holds_code(source: str) -> bool:
    """Whether a module defines something (a function, a class, a name other than __all__): a package's
    face (docstring, imports, __all__) and `python -m`'s `sys.exit(main())` need no section."""
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            return True
        targets = (
            node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        )
        if any(not (isinstance(t, ast.Name) and t.id == "__all__") for t in targets):
            return True
    return False


def product_modules() -> set[str]:
    found = set()
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            if holds_code(path.read_text()):
                found.add(path.relative_to(ROOT).as_posix())
    return found


def sections() -> list[str]:
    return re.findall(r"^## (\S+\.py)$", MODULES_DOC.read_text(), flags=re.MULTILINE)


def test_the_module_finder_tells_code_from_a_package_face():
    assert not holds_code('"""A package."""\n\nfrom .a import b\n\n__all__ = ["b"]\n')
    assert not holds_code('"""python -m x."""\nimport sys\n\nfrom x.main import main\n\nsys.exit(main())\n')
    assert holds_code('"""Constants."""\n\nLIMIT = 3\n') and holds_code("def f():\n    pass\n")
    assert {"learner/learner.py", "deploy/cli/main.py"} <= product_modules()
    assert "deploy/qfleet/__init__.py" not in product_modules()


def test_every_product_module_has_a_section_in_modules_md():
    missing = sorted(product_modules() - set(sections()))
    assert not missing, (
        "docs/modules.md has no section for these modules; add `## PATH`, the module docstring's first "
        "paragraph in italics, then why it is so:\n  " + "\n  ".join(missing)
    )


def test_every_section_of_modules_md_names_a_module_that_exists():
    gone = sorted(s for s in sections() if not (ROOT / s).is_file())
    assert not gone, (
        "docs/modules.md has sections for files that do not exist (moved or removed? rename the "
        "`## PATH` heading or drop the section):\n  " + "\n  ".join(gone)
    )
    assert len(sections()) == len(set(sections())), "docs/modules.md has a module's section twice"


def test_modules_md_is_in_path_order():
    assert sections() == sorted(sections()), "docs/modules.md: sections out of path order"


def design_map() -> list[tuple[str, list[str], list[str]]]:
    """DESIGN.md's "Decisions by area" table: (area, code paths, decision titles) per row."""
    text = DESIGN.read_text()
    table = text[text.index("## Decisions by area") :]
    rows = []
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0] not in ("area", "---"):
            rows.append((cells[0], [p.strip() for p in cells[1].split(",")], [t.strip() for t in cells[2].split(";")]))
    return rows


def test_designs_map_names_files_that_exist_and_decisions_that_are_written():
    rows = design_map()
    assert len(rows) >= 10, rows
    entries = re.findall(r"^## \d{4}-\d{2}-\d{2}: (.+)$", DECISIONS.read_text(), flags=re.MULTILINE)
    for area, paths, titles in rows:
        for path in paths:
            assert (ROOT / path).exists(), f"docs/DESIGN.md, Decisions by area, {area}: {path} does not exist"
        for title in titles:
            assert title in entries, f"docs/DESIGN.md, Decisions by area, {area}: no decisions.md entry {title!r}"
    mapped = {t for _, _, titles in rows for t in titles}
    unmapped = [e for e in entries if e not in mapped]
    assert not unmapped, f"docs/decisions.md entries no area of DESIGN.md's map names: {unmapped}"


def test_decisions_are_dated_and_in_date_order():
    dates = re.findall(r"^## (\d{4}-\d{2}-\d{2}): ", DECISIONS.read_text(), flags=re.MULTILINE)
    assert len(dates) >= 30 and dates == sorted(dates), "docs/decisions.md: entries out of date order"
