"""The README documents the code as it is."""

from pathlib import Path

from common.config import describe, reference_table

README = (Path(__file__).resolve().parents[2] / "README.md").read_text()


def test_readme_config_table_matches_the_schema():
    assert reference_table() in README, "regenerate with: python -c 'from common.config import reference_table; print(reference_table())'"
    for key, *_ in describe():
        assert f"`{key}`" in README


def test_readme_opens_with_the_two_commands():
    quick = README[README.index("## Quick start"):][:400]
    assert "make train" in quick and "make test" in quick
