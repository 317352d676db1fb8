"""The layers of docs/design.md: the paper's math, then ``sim``, then ``ui``; ``tools`` only for the command line.

Every import statement of the package is read from its source (function-level ones and ``TYPE_CHECKING``
blocks too), so a lazy import cannot slip past. Then the core is imported and run with viser blocked.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "hybridviz"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str, path: Path) -> set[str]:
    """Return the modules (of this package, or viser) that the file at `path` imports anywhere."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            # `from hybridviz.sim import plant` imports the module hybridviz.sim.plant
            out.update(f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in MODULES)
    return {m for m in out if (m in MODULES and m != name) or m == "viser" or m.startswith("viser.")}


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def layer_of(module: str) -> str:
    """Return the layer of a module: math, sim, ui, tools or cli (viser is its own)."""
    if module == "viser" or module.startswith("viser."):
        return "viser"
    parts = module.split(".")
    if module == "hybridviz.cli":
        return "cli"
    if len(parts) > 2 or (len(parts) == 2 and parts[1] in ("sim", "ui", "tools")):
        return parts[1]
    return "math"


FORBIDDEN = {
    "math": {"sim", "ui", "tools", "cli", "viser"},
    "sim": {"ui", "tools", "cli", "viser"},
    "ui": {"tools", "cli"},
    "tools": {"cli"},
    "cli": set(),
}


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """Return one line per import that breaks a layer, and one per import cycle."""
    out = [f"{a} ({layer_of(a)}) imports {b} ({layer_of(b)})"
           for a, targets in sorted(graph.items()) for b in sorted(targets)
           if layer_of(b) in FORBIDDEN[layer_of(a)]]
    # a cycle: a module that reaches itself (packages' __init__ are not edges of their children here)
    for start in sorted(graph):
        seen, stack = set(), [start]
        while stack:
            for nxt in graph.get(stack.pop(), ()):
                if nxt == start:
                    out.append(f"import cycle through {start}")
                    stack.clear()
                    break
                if nxt not in seen:
                    seen.add(nxt)
                    stack.append(nxt)
    return out


def test_the_package_keeps_its_layers_and_has_no_import_cycle():
    assert {"math", "sim", "ui", "tools", "cli"} == {layer_of(m) for m in MODULES}
    assert layer_violations(GRAPH) == []


def test_the_layer_check_catches_a_broken_layer_and_a_cycle():
    broken = {name: set(targets) for name, targets in GRAPH.items()}
    broken["hybridviz.analysis"].add("hybridviz.sim.plant")  # the math reaching into the simulation
    broken["hybridviz.sim.plant"].add("hybridviz.tools.bench")  # sim importing a tool
    broken["hybridviz.ui.drawing"].add("hybridviz.ui.session")  # session imports drawing: a circle
    found = layer_violations(broken)
    assert "hybridviz.analysis (math) imports hybridviz.sim.plant (sim)" in found
    assert "hybridviz.sim.plant (sim) imports hybridviz.tools.bench (tools)" in found
    assert "import cycle through hybridviz.ui.drawing" in found


BLOCKER = """
import sys

class BlockViser:
    def find_spec(self, name, path=None, target=None):
        if name == "viser" or name.startswith("viser.") or name.startswith("hybridviz.ui"):
            raise ImportError(f"the core imported {name}")
        return None

sys.meta_path.insert(0, BlockViser())
import importlib
for module in sys.argv[1:]:
    importlib.import_module(module)
from hybridviz.analysis import Settings, analyze
from hybridviz.mechanism import Mechanism
from hybridviz.scene import load_scene
from hybridviz import snapshot
scene = load_scene("jig_hand")
m = Mechanism(scene)
snapshot.dumps(m, analyze(m, m.q_start, scene.dr, Settings.from_scene(scene)))
assert not any(n == "viser" or n.startswith("viser.") for n in sys.modules)
"""
CORE = tuple(m for m in MODULES if layer_of(m) in ("math", "sim"))


def test_the_core_imports_and_runs_with_viser_blocked():
    assert {"hybridviz.analysis", "hybridviz.sim.plant", "hybridviz.sim.control"} <= set(CORE)
    result = subprocess.run([sys.executable, "-c", BLOCKER, *CORE], cwd=ROOT, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr


def test_the_blocker_really_blocks_viser():
    result = subprocess.run([sys.executable, "-c", BLOCKER, "hybridviz.ui.session"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "imported" in result.stderr
