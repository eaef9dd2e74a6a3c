"""The fingertip tactile array read over a serial port."""

from __future__ import annotations

import threading
import time

import numpy as np

from unidex_bench.real.drivers import TACTILE_MAX_COUNT, DeviceError, TactileDriver, TactileFrame
from unidex_bench.real.hardware.common import import_library


def parse_tactile_line(line: bytes, num_sensors: int) -> np.ndarray | None:
    """One line of the tactile board, ``c0,c1,...\\n`` with raw counts in 0..TACTILE_MAX_COUNT.

    Returns an int32 array of ``num_sensors`` counts, or None for anything else (empty lines, text,
    signs, decimals, counts out of range, too few or too many values).
    """
    if num_sensors < 1:
        raise ValueError(f"num_sensors must be at least 1, got {num_sensors}")
    if isinstance(line, str):
        line = line.encode("ascii", "replace")
    fields = bytes(line).strip().split(b",")
    if len(fields) != num_sensors:
        return None
    counts = np.empty(num_sensors, dtype=np.int32)
    for i, field in enumerate(fields):
        field = field.strip()
        # bytes.isdigit is ASCII-only and rejects signs; int() alone would also take "+5" and "1_0".
        if not field.isdigit() or len(field) > 10:
            return None
        value = int(field)
        if value > TACTILE_MAX_COUNT:
            return None
        counts[i] = value
    return counts


class SerialTactileArray(TactileDriver):
    """Barometric fingertip sensors read by a microcontroller that streams them over a serial port.

    Install: ``pip install pyserial`` (3.5). Connect: the board's USB serial device, e.g.
    ``/dev/ttyACM0`` or a stable ``/dev/serial/by-id/...`` path; the user needs the ``dialout``
    group (``sudo usermod -aG dialout $USER``, then log in again) or a udev rule.

    Protocol: one ASCII line per sample, the raw counts (0..8192) of every sensor separated by
    commas, in the order of ``sensor_ids``; ``sensor_fingers`` gives each sensor's finger (0 thumb,
    1 index, 2 middle, 3 ring). A background thread reads everything the port holds at once
    (``in_waiting``; pyserial's ``readline`` reads one byte per call, so a backlog would be worked
    through line by line, each old line stamped as new) and keeps the newest complete line, stamped
    with the ``time.monotonic()`` of the read that brought it; older lines of the same read are
    counted in ``superseded_lines``, malformed ones (including wrong sensor counts) in
    ``malformed_lines``. The first line after opening may start mid-sample and is dropped.
    ``disconnect`` wakes a waiting read with ``cancel_read()`` before closing the port.
    """

    _MAX_LINE = 4096  # bytes without a newline before the buffer is dropped as garbage

    def __init__(
        self,
        port: str,
        sensor_ids: list,
        sensor_fingers: list,
        baudrate: int = 115200,
        read_timeout: float = 0.1,
    ):
        if not port:
            raise ValueError("SerialTactileArray needs the serial port, e.g. /dev/ttyACM0")
        ids, fingers = [str(s) for s in sensor_ids], [int(f) for f in sensor_fingers]
        if not ids:
            raise ValueError("sensor_ids is empty: list the board's sensors in the order it sends them")
        if len(ids) != len(fingers):
            raise ValueError(f"{len(ids)} sensor_ids but {len(fingers)} sensor_fingers: give one finger per sensor")
        if len(set(ids)) != len(ids):
            raise ValueError(f"sensor_ids are not unique: {ids}")
        if any(f not in (0, 1, 2, 3) for f in fingers):
            raise ValueError(f"sensor_fingers must be 0 thumb, 1 index, 2 middle or 3 ring, got {fingers}")
        self.port = str(port)
        self.sensor_ids, self.sensor_fingers = ids, fingers
        self.baudrate = int(baudrate)
        self.read_timeout = float(read_timeout)
        self._serial = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest: TactileFrame | None = None
        self.malformed_lines = 0
        self.superseded_lines = 0
        self.samples_received = 0
        self.last_error = ""

    @property
    def is_connected(self) -> bool:
        return self._serial is not None

    def connect(self) -> None:
        if self.is_connected:
            return
        serial = import_library("serial", "pip install pyserial")
        try:
            port = serial.Serial(self.port, baudrate=self.baudrate, timeout=self.read_timeout)
            port.reset_input_buffer()  # drop what piled up before we listened
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceError(f"cannot open the tactile board on {self.port} at {self.baudrate} baud: {e}. "
                              "Is it plugged in, and is this user in the dialout group?") from e
        self._serial = port
        self._latest, self.last_error = None, ""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(port,), name="tactile-serial", daemon=True)
        self._thread.start()

    def _run(self, port) -> None:
        partial, first = b"", True
        n = len(self.sensor_ids)
        while not self._stop.is_set():
            try:
                # Everything waiting, or the next byte (blocks up to read_timeout, or until cancel_read).
                chunk = port.read(max(1, port.in_waiting))
            except Exception as e:  # unplugged (SerialException, OSError), or closed by disconnect()
                if not self._stop.is_set():
                    self.last_error = str(e) or type(e).__name__
                return
            arrival = time.monotonic()
            if not chunk:
                continue
            *lines, partial = (partial + chunk).split(b"\n")
            if len(partial) > self._MAX_LINE:  # no newline for too long: garbage
                partial = b""
                self.malformed_lines += 1
            if first and lines:
                first = False
                lines = lines[1:]
            samples = [counts for counts in (parse_tactile_line(line, n) for line in lines) if counts is not None]
            self.malformed_lines += len(lines) - len(samples)
            if samples:
                self.superseded_lines += len(samples) - 1
                with self._lock:
                    self._latest = TactileFrame(counts=samples[-1], timestamp=arrival)
                    self.samples_received += len(samples)

    def read(self) -> TactileFrame:
        self._require_connected()
        with self._lock:
            frame = self._latest
        if self.last_error:
            raise DeviceError(f"the tactile board on {self.port} stopped: {self.last_error}")
        if frame is None:
            raise DeviceError(f"no tactile sample from {self.port} yet ({self.malformed_lines} malformed lines)")
        return frame

    def disconnect(self) -> None:
        port, self._serial = self._serial, None
        self._stop.set()
        if port is not None:
            try:
                port.cancel_read()  # wakes the reader's read(); close() alone would not
            except Exception:
                pass
        if self._thread is not None:
            self._thread.join(timeout=self.read_timeout + 1.0)
            self._thread = None
        if port is not None:
            try:
                port.close()
            except Exception:
                pass
