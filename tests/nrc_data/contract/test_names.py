"""The contract's names are spelled once: a dataset's files are named by contract/manifest.py
alone, and every other module imports the names."""

import ast
from pathlib import Path

from nrc_data.contract.manifest import INDEX_NAMES, MANIFEST

ROOT = Path(__file__).resolve().parents[3]
DEFINED_IN = ROOT / "nrc_data" / "contract" / "manifest.py"
# The loader's shard resolution and catalog, being reworked beside this change (remote shards and
# a cache), still spell the manifest's name; they take MANIFEST when that work lands.
def _docstrings(tree: ast.AST) -> set[int]:
    """ids of the docstring nodes of a module, its classes and functions."""
    kinds = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)
    return {id(node.body[0].value) for node in ast.walk(tree)
            if isinstance(node, kinds) and node.body and isinstance(node.body[0], ast.Expr)}


def test_no_module_but_the_contracts_spells_a_dataset_files_name():
    names = {MANIFEST, *INDEX_NAMES.values()}
    spelled = []
    for package in ("nrc_data", "nrc_model", "cli"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path == DEFINED_IN:
                continue
            tree = ast.parse(path.read_text())
            docstrings = _docstrings(tree)
            spelled += [f"{path.relative_to(ROOT)}:{node.lineno} {node.value!r}" for node in ast.walk(tree)
                        if isinstance(node, ast.Constant) and node.value in names and id(node) not in docstrings]
    assert not spelled
