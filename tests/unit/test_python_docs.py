"""docs/python.md's session names only what the API has: every `qfleet.X`, and
every method or field it calls on a Run, a Policy or an Evaluation."""

import ast
import dataclasses
import re
from pathlib import Path

import qfleet

DOC = (Path(__file__).resolve().parents[2] / "docs" / "python.md").read_text()


def session() -> ast.Module:
    (block,) = re.findall(r"```python\n(.*?)```", DOC, re.S)
    return ast.parse(block)


def test_every_qfleet_name_the_doc_uses_is_in_the_public_api():
    used = {
        node.attr
        for node in ast.walk(session())
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "qfleet"
    }
    assert used and used <= set(qfleet.__all__), used - set(qfleet.__all__)
    for name in re.findall(r"`qfleet\.(\w+)`", DOC):
        assert name in qfleet.__all__, name


def test_every_attribute_the_doc_reads_of_a_run_a_policy_or_an_evaluation_exists():
    kinds = {"run": qfleet.Run, "policy": qfleet.Policy, "evaluation": qfleet.Evaluation}
    fields = {f.name for f in dataclasses.fields(qfleet.Evaluation)}  # on instances, not the class
    for node in ast.walk(session()):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in kinds:
            owner = kinds[node.value.id]
            assert hasattr(owner, node.attr) or (owner is qfleet.Evaluation and node.attr in fields), (owner, node.attr)
