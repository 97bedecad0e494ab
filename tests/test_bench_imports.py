"""The benchmarks stand on the packages and their own harness, never on the test suite."""

from __future__ import annotations

import ast

from tests.conftest import REPO_ROOT


def test_no_bench_script_imports_from_tests():
    offenders = []
    for path in sorted((REPO_ROOT / "bench").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.name}: {n}" for n in names if n == "tests" or n.startswith("tests.")]
    assert offenders == []
