"""Rig files: which drivers a robot uses, with their arguments and calibration files (JSON).

    {
      "name": "lab-panda-1",
      "arm": {"type": "panda_py", "hostname": "172.16.0.2"},
      "hand": {"type": "allegro_ros", "topic_prefix": "/allegroHand_0"},
      "camera": {"type": "realsense", "serial": "f0123456"},
      "tactile": {"type": "serial_tactile", "port": "/dev/ttyACM0", "sensor_ids": [...], "sensor_fingers": [...]},
      "camera_calibration": "camera_calibration.json",
      "tactile_calibration": "tactile_calibration.json"
    }

Relative calibration paths are relative to the rig file. ``docs/real_robot_drivers.md`` lists each
driver's arguments; the digital twin needs no rig file (``--twin``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from unidex_bench.real.drivers import CameraCalibration, Rig

DEVICES = ("arm", "hand", "camera", "tactile")


@dataclass
class RigFile:
    path: Path
    spec: dict

    @classmethod
    def load(cls, path: Path) -> "RigFile":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no rig file {path}: write one (see docs/real_robot_drivers.md) or use --twin")
        try:
            spec = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"rig file {path} is not valid JSON: {e}") from None
        missing = [d for d in DEVICES + ("camera_calibration",) if d not in spec]
        if missing:
            raise ValueError(f"rig file {path} lacks {missing}; it needs {list(DEVICES)} driver entries and a "
                             "camera_calibration file")
        return cls(path, spec)

    @property
    def name(self) -> str:
        return str(self.spec.get("name", self.path.stem))

    def file(self, key: str) -> Path | None:
        value = self.spec.get(key)
        if value is None:
            return None
        p = Path(value)
        return p if p.is_absolute() else self.path.parent / p

    def build(self) -> Rig:
        """The rig's drivers (not connected yet) and its camera calibration."""
        from unidex_bench.real.hardware import build_driver

        drivers = {d: build_driver(self.spec[d]) for d in DEVICES}
        return Rig(camera_calibration=CameraCalibration.load(self.file("camera_calibration")),
                   extra=dict(rig_file=str(self.path), name=self.name,
                              tactile_calibration=self.file("tactile_calibration")), **drivers)
