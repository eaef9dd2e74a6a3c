"""The package's layers (setup.cfg's import-linter contract): lower layers never import higher ones."""

import subprocess
import sys
from pathlib import Path


def test_import_layers_are_kept():
    root = Path(__file__).resolve().parent.parent
    lint = Path(sys.executable).with_name("lint-imports")
    out = subprocess.run([str(lint), "--config", str(root / "setup.cfg")], cwd=root, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]


def test_state_observations_never_import_open3d():
    """A machine brought up with a few wheels for state-only (GPU) runs needs no Open3D: only the
    visuotactile point cloud's ray caster imports it."""
    code = ("import sys, gymnasium as gym, unidex_bench\n"
            "env = gym.make('UniDexGraspLift-v1', object_ids=['005_tomato_soup_can'], obs_mode='state')\n"
            "env.reset(seed=0)\nenv.step(env.action_space.sample())\n"
            "assert 'open3d' not in sys.modules, 'open3d was imported'\n")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
