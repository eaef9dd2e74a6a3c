"""The package's layers (setup.cfg's import-linter contract): lower layers never import higher ones."""

import subprocess
import sys
from pathlib import Path


def test_import_layers_are_kept():
    root = Path(__file__).resolve().parent.parent
    lint = Path(sys.executable).with_name("lint-imports")
    out = subprocess.run([str(lint), "--config", str(root / "setup.cfg")], cwd=root, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
