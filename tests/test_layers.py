"""Packages are the layers, and imports only go downward: one rule per package says which of the
project's packages it may import (at the top or inside a function), no two modules import each other
even through others, and the nodes load neither torch nor the learner."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import ROOT
from tests.ros_helpers import torch_blocker

# Bottom first. Each package may import itself and the packages named beside it, nothing else.
RULES = {
    "dmgdp_runtime": set(),  # what a robot installs: numpy, onnxruntime; gymnasium and rclpy where it runs them
    "dmgdp_ros": {"dmgdp_runtime"},  # the nodes: the runtime alone
    "sim_bridge": {"dmgdp_runtime"},
    "dmgdp_core": {"dmgdp_runtime"},  # the learner (torch)
    "export": {"dmgdp_runtime", "dmgdp_core"},  # build-time tools over checkpoints
    "dmgdp_tools": {"dmgdp_runtime", "dmgdp_core", "export"},  # the `dmgdp` command
}
AMENT = ("dmgdp_ros", "sim_bridge")  # dmgdp_ros/dmgdp_ros/x.py is the module dmgdp_ros.x
NODE_MODULES = ["dmgdp_ros.policy_node", "dmgdp_ros.robot", "sim_bridge.bridge_node"]


def _modules() -> dict[str, Path]:
    found = {}
    for package in RULES:
        source = ROOT / package / package if package in AMENT else ROOT / package
        for path in source.rglob("*.py"):
            parts = list(path.relative_to(source.parent).with_suffix("").parts)
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The project's modules that `name` imports, as full names (a package where no module is named)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            # `from . import losses` names the module dmgdp_core.losses
            out.update(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names)
    return {m for m in out if m.split(".")[0] in RULES}


def test_no_package_imports_upward():
    modules = _modules()
    upward = [f"{name} imports {target}" for name, path in modules.items()
              for target in _imports(name, path, set(modules))
              if target.split(".")[0] not in RULES[name.split(".")[0]] | {name.split(".")[0]}]
    assert not upward, upward


def test_no_import_cycles_between_modules():
    modules = _modules()
    graph = {name: {t for t in _imports(name, path, set(modules)) if t in modules and t != name}
             for name, path in modules.items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(node, path):
        state[node] = 1
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                pytest.fail("import cycle: " + " -> ".join(path[path.index(nxt):] + [nxt]))
            if nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


def test_the_rules_name_every_package_of_the_install():
    """A new top-level package needs a rule before it can hide an upward import."""
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")} | {p.parent.parent.name for p in ROOT.glob("*/*/__init__.py")
                                                                    if p.parent.parent.name == p.parent.name}
    assert packages - {"tests"} == set(RULES)


@pytest.mark.parametrize("module", NODE_MODULES)
def test_a_node_module_loads_neither_torch_nor_the_learner(module, tmp_path):
    """Imported with torch unimportable, a node module holds no torch, learner, exporter or tool module."""
    blocker = torch_blocker(tmp_path / "no_torch")
    probe = (f"import sys, {module}\n"
             "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'dmgdp_core', 'export', 'dmgdp_tools'))\n"
             "print(bad)\n")
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, timeout=120,
                          env={**os.environ, "PYTHONPATH": f"{blocker}:{ROOT}:{ROOT / 'dmgdp_ros'}:{ROOT / 'sim_bridge'}"})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]", proc.stdout


def test_no_unused_imports_or_undefined_names():
    folders = [*RULES, "tests"]
    folders = [f"{f}/{f}" if f in AMENT else f for f in folders]
    proc = subprocess.run([sys.executable, "-m", "pyflakes", *folders], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
