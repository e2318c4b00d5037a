"""The layer rule: services never import sim_bridge (the learner must never see the model it learns
without), sim_bridge never imports services, and the ground floor (numerics, bus_schema) imports nothing of ours.
Inside a service: deploy reaches it only through its spec.py and core.py (never a node.py, the process's own
wiring), and a core.py is pure: no Zenoh, no bus runtime, no clock, no threads."""

from __future__ import annotations

import ast

from tests.support import ROOT

OURS = {"numerics", "bus_schema", "sim_bridge", "services", "deploy"}
ALLOWED = {
    "numerics": {"numerics"},
    "bus_schema": {"bus_schema"},
    "sim_bridge": {"sim_bridge", "numerics", "bus_schema"},
    "services": {"services", "numerics", "bus_schema"},
    "deploy": OURS,
}


IMPURE = {"zenoh", "bus_schema.runtime", "time", "threading", "queue", "asyncio", "subprocess", "socket"}


def imported_modules(source: str) -> set[str]:
    """Every module a source imports, by its full dotted name (absolute imports, anywhere in it)."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
            found |= {f"{node.module}.{alias.name}" for alias in node.names}
    return found


def node_imports(source: str) -> set[str]:
    """The node modules (``<package>.node``) a source imports."""
    return {m for m in imported_modules(source) if m.split(".")[-1] == "node" or ".node." in m}


def impure_imports(source: str) -> set[str]:
    return {m for m in imported_modules(source) if any(m == i or m.startswith(i + ".") for i in IMPURE)}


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


def test_deploy_imports_no_node():
    """The in-process runner, the bench and the launcher fly the services' cores through their specs."""
    bad = [f"{p.relative_to(ROOT)} imports {', '.join(sorted(node_imports(p.read_text(encoding='utf-8'))))}"
           for p in sorted((ROOT / "deploy").rglob("*.py")) if node_imports(p.read_text(encoding="utf-8"))]
    assert bad == []


def test_cores_are_pure():
    cores = sorted([*(ROOT / "services").rglob("core.py"), *(ROOT / "sim_bridge").rglob("core.py")])
    assert len(cores) >= 6
    bad = [f"{p.relative_to(ROOT)} imports {', '.join(sorted(impure_imports(p.read_text(encoding='utf-8'))))}"
           for p in cores if impure_imports(p.read_text(encoding="utf-8"))]
    assert bad == []


def test_purity_checkers_can_fail():
    assert node_imports("from services.controller.node import Controller\n") == {
        "services.controller.node", "services.controller.node.Controller"}
    assert node_imports("from services.controller import node\n") == {"services.controller.node"}
    assert node_imports("from services.controller.spec import build\n") == set()
    assert impure_imports("import time\nfrom bus_schema.runtime import Node\nimport zenoh.handlers\n") == {
        "time", "bus_schema.runtime", "bus_schema.runtime.Node", "zenoh.handlers"}


def test_deploy_is_split_by_job_into_files_a_reader_can_hold():
    """No module of deploy/ over 400 lines, the scenario loader under 350; the command line only parses and
    dispatches (its commands live in deploy/commands/)."""
    sizes = {p.relative_to(ROOT).as_posix(): len(p.read_text(encoding="utf-8").splitlines())
             for p in (ROOT / "deploy").rglob("*.py")}
    assert {p: n for p, n in sizes.items() if n > 400} == {}
    assert sizes["deploy/scenario/load.py"] < 350
    cli = imported_modules((ROOT / "deploy" / "cli.py").read_text(encoding="utf-8"))
    assert {m.split(".")[1] for m in cli if m.startswith("deploy.")} <= {"commands", "scenario"}
