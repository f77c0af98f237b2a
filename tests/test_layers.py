"""Imports only go downward: every module of the four packages has a place in LAYERS, bottom first,
and each of its imports (at the top or inside a function) names a module placed below it. That
rules out cycles between modules, and so between packages' layers: the runtime and the contract at
the bottom, the nodes on the runtime alone, the torch trainer above, the tools and the CLI on top."""

from __future__ import annotations

import ast
from pathlib import Path

from tests.helpers import ROOT

LAYERS = [
    # torch-free: what a robot runs
    "export.contract", "dmgdp_core.config", "dmgdp_core.scores", "dmgdp_core.goals", "export.runtime", "dmgdp_core.rollout",
    "dmgdp_ros.observations", "dmgdp_ros.safety", "dmgdp_ros.sources", "dmgdp_core.processes", "dmgdp_core.dds",
    "dmgdp_core.data", "dmgdp_core.transition_msg",
    # the nodes: the runtime and what nodes need
    "dmgdp_ros.robot", "dmgdp_ros.policy_node", "sim_bridge.bridge_node",
    # the trainer (torch)
    "dmgdp_core.native", "dmgdp_core.losses", "dmgdp_core.replay", "dmgdp_core.schedule", "dmgdp_core.networks",
    "dmgdp_core.policies", "dmgdp_core.agent", "dmgdp_core.checkpoint", "dmgdp_core.plots", "dmgdp_core.evaluate",
    "dmgdp_core.train", "export.ood_calibration", "export.onnx_export", "export.quantize",
    # tools
    "dmgdp_core.bench", "dmgdp_core.bench_inference", "dmgdp_core.collect", "dmgdp_core.ood", "dmgdp_core.toy",
    "dmgdp_core.sweep", "dmgdp_core.report", "dmgdp_core.bench_ros", "dmgdp_core.bench_fleet", "dmgdp_core.bag", "dmgdp_core.closed_loop",
    "dmgdp_core.cli",
]
PACKAGES = ("dmgdp_core", "export", "dmgdp_ros", "sim_bridge")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] in ("dmgdp_ros", "sim_bridge"):
        parts = parts[1:]  # the ament layout: dmgdp_ros/dmgdp_ros/x.py is dmgdp_ros.x
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        source = ROOT / package / package if package in ("dmgdp_ros", "sim_bridge") else ROOT / package
        for path in source.rglob("*.py"):
            name = _module_name(path)
            if name not in PACKAGES:  # the packages' empty __init__ files
                found[name] = path
    return found


def _imports(name: str, path: Path) -> set[str]:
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
            out.update(f"{base}.{alias.name}" if f"{base}.{alias.name}" in LAYERS else base for alias in node.names)
    return {m for m in out if m.split(".")[0] in PACKAGES}


def test_every_module_has_a_layer():
    assert sorted(set(_modules()) - set(LAYERS)) == [], "place new modules in LAYERS"
    assert sorted(set(LAYERS) - set(_modules())) == [], "LAYERS names modules that no longer exist"


def test_imports_only_go_downward():
    rank = {name: i for i, name in enumerate(LAYERS)}
    upward = []
    for name, path in _modules().items():
        for target in _imports(name, path):
            target = next((m for m in sorted(rank, key=len, reverse=True) if target == m or target.startswith(m + ".")),
                          target)
            if target in PACKAGES:
                continue  # `import export` for `from export import contract` style is resolved above
            if target not in rank or rank[target] >= rank[name]:
                upward.append(f"{name} imports {target}")
    assert not upward, upward


def test_no_unused_imports_or_undefined_names():
    import subprocess
    import sys

    folders = ["dmgdp_core", "export", "dmgdp_ros/dmgdp_ros", "sim_bridge/sim_bridge", "tests"]
    proc = subprocess.run([sys.executable, "-m", "pyflakes", *folders], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
