"""Tooling apart from the runtime: the optimiser never imports ``optimizer.profiling`` (only the
``bench`` command does, lazily), and the benchmark drives the Trainer through public names."""

from __future__ import annotations

import ast
from pathlib import Path

OPTIMIZER = Path(__file__).resolve().parents[2] / "optimizer"


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            names.add(("." * node.level) + (node.module or ""))
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


def test_no_runtime_module_imports_the_profiling_package():
    offenders = {}
    for path in OPTIMIZER.rglob("*.py"):
        rel = path.relative_to(OPTIMIZER)
        if rel.parts[0] == "profiling" or rel == Path("cli.py"):
            continue
        bad = {name for name in _imports(path) if "profiling" in name}
        if bad:
            offenders[str(rel)] = bad
    assert offenders == {}


def test_the_bench_uses_no_private_name_of_the_trainer():
    tree = ast.parse((OPTIMIZER / "profiling" / "bench.py").read_text())
    private = {
        node.attr
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute)
        and isinstance(node.value, ast.Name)
        and node.value.id == "trainer"
        and node.attr.startswith("_")
    }
    assert private == set()
