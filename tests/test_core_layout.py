"""Packaging invariants: one import namespace, and a daemon path that never needs torch."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TORCH_FREE = ["prosip", "daemon", "drivers", "calibration", "motion", "clients"]


def test_runtime_folders_do_not_import_torch():
    offenders = []
    for folder in TORCH_FREE:
        for path in (REPO / folder).rglob("*.py"):
            tree = ast.parse(path.read_text(), filename=str(path))
            for node in ast.walk(tree):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module:
                    names = [node.module]
                if any(n == "torch" or n.startswith("torch.") for n in names):
                    offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not offenders, f"torch imported on the runtime path: {offenders}"


def test_daemon_modules_import_with_torch_blocked():
    """Import every runtime module in a fresh interpreter where `import torch` fails."""
    code = (
        "import sys, importlib, pkgutil\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch' or name.startswith('torch.'):\n"
        "            raise ImportError('torch blocked')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import prosip\n"
        "for pkg in ['prosip.drivers', 'prosip.calibration', 'prosip.daemon']:\n"
        "    mod = importlib.import_module(pkg)\n"
        "    for info in pkgutil.iter_modules(mod.__path__):\n"
        "        importlib.import_module(pkg + '.' + info.name)\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]


def test_no_generic_top_level_modules_installed():
    import importlib.util

    for generic in ["daemon", "models", "drivers", "tools", "calibration", "motion", "clients", "evaluation"]:
        spec = importlib.util.find_spec(generic)
        origin = getattr(spec, "origin", None) or ""
        # Running from the repository root puts the folders on sys.path; they must not come from site-packages.
        assert spec is None or "site-packages" not in origin, f"{generic} installed as a top-level module"
    import prosip.daemon

    assert Path(prosip.daemon.__file__).parent.name == "daemon"
