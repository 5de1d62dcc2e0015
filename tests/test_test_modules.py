"""The test suite's own shape: no test module imports another (shared set-up lives in the
helper modules, tests/fakes.py and tests/handplaced.py, and in tests/conftest.py's fixtures).

A test module imported by another runs its module-level code twice under two names and ties
the two files' edits together; read from the source with :mod:`ast`, importing nothing.
"""

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def imported_test_modules(source: str) -> set[str]:
    """Names of ``test_*`` modules that ``source`` imports, at any depth, and of helpers it
    imports as ``tests.NAME`` (a second copy of a module the others import as ``NAME``)."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return {name for name in names if name.startswith("test_")} | \
        {f"tests.{name}" for name in _from_tests_package(source)}


def _from_tests_package(source: str) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[1] for alias in node.names
                      if alias.name.startswith("tests.")}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.startswith("tests."):
                names.add(node.module.split(".")[1])
    return names


def test_the_check_sees_both_import_forms_inside_functions_too():
    source = ("import test_a\ndef f():\n    from test_b.x import y\nfrom fakes import Serve\n"
              "from tests.fakes import FRAME\n")
    assert imported_test_modules(source) == {"test_a", "test_b", "tests.fakes"}


def test_no_test_module_imports_another():
    offenders = {path.name: sorted(found) for path in sorted(TESTS.glob("test_*.py"))
                 if (found := imported_test_modules(path.read_text()))}
    assert offenders == {}, f"import these helpers from tests/fakes.py instead: {offenders}"
