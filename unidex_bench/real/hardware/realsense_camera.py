"""The RealSense depth camera (the rig's L515) through pyrealsense2."""

from __future__ import annotations

import threading
import time

import numpy as np

from unidex_bench.real.drivers import CameraIntrinsics, DepthCameraDriver, DepthFrame, DeviceError
from unidex_bench.real.hardware.common import DeviceClock, import_library


class RealSenseCamera(DepthCameraDriver):
    """Intel RealSense depth camera (the rig's L515) through ``pyrealsense2``.

    Install: ``pip install pyrealsense2==2.54.2.5684``: librealsense 2.54.x is the last line that
    supports the L515 (later releases dropped it). On Linux, install librealsense's udev rules
    (``config/99-realsense-libusb.rules`` of the v2.54.2 sources) to use it without root.
    Connect: a USB 3 port and cable (``usb_type`` after connect is the link librealsense reports,
    e.g. "3.2"); ``serial`` picks one camera when several are attached. The L515's depth modes are
    320x240, 640x480 and 1024x768 at 30 fps.

    A z16 depth stream is started with ``pipeline.start``; ``depth_scale`` comes from the depth
    sensor and the intrinsics from the stream profile (librealsense's pixel convention is OpenCV's).
    The observation deprojects with a pinhole model, as librealsense does for the L515's depth (model
    ``none``; its coefficients are not applied) and the D400's (``brown_conrady`` with zeros): any other
    model with non-zero coefficients is refused at connect. Points are in the depth sensor's optical
    frame (no ``rs.align`` is run), so the rig's ``camera_to_base`` must be that frame's pose.

    A background thread keeps the newest frame, so ``latest()`` never blocks. A frame is stamped with
    its capture time: the camera's timestamp, in global time (librealsense's fit of the camera clock
    to the host's wall clock, switched on at connect where the sensor has the option: the L515 ships
    with it off) converted to ``time.monotonic()``; in the camera's own clock (global time not fitted
    yet) through a ``DeviceClock``; the arrival time only where the domain is unknown.
    ``timestamp_domain``, ``device_timestamp_ms`` and ``frame_number`` keep the camera's stamps, the
    frame's ``arrival`` when it reached this process. ``options`` sets ``rs.option`` values by name
    after start, e.g. ``{"visual_preset": "short_range", "laser_power": 100}`` (a string value of
    ``visual_preset`` names an ``rs.l500_visual_preset``).
    """

    def __init__(
        self,
        serial: str | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        options: dict | None = None,
        frame_timeout_ms: int = 1000,
        first_frame_timeout: float = 5.0,
    ):
        self.serial = None if serial in (None, "") else str(serial)
        self.width, self.height, self.fps = int(width), int(height), int(fps)
        if min(self.width, self.height, self.fps) <= 0:
            raise ValueError(f"width, height and fps must be positive, got {width}x{height} at {fps}")
        self.options = dict(options or {})
        self.frame_timeout_ms = int(frame_timeout_ms)
        self.first_frame_timeout = float(first_frame_timeout)
        self._pipeline = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._latest: DepthFrame | None = None
        self._intrinsics: CameraIntrinsics | None = None
        self._depth_scale = 0.0
        self.device_serial = ""
        self.usb_type = ""
        self.device_timestamp_ms = float("nan")  # the newest frame's stamp on the camera's clock
        self.timestamp_domain = ""  # that stamp's rs.timestamp_domain (global_time, hardware_clock, ...)
        self.distortion_model, self.distortion_coeffs = "", []
        self._device_clock = DeviceClock()
        self.frame_number = -1
        self.frames_received = 0
        self.frame_errors = 0
        self.last_error = ""

    @property
    def is_connected(self) -> bool:
        return self._pipeline is not None

    @property
    def features(self) -> dict[str, tuple]:
        return {"depth": ((self.height, self.width), "uint16")}

    @property
    def intrinsics(self) -> CameraIntrinsics:
        self._require_connected()
        return self._intrinsics

    def connect(self) -> None:
        if self.is_connected:
            return
        rs = import_library("pyrealsense2", "pip install pyrealsense2==2.54.2.5684")
        pipeline, config = rs.pipeline(), rs.config()
        if self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        mode = f"z16 depth {self.width}x{self.height} at {self.fps} fps from camera {self.serial or '(any)'}"
        try:
            profile = pipeline.start(config)
        except RuntimeError as e:
            raise DeviceError(f"cannot start the RealSense pipeline ({mode}): {e}. Is the camera on a USB 3 "
                              "port, the udev rules installed, and the mode one the camera has?") from e
        try:
            device = profile.get_device()
            sensor = device.first_depth_sensor()
            global_time = getattr(rs.option, "global_time_enabled", None)
            if global_time is not None and sensor.supports(global_time):
                sensor.set_option(global_time, 1.0)  # capture times on the host's clock (off on the L515)
            self._apply_options(rs, sensor)
            self._depth_scale = float(sensor.get_depth_scale())
            intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
            self._check_lens_model(rs, intr, mode)
            self._intrinsics = CameraIntrinsics(width=int(intr.width), height=int(intr.height), fx=float(intr.fx),
                                                fy=float(intr.fy), cx=float(intr.ppx), cy=float(intr.ppy))
            self.device_serial = str(device.get_info(rs.camera_info.serial_number))
            if device.supports(rs.camera_info.usb_type_descriptor):
                self.usb_type = str(device.get_info(rs.camera_info.usb_type_descriptor))
        except Exception as e:
            pipeline.stop()
            if isinstance(e, DeviceError):
                raise
            raise DeviceError(f"the RealSense started but could not be configured ({mode}): {e}") from e
        self._pipeline = pipeline
        self._latest, self.last_error = None, ""
        self._device_clock.reset()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(pipeline,), name="realsense-depth", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.first_frame_timeout
        while self._latest is None and time.monotonic() < deadline:
            time.sleep(0.01)
        if self._latest is None:
            error = self.last_error
            self.disconnect()
            raise DeviceError(f"no depth frame from the RealSense within {self.first_frame_timeout} s ({mode})"
                              + (f": {error}" if error else ""))

    def _check_lens_model(self, rs, intr, mode: str) -> None:
        """The pinhole model the observation uses is the camera's, or connect fails naming the model."""
        model = getattr(intr, "model", None)
        coeffs = [float(c) for c in getattr(intr, "coeffs", [])]
        self.distortion_model = str(getattr(model, "name", model)).split(".")[-1]
        self.distortion_coeffs = coeffs
        # librealsense applies coefficients only for these models; `none` (the L515's depth) is a pinhole
        applied = {"brown_conrady", "inverse_brown_conrady", "modified_brown_conrady", "kannala_brandt4", "ftheta"}
        if self.distortion_model in applied and any(abs(c) > 1e-9 for c in coeffs):
            raise DeviceError(f"the RealSense depth stream ({mode}) has lens distortion ({self.distortion_model}, "
                              f"coefficients {coeffs}), but depth is deprojected with a pinhole model: use a depth "
                              "stream with no distortion (RealSense depth is rectified; the L515 reports 'none')")

    def _capture_time(self, depth, arrival: float) -> float:
        """The frame's capture time on ``time.monotonic()`` from its timestamp and domain (see the class)."""
        ms = float(depth.get_timestamp())
        domain = depth.get_frame_timestamp_domain()
        name = str(getattr(domain, "name", domain)).split(".")[-1]
        self.device_timestamp_ms, self.timestamp_domain = ms, name
        if name in ("global_time", "system_time"):  # the host's wall clock, in ms since the epoch
            capture = ms / 1000.0 - (time.time() - time.monotonic())
        elif name == "hardware_clock":
            capture = self._device_clock.to_monotonic(ms / 1000.0, arrival)
        else:
            return arrival
        return min(capture, arrival)

    def _apply_options(self, rs, sensor) -> None:
        for name, value in self.options.items():
            option = getattr(rs.option, str(name), None)
            if option is None:
                raise DeviceError(f"pyrealsense2 has no option {name!r} (see rs.option)")
            if name == "visual_preset" and isinstance(value, str):
                preset = getattr(rs.l500_visual_preset, value, None)
                if preset is None:
                    raise DeviceError(f"unknown L500 visual preset {value!r} (see rs.l500_visual_preset)")
                value = int(preset)
            if not sensor.supports(option):
                raise DeviceError(f"this camera's depth sensor does not support the option {name!r}")
            sensor.set_option(option, float(value))

    def _run(self, pipeline) -> None:
        while not self._stop.is_set():
            try:
                frames = pipeline.wait_for_frames(self.frame_timeout_ms)
            except Exception as e:  # a timeout or a lost device: keep trying until disconnect()
                if not self._stop.is_set():
                    self.frame_errors += 1
                    self.last_error = str(e) or type(e).__name__
                    time.sleep(0.01)  # an unplugged camera fails at once: don't spin
                continue
            arrival = time.monotonic()
            depth = frames.get_depth_frame()
            if not depth:
                continue
            # Copy: the frame's memory goes back to librealsense's pool when `depth` is released.
            image = np.asanyarray(depth.get_data()).copy()
            image.flags.writeable = False
            with self._lock:
                captured = self._capture_time(depth, arrival)
                self._latest = DepthFrame(depth=image, depth_scale=self._depth_scale, timestamp=captured,
                                          intrinsics=self._intrinsics, arrival=arrival,
                                          timestamp_domain=self.timestamp_domain)
                self.frame_number = int(depth.get_frame_number())
                self.frames_received += 1

    def latest(self) -> DepthFrame:
        self._require_connected()
        with self._lock:
            frame = self._latest
        if frame is None:
            raise DeviceError("no depth frame from the RealSense yet"
                              + (f" (last error: {self.last_error})" if self.last_error else ""))
        return frame

    def disconnect(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.frame_timeout_ms / 1000 + 1.0)
            self._thread = None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError:
                pass
