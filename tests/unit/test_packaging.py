"""pyproject.toml lists its packages (so that `qfleet` can be deploy/qfleet/):
the list must hold every package of the tree, or a wheel would ship without one."""

import tomllib
from pathlib import Path

from setuptools import find_namespace_packages

ROOT = Path(__file__).resolve().parents[2]


def _setuptools_table() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_the_listed_packages_are_every_package_of_the_tree_and_qfleet():
    table = _setuptools_table()
    found = find_namespace_packages(
        where=str(ROOT), include=["actors*", "learner*", "replay*", "common*", "deploy*"], exclude=["deploy.qfleet*"]
    )
    assert sorted(table["packages"]) == sorted([*found, "qfleet"])


def test_qfleet_is_the_api_in_deploy_qfleet():
    import qfleet

    assert table_dir() == "deploy/qfleet"
    assert Path(qfleet.__file__).resolve() == ROOT / "deploy" / "qfleet" / "__init__.py"


def table_dir() -> str:
    return _setuptools_table()["package-dir"]["qfleet"]
