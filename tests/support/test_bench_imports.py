"""The benchmarks stand on the packages and the shared harness (:mod:`tests.support`), never on a
test module: a test's helpers that a benchmark needs belong in ``tests/support``."""

from __future__ import annotations

import ast

from tests.support.processes import REPO_ROOT


def test_bench_scripts_import_only_the_support_package_of_the_tests():
    offenders = []
    for path in sorted((REPO_ROOT / "bench").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.name}: {n}" for n in names
                          if (n == "tests" or n.startswith("tests.")) and not n.startswith("tests.support")]
    assert offenders == []
