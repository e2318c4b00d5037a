"""The layer rule: services never import sim_bridge (the learner must never see the model it learns
without), sim_bridge never imports services, and the ground floor (numerics, bus_schema) imports nothing of ours."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OURS = {"numerics", "bus_schema", "sim_bridge", "services", "deploy"}
ALLOWED = {
    "numerics": {"numerics"},
    "bus_schema": {"bus_schema"},
    "sim_bridge": {"sim_bridge", "numerics", "bus_schema"},
    "services": {"services", "numerics", "bus_schema"},
    "deploy": OURS,
}


def imported_packages(source: str) -> set[str]:
    """Top-level names of our packages that a module's source imports (absolute imports, anywhere in it)."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found & OURS


def violations() -> list[str]:
    bad = []
    for package, allowed in ALLOWED.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            for name in sorted(imported_packages(path.read_text(encoding="utf-8")) - allowed):
                bad.append(f"{path.relative_to(ROOT)} imports {name}")
    return bad


def test_layers_hold():
    assert violations() == []


def test_checker_catches_a_forbidden_import():
    """The check can fail: a learner module that reached for the plant model would be caught."""
    assert imported_packages("from sim_bridge.model import cw_j2_matrices\n") == {"sim_bridge"}
    assert imported_packages("def f():\n    import sim_bridge.oracle as o\n") == {"sim_bridge"}
    assert imported_packages("import numpy as np\nfrom . import core\n") == set()


def test_every_package_is_checked():
    packages = {p.name for p in ROOT.iterdir() if (p / "__init__.py").exists()}
    assert packages - {"tests", "benchmarks"} == OURS
