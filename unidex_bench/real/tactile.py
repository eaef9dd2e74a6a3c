"""Tactile calibration and the four contact bits on hardware (paper Sec. "A Four-Bit Tactile Interface").

As the paper states: per sensor, a constant 1.0 N is applied for 10 s and the mean raw output is that
sensor's threshold; a finger's bit is 1 when any of its sensors exceeds its own threshold. The routine
also records each sensor's unloaded baseline and noise and refuses a calibration whose threshold is not
clearly above the baseline (a sensor that was not loaded, or is dead). Calibrations are JSON files with
their date and sensor ids, and a calibration made for other sensors is refused at load.
"""

from __future__ import annotations

import datetime
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from unidex_bench.paths import atomic_write_text
from unidex_bench.real.drivers import DeviceError, TactileDriver

NUM_FINGERS = 4  # thumb, index, middle, ring: the order of the contact bits
CALIBRATION_FORCE_N = 1.0
CALIBRATION_SECONDS = 10.0


class CalibrationError(ValueError):
    """A calibration that must not be used: a threshold not clearly above the unloaded baseline, or a file
    made for other sensors."""


@dataclass
class TactileCalibration:
    sensor_ids: list[str]
    sensor_fingers: list[int]
    thresholds: list[float]  # mean raw count under the calibration force
    baselines: list[float]  # mean raw count unloaded
    noise: list[float]  # standard deviation of the unloaded count
    force_n: float = CALIBRATION_FORCE_N
    seconds: float = CALIBRATION_SECONDS
    samples: list[int] = field(default_factory=list)  # loaded samples per sensor
    date: str = ""
    rig: str = ""

    def __post_init__(self):
        n = len(self.sensor_ids)
        for name in ("sensor_fingers", "thresholds", "baselines", "noise"):
            if len(getattr(self, name)) != n:
                raise CalibrationError(f"tactile calibration: {name} has {len(getattr(self, name))} entries for "
                                       f"{n} sensors")
        bad = [f for f in self.sensor_fingers if f not in range(NUM_FINGERS)]
        if bad:
            raise CalibrationError(f"tactile calibration: finger indices must be 0..3 (thumb, index, middle, ring), got {bad}")
        self._thresholds = np.asarray(self.thresholds, dtype=np.float64)
        self._fingers = np.asarray(self.sensor_fingers)

    def bits(self, counts: np.ndarray) -> np.ndarray:
        """(4,) float bits: finger j is 1 when any of its sensors exceeds its own threshold."""
        counts = np.asarray(counts, dtype=np.float64).reshape(-1)
        if counts.shape[0] != len(self.sensor_ids):
            raise DeviceError(f"tactile frame has {counts.shape[0]} sensors; the calibration has {len(self.sensor_ids)}")
        above = counts > self._thresholds
        out = np.zeros(NUM_FINGERS, dtype=np.float32)
        np.maximum.at(out, self._fingers, above.astype(np.float32))
        return out

    def check_sensors(self, tactile: TactileDriver) -> None:
        """Refuse a calibration made for other sensors than the connected ones."""
        if list(tactile.sensor_ids) != list(self.sensor_ids) or list(tactile.sensor_fingers) != list(self.sensor_fingers):
            raise CalibrationError(
                f"the tactile calibration is for sensors {self.sensor_ids} (fingers {self.sensor_fingers}); the "
                f"connected array has {list(tactile.sensor_ids)} (fingers {list(tactile.sensor_fingers)}): "
                "recalibrate with `unidex-bench hardware calibrate`")

    def save(self, path: Path) -> Path:
        d = {k: v for k, v in asdict(self).items() if not k.startswith("_")}
        atomic_write_text(Path(path), json.dumps(d, indent=1))
        return Path(path)

    @classmethod
    def load(cls, path: Path) -> "TactileCalibration":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no tactile calibration {path}: run `unidex-bench hardware calibrate` first")
        return cls(**json.loads(path.read_text()))


def _sample(tactile: TactileDriver, clock, seconds: float, rate_hz: float) -> np.ndarray:
    """(T, S) counts read every 1/rate_hz s for ``seconds``; a sample repeated (the same timestamp) is
    kept once."""
    out, last = [], None
    end = clock.now() + seconds
    while clock.now() < end:
        frame = tactile.read()
        if frame.timestamp != last:
            out.append(np.asarray(frame.counts, dtype=np.float64))
            last = frame.timestamp
        clock.sleep(1.0 / rate_hz)
    if not out:
        raise DeviceError("the tactile array delivered no samples during calibration")
    return np.stack(out)


def calibrate(tactile: TactileDriver, clock, prompt: Callable[[str], object], seconds: float = CALIBRATION_SECONDS,
              baseline_seconds: float = 3.0, rate_hz: float = 50.0, min_sigma: float = 6.0, min_margin: float = 20.0,
              rig: str = "", progress: Callable[[str], None] = print) -> TactileCalibration:
    """Calibrate every sensor of ``tactile``.

    Unloaded first (baseline mean and noise per sensor over ``baseline_seconds``), then per sensor: the
    operator is prompted to apply 1.0 N and keep it for ``seconds``; the mean count is the threshold.
    A threshold must exceed the baseline by ``min_sigma`` noise standard deviations and ``min_margin``
    counts, or the calibration is refused with the sensors named."""
    prompt("Unload every fingertip (nothing touching the sensors), then press Enter")
    unloaded = _sample(tactile, clock, baseline_seconds, rate_hz)
    baselines, noise = unloaded.mean(0), unloaded.std(0)
    thresholds, samples = [], []
    for i, (sid, finger) in enumerate(zip(tactile.sensor_ids, tactile.sensor_fingers)):
        prompt(f"Apply a constant {CALIBRATION_FORCE_N:.1f} N to sensor {sid} (finger {finger}) and keep it for "
               f"{seconds:g} s; press Enter to start")
        loaded = _sample(tactile, clock, seconds, rate_hz)[:, i]
        thresholds.append(float(loaded.mean()))
        samples.append(int(len(loaded)))
        progress(f"sensor {sid}: baseline {baselines[i]:.1f} +- {noise[i]:.1f}, threshold {thresholds[-1]:.1f}")
        prompt(f"Release sensor {sid}, then press Enter")
    weak = [f"{sid} (threshold {t:.1f}, baseline {b:.1f} +- {s:.1f})"
            for sid, t, b, s in zip(tactile.sensor_ids, thresholds, baselines, noise)
            if t - b < max(min_sigma * s, min_margin)]
    if weak:
        raise CalibrationError(
            f"refusing the calibration: the loaded output is not clearly above the unloaded baseline for "
            f"{', '.join(weak)}. Check that the 1.0 N load sits on the sensor and that the sensor works, then recalibrate")
    return TactileCalibration(
        sensor_ids=list(tactile.sensor_ids), sensor_fingers=[int(f) for f in tactile.sensor_fingers],
        thresholds=thresholds, baselines=baselines.tolist(), noise=noise.tolist(), seconds=seconds, samples=samples,
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), rig=rig)
