"""The layers of DESIGN.md: the core never imports viser (nor the UI)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# Every module of the package outside ui/, found on disk so a new core module is checked too.
CORE = tuple(sorted(f"hybridviz.{p.stem}" for p in (ROOT / "hybridviz").glob("*.py") if p.stem != "__init__"))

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


def test_the_core_imports_and_runs_with_viser_blocked():
    assert {"hybridviz.analysis", "hybridviz.sim", "hybridviz.control", "hybridviz.cli"} <= set(CORE)
    result = subprocess.run([sys.executable, "-c", BLOCKER, *CORE], cwd=ROOT, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr


def test_the_blocker_really_blocks_viser():
    result = subprocess.run([sys.executable, "-c", BLOCKER, "hybridviz.ui.session"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "imported" in result.stderr
