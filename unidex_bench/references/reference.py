"""The HOI reference: per 20 Hz control step, the human wrist pose, the four human fingertips and the
object pose, plus the mapped robot wrist target and wrist-frame fingertip targets (paper: tau_hat_t).

Stored as ``<name>.npz`` (arrays) + ``<name>.json`` (object id, source, provenance), validated on load.
All poses are in the task's world (table) frame; quaternions are (w, x, y, z).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from unidex_bench.paths import atomic_write, atomic_write_text
from unidex_bench.utils.rotations import matrix_to_rotation_6d, quaternion_to_matrix

CONTROL_HZ = 20
FORMAT_VERSION = 1
ARRAYS = {  # name: trailing shape
    "human_wrist": (7,),
    "human_tips": (4, 3),
    "object_pose": (7,),
    "robot_wrist_pos": (3,),
    "robot_wrist_quat": (4,),
    "robot_tips_rel": (4, 3),
}


class ReferenceFormatError(ValueError):
    """A reference file is missing, malformed or inconsistent; the message names the file and key."""


@dataclass
class HOIReference:
    object_id: str
    source: str  # "dexycb" or "synthesized"
    human_wrist: np.ndarray  # (T, 7) position + quaternion of the human wrist frame
    human_tips: np.ndarray  # (T, 4, 3) thumb, index, middle, ring tips, world frame
    object_pose: np.ndarray  # (T, 7)
    robot_wrist_pos: np.ndarray  # (T, 3) mapped robot wrist target
    robot_wrist_quat: np.ndarray  # (T, 4)
    robot_tips_rel: np.ndarray  # (T, 4, 3) robot fingertip targets in the robot wrist frame
    provenance: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.object_pose)

    def robot_actions(self) -> torch.Tensor:
        """(T, 21) pd_wrist_fingertip_target actions: the mapped reference as the robot's action."""
        R = quaternion_to_matrix(torch.as_tensor(self.robot_wrist_quat, dtype=torch.float32))
        return torch.cat(
            [torch.as_tensor(self.robot_wrist_pos, dtype=torch.float32), matrix_to_rotation_6d(R),
             torch.as_tensor(self.robot_tips_rel, dtype=torch.float32).reshape(len(self), 12)],
            dim=-1,
        )

    def validate(self, where: str = "reference") -> None:
        T = len(self.object_pose)
        if T < 2:
            raise ReferenceFormatError(f"{where}: 'object_pose' has {T} steps; a reference needs at least 2")
        for name, shape in ARRAYS.items():
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.shape != (T, *shape):
                got = getattr(arr, "shape", type(arr).__name__)
                raise ReferenceFormatError(f"{where}: key {name!r} has shape {got}; expected {(T, *shape)}")
            if not np.isfinite(arr).all():
                raise ReferenceFormatError(f"{where}: key {name!r} contains NaN or inf")
        for name in ("human_wrist", "object_pose"):
            norms = np.linalg.norm(getattr(self, name)[:, 3:], axis=-1)
            if np.abs(norms - 1).max() > 1e-3:
                raise ReferenceFormatError(f"{where}: key {name!r} has quaternions that are not unit length")
        if np.abs(np.linalg.norm(self.robot_wrist_quat, axis=-1) - 1).max() > 1e-3:
            raise ReferenceFormatError(f"{where}: key 'robot_wrist_quat' has quaternions that are not unit length")
        if self.source not in ("dexycb", "synthesized"):
            raise ReferenceFormatError(f"{where}: key 'source' is {self.source!r}; expected 'dexycb' or 'synthesized'")

    def save(self, path: str | Path) -> Path:
        """Write ``path``.npz and ``path``.json (each through a temporary file and a rename)."""
        self.validate()
        path = Path(path).with_suffix("")
        arrays = {k: getattr(self, k).astype(np.float32) for k in ARRAYS}

        def write_npz(tmp: str) -> None:
            with open(tmp, "wb") as f:  # a file object: numpy would append ".npz" to a temporary name
                np.savez_compressed(f, **arrays)

        atomic_write(path.with_suffix(".npz"), write_npz)
        meta = dict(format_version=FORMAT_VERSION, object_id=self.object_id, source=self.source,
                    control_hz=CONTROL_HZ, num_steps=len(self), provenance=self.provenance)
        atomic_write_text(path.with_suffix(".json"), json.dumps(meta, indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "HOIReference":
        path = Path(path).with_suffix("")
        npz, js = path.with_suffix(".npz"), path.with_suffix(".json")
        for f in (npz, js):
            if not f.is_file():
                raise ReferenceFormatError(f"{f}: file not found (a reference is a .npz and a .json of one name)")
        try:
            meta = json.loads(js.read_text())
        except json.JSONDecodeError as e:
            raise ReferenceFormatError(f"{js}: not valid JSON ({e})") from None
        if not isinstance(meta, dict):
            raise ReferenceFormatError(f"{js}: expected a JSON object, got {type(meta).__name__}")
        for key in ("object_id", "source", "control_hz"):
            if key not in meta:
                raise ReferenceFormatError(f"{js}: missing key {key!r}")
        if meta["control_hz"] != CONTROL_HZ:
            raise ReferenceFormatError(f"{js}: key 'control_hz' is {meta['control_hz']}; references are {CONTROL_HZ} Hz")
        try:
            with np.load(npz) as data:
                missing = [k for k in ARRAYS if k not in data]
                if missing:
                    raise ReferenceFormatError(f"{npz}: missing key(s) {missing}")
                arrays = {k: data[k].astype(np.float64) for k in ARRAYS}
        except ReferenceFormatError:
            raise
        except Exception as e:  # a truncated or foreign file: zipfile.BadZipFile, ValueError, OSError, EOFError
            raise ReferenceFormatError(f"{npz}: not a readable .npz archive ({type(e).__name__}: {e}); "
                                       "write it again with HOIReference.save") from None
        ref = cls(object_id=meta["object_id"], source=meta["source"], provenance=meta.get("provenance", {}), **arrays)
        ref.validate(where=str(npz))
        return ref
