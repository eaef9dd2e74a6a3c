"""Driver interfaces of the real rig: arm, hand, depth camera and tactile array.

Modelled on LeRobot's ``Robot``: every device has ``connect()`` / ``disconnect()``, ``is_connected``,
typed ``features`` (name -> shape and dtype of what it reports) and, where it needs one, a calibration
file. Hardware implementations live in ``hardware/``, the digital twin's in ``twin.py``; the deployment
loop sees only these interfaces, so both run the same loop code.

Timestamps are seconds on the loop's clock (``clock.py``): the wall clock on hardware, the twin's
virtual clock in tests. Joint vectors are in the order of the driver's ``joint_names``.
"""

from __future__ import annotations

import abc
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from unidex_bench.paths import atomic_write_text

TACTILE_MAX_COUNT = 8192  # the barometric sensors' raw output range is 0..8192 (paper Sec. "Tactile")


class DeviceError(ConnectionError):
    """A device is missing (or its library is), not connected, or reported something the loop cannot use.
    A ConnectionError, so the command line reports it as one line that names the device and the fix."""


@dataclass(frozen=True)
class JointState:
    position: np.ndarray  # (J,) rad
    velocity: np.ndarray  # (J,) rad/s
    timestamp: float


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in the OpenCV convention (x right, y down, z forward; pixel centres at integers)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class DepthFrame:
    """One depth image in the camera's raw format: ``depth * depth_scale`` is metres along the optical
    axis; 0 means no return."""

    depth: np.ndarray  # (H, W) uint16 (z16) or float32
    depth_scale: float
    timestamp: float  # when the camera captured it, on the loop's clock (not when it reached the process)
    intrinsics: CameraIntrinsics
    arrival: float | None = None  # when it reached the process, where that differs from ``timestamp``
    timestamp_domain: str = ""  # the device clock ``timestamp`` was converted from, where there is one

    def metres(self) -> np.ndarray:
        return self.depth.astype(np.float32) * np.float32(self.depth_scale)


@dataclass(frozen=True)
class TactileFrame:
    counts: np.ndarray  # (S,) raw counts in 0..TACTILE_MAX_COUNT
    timestamp: float


class Device(abc.ABC):
    """What every device of the rig has (LeRobot's ``Robot`` surface)."""

    name: str = "device"

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def disconnect(self) -> None: ...

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool: ...

    @property
    def features(self) -> dict[str, tuple]:
        """Name -> (shape, dtype) of what the device reports."""
        return {}

    def _require_connected(self) -> None:
        if not self.is_connected:
            raise DeviceError(f"{self.name} is not connected: call connect() first")

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.disconnect()


class JointDevice(Device):
    """An arm or a hand: joint states in, joint position targets out."""

    joint_names: list[str] = []

    @property
    def features(self) -> dict[str, tuple]:
        j = len(self.joint_names)
        return {"position": ((j,), "float64"), "velocity": ((j,), "float64"), "target": ((j,), "float64")}

    @abc.abstractmethod
    def get_state(self) -> JointState: ...

    @abc.abstractmethod
    def send_target(self, q: np.ndarray) -> None:
        """Stream one joint position target (the loop calls this at 20 Hz; it must not block)."""

    def send_plan(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        """Stream one tick's shaped targets: ``positions``/``velocities`` (substeps, joints), the loop's
        target shaper's substeps (the simulator's physics substeps). A driver that streams at the tick
        rate sends the last substep's position; the digital twin drives its simulation through every one."""
        self.send_target(np.asarray(positions)[-1])

    @abc.abstractmethod
    def move_to(self, q: np.ndarray, max_speed: float) -> None:
        """Move slowly to ``q`` (blocking), no joint faster than ``max_speed`` rad/s: resets only."""

    @abc.abstractmethod
    def hold(self) -> None:
        """Stop following streamed targets and hold (the safe state): the arm where it is, the hand at its
        last target, so that a grasped object is not let go."""


class ArmDriver(JointDevice):
    name = "arm"

    @abc.abstractmethod
    def recover(self) -> None:
        """Clear a reflex or error state after a stop, so that the arm accepts commands again."""


class HandDriver(JointDevice):
    name = "hand"


class DepthCameraDriver(Device):
    name = "camera"

    @property
    @abc.abstractmethod
    def intrinsics(self) -> CameraIntrinsics: ...

    @abc.abstractmethod
    def latest(self) -> DepthFrame:
        """The newest frame the camera has delivered (never blocks for a new one)."""

    @property
    def features(self) -> dict[str, tuple]:
        k = self.intrinsics
        return {"depth": ((k.height, k.width), "uint16")}


class TactileDriver(Device):
    name = "tactile"
    # Per sensor: its id and the finger it sits on (0 thumb, 1 index, 2 middle, 3 ring).
    sensor_ids: list[str] = []
    sensor_fingers: list[int] = []

    @abc.abstractmethod
    def read(self) -> TactileFrame:
        """The newest raw counts of every sensor (never blocks for a new sample)."""

    @property
    def features(self) -> dict[str, tuple]:
        return {"counts": ((len(self.sensor_ids),), "int32")}


# ---------------------------------------------------------------------------------------------- files
@dataclass
class CameraCalibration:
    """The camera's pose in the robot base frame (OpenCV optical frame), from a hand-eye calibration."""

    camera_to_base: list  # 4x4
    serial: str = ""
    date: str = ""
    method: str = ""

    def matrix(self) -> np.ndarray:
        T = np.asarray(self.camera_to_base, dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError("camera_to_base must be a 4x4 homogeneous transform (last row 0 0 0 1)")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise ValueError("camera_to_base's rotation is not orthonormal: check the calibration file")
        return T

    def save(self, path: Path) -> Path:
        atomic_write_text(Path(path), json.dumps(asdict(self), indent=1))
        return Path(path)

    @classmethod
    def load(cls, path: Path) -> "CameraCalibration":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no camera calibration {path}: run a hand-eye calibration and save "
                                    "camera_to_base (4x4, metres) there, or use the twin's (hardware check --twin)")
        cal = cls(**json.loads(path.read_text()))
        cal.matrix()
        return cal


@dataclass
class Rig:
    """The connected devices of one robot, with the camera's calibration."""

    arm: ArmDriver
    hand: HandDriver
    camera: DepthCameraDriver
    tactile: TactileDriver
    camera_calibration: CameraCalibration
    extra: dict = field(default_factory=dict)

    @property
    def devices(self) -> list[Device]:
        return [self.arm, self.hand, self.camera, self.tactile]

    def connect(self) -> None:
        for d in self.devices:
            if not d.is_connected:
                d.connect()

    def disconnect(self) -> None:
        for d in self.devices:
            try:
                if d.is_connected:
                    d.disconnect()
            except Exception:  # disconnect everything we can, even if one device misbehaves
                pass
