"""The library's code is there for the library: every top-level function, class and constant
of nrc_data, nrc_model and cli is used by them or by the benchmarks, none by the tests alone
(read_field, check_rigid and optical_axis_angle_deg were: issue 30)."""

import ast
import re
from collections import Counter

from conftest import ROOT

PACKAGES = ("nrc_data", "nrc_model", "cli")


def defined_names(tree: ast.Module) -> list[str]:
    """A module's top-level functions, classes and constants, but for dunders and decorated
    functions (a decorator registers them: a click command is used by its group)."""
    names = []
    for node in tree.body:
        if isinstance(node, ast.ClassDef) or isinstance(node, ast.FunctionDef) and not node.decorator_list:
            names.append(node.name)
        elif isinstance(node, ast.Assign):
            names += [target.id for target in node.targets if isinstance(target, ast.Name)]
    return [name for name in names if not name.startswith("__")]


def test_no_function_class_or_constant_of_the_library_is_there_for_the_tests_alone():
    library = {path: path.read_text() for package in PACKAGES for path in sorted((ROOT / package).rglob("*.py"))}
    benchmarks = [path.read_text() for path in sorted((ROOT / "benchmarks").rglob("*.py"))]
    words = Counter(word for text in [*library.values(), *benchmarks] for word in re.findall(r"\w+", text))
    only_defined = [f"{path.relative_to(ROOT)}: {name}" for path, text in library.items()
                    for name in defined_names(ast.parse(text)) if words[name] == 1]
    assert not only_defined, "defined, and used by no code of the library or the benchmarks"
