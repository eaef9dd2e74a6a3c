"""What every hardware driver shares: the joint names, how a missing library is reported, checked
inputs, and the mapping of a device's clock onto the loop's."""

from __future__ import annotations

import importlib

import numpy as np

from unidex_bench.real.drivers import DeviceError

PANDA_JOINT_NAMES = [f"panda_joint{i}" for i in range(1, 8)]
# allegro_hand_ros's order: index 0-3, middle 4-7, ring 8-11, thumb 12-15 (also the twin's).
ALLEGRO_JOINT_NAMES = [f"joint_{i}.0" for i in range(16)]

REAL_EXTRA = "pip install 'unidex-bench[real]'"
DOCS = "docs/real_robot_drivers.md"


def import_library(module: str, install: str, in_extra: bool = True):
    """Import ``module`` for a driver, or raise a DeviceError saying how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        extra = (f"or every real-robot driver with `{REAL_EXTRA}`" if in_extra else
                 f"it is not in `{REAL_EXTRA}`, which installs panda-python for a Panda")
        raise DeviceError(
            f"the Python module {module!r} is not available ({e}): install it with `{install}` ({extra}); see {DOCS}"
        ) from e


def checked_vector(q, n: int, what: str) -> np.ndarray:
    """``q`` as a float64 vector of length ``n``, or a DeviceError naming what is wrong with it."""
    try:
        v = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DeviceError(f"{what} must be {n} numbers, got {q!r}") from e
    if v.shape != (n,):
        raise DeviceError(f"{what} must have shape ({n},), got {v.shape}")
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        raise DeviceError(f"{what} has non-finite values at joints {bad.tolist()}: {v.tolist()}")
    return v


class DeviceClock:
    """Maps a device's clock (seconds) onto ``time.monotonic()``, from samples stamped by both.

    The offset kept is the smallest (arrival - device time) seen: the one with the least delivery delay,
    so a sample's mapped time is never later than its arrival and a device clock that stops (a frozen
    state stream) makes its samples age. The kept offset may grow by ``drift`` (s/s, 100 ppm) with the
    host's time, so a device clock a little slower than the host's is followed instead of ageing its
    samples by hours; a device clock that jumps back by more than a second (a counter that wrapped)
    starts the mapping again. The smallest delivery delay itself is not seen: a sample is at least that
    much older than it looks."""

    def __init__(self, drift: float = 1e-4):
        self.drift = float(drift)
        self.reset()

    def reset(self) -> None:
        self.offset: float | None = None
        self._since = self._last_device = 0.0

    def to_monotonic(self, device_time: float, arrival: float) -> float:
        candidate = arrival - device_time
        if self.offset is None or device_time < self._last_device - 1.0:
            self.offset = candidate
        else:
            self.offset = min(candidate, self.offset + self.drift * max(0.0, arrival - self._since))
        self._since, self._last_device = arrival, device_time
        return device_time + self.offset


def checked_speed(max_speed) -> float:
    try:
        speed = float(max_speed)
    except (TypeError, ValueError):
        speed = float("nan")
    if not np.isfinite(speed) or speed <= 0:
        raise DeviceError(f"max_speed must be a positive number of rad/s, got {max_speed!r}")
    return speed
