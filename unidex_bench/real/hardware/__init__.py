"""Drivers for the real rig: Franka Panda arm, Allegro hand, RealSense L515 depth camera, tactile array.

Each class implements one interface of ``drivers.py`` on top of a vendor or community library. The
libraries are imported inside ``connect()`` only, so this module (and the digital twin, and the tests)
import without any of them; a missing one raises ``DeviceError`` saying what to install. Constructor
arguments are plain values so that a rig file (JSON) can describe the devices, see ``build_driver``.
``docs/real_robot_drivers.md`` says how to install and connect each device.

Timestamps are on ``time.monotonic()``, the loop's wall clock on hardware, and say when a sample was
taken, not when it reached this process, wherever the device says so: the camera's frames by the
camera's own timestamp (``DeviceClock`` maps a device clock onto the monotonic one), the Panda's states by
the robot's clock. A sample that only has its arrival time (the tactile board's lines, the hand's ROS
messages) is stamped at arrival, and its driver reads so that nothing old waits before it is stamped.

One module per device library (``panda_py_arm``, ``franky_arm``, ``realsense_camera``,
``allegro_ros_hand``, ``serial_tactile``), what the two Franka drivers share in ``franka`` and what every
driver shares in ``common``; this module is the registry a rig file builds its drivers from.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping

from unidex_bench.real.drivers import Device
from unidex_bench.real.hardware.allegro_ros_hand import AllegroRosHand, joint_message_to_order
from unidex_bench.real.hardware.common import ALLEGRO_JOINT_NAMES, PANDA_JOINT_NAMES, DeviceClock
from unidex_bench.real.hardware.franka import ARM_BRAKING_DECELERATION, PlanStreamer, braking_plan
from unidex_bench.real.hardware.franky_arm import FrankyArm
from unidex_bench.real.hardware.panda_py_arm import PandaPyArm
from unidex_bench.real.hardware.realsense_camera import RealSenseCamera
from unidex_bench.real.hardware.serial_tactile import SerialTactileArray, parse_tactile_line

__all__ = ["ALLEGRO_JOINT_NAMES", "ARM_BRAKING_DECELERATION", "HARDWARE_DRIVERS", "PANDA_JOINT_NAMES", "AllegroRosHand",
           "DeviceClock", "FrankyArm", "PandaPyArm", "PlanStreamer", "RealSenseCamera", "SerialTactileArray",
           "braking_plan", "build_driver", "joint_message_to_order", "parse_tactile_line"]


HARDWARE_DRIVERS: dict[str, type[Device]] = {
    "panda_py": PandaPyArm,
    "franky": FrankyArm,
    "realsense": RealSenseCamera,
    "allegro_ros": AllegroRosHand,
    "serial_tactile": SerialTactileArray,
}


def build_driver(spec: Mapping) -> Device:
    """A driver from a rig-file entry ``{"type": name, **constructor arguments}`` (not connected yet)."""
    known = ", ".join(sorted(HARDWARE_DRIVERS))
    if not isinstance(spec, Mapping) or "type" not in spec:
        raise ValueError(f"a driver spec is a dict with a 'type' key (one of {known}), got {spec!r}")
    kwargs = dict(spec)
    kind = kwargs.pop("type")
    cls = HARDWARE_DRIVERS.get(kind)
    if cls is None:
        raise ValueError(f"unknown driver type {kind!r}; known types: {known}")
    params = {name: p for name, p in inspect.signature(cls.__init__).parameters.items() if name != "self"}
    accepted = ", ".join(params)
    unknown = sorted(set(kwargs) - set(params))
    if unknown:
        raise ValueError(f"driver type {kind!r} ({cls.__name__}) has no argument(s) {unknown}; it takes: {accepted}")
    missing = [name for name, p in params.items() if p.default is inspect.Parameter.empty and name not in kwargs]
    if missing:
        raise ValueError(f"driver type {kind!r} ({cls.__name__}) needs {missing}; it takes: {accepted}")
    return cls(**kwargs)
