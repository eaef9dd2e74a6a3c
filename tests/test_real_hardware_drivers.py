"""The real-rig drivers without hardware: lazy imports, rig-file construction, validation, parsing.

The hardware libraries are blocked by an import hook here (so the tests mean the same on a machine that
has some of them), or replaced by small fakes where a test drives a driver's own logic.
"""

from __future__ import annotations

import importlib
import importlib.abc
import sys
import time
import types

import numpy as np
import pytest

from unidex_bench.real import hardware as hw
from unidex_bench.real.drivers import ArmDriver, DepthCameraDriver, DeviceError, HandDriver, TactileDriver

HARDWARE_LIBRARIES = ("panda_py", "franky", "pyrealsense2", "rospy", "rosgraph", "sensor_msgs", "serial")

SPECS = {
    "panda_py": {"type": "panda_py", "hostname": "172.16.0.2"},
    "franky": {"type": "franky", "hostname": "172.16.0.2", "realtime": False},
    "realsense": {"type": "realsense", "serial": "f0000000", "width": 1024, "height": 768},
    "allegro_ros": {"type": "allegro_ros", "topic_prefix": "allegroHand_1"},
    "serial_tactile": {"type": "serial_tactile", "port": "/dev/ttyACM0", "sensor_ids": ["th", "ix", "md", "rg"],
                       "sensor_fingers": [0, 1, 2, 3]},
}
PACKAGES = {
    "panda_py": "pip install panda-python",
    "franky": "pip install franky-control",
    "realsense": "pip install pyrealsense2==2.54.2.5684",
    "allegro_ros": "ros-noetic-rospy",
    "serial_tactile": "pip install pyserial",
}


class _BlockHardwareImports(importlib.abc.MetaPathFinder):
    """Fails (and records) every import of a hardware library."""

    def __init__(self):
        self.attempts: list[str] = []

    def find_spec(self, fullname, path=None, target=None):
        if fullname.split(".")[0] in HARDWARE_LIBRARIES:
            self.attempts.append(fullname)
            raise ModuleNotFoundError(f"No module named {fullname!r} (blocked by the test)")
        return None


@pytest.fixture
def blocked(monkeypatch):
    blocker = _BlockHardwareImports()
    for name in list(sys.modules):
        if name.split(".")[0] in HARDWARE_LIBRARIES:
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [blocker, *sys.meta_path])
    return blocker


def test_importing_the_module_needs_no_hardware_library(blocked, monkeypatch):
    monkeypatch.delitem(sys.modules, "unidex_bench.real.hardware")
    module = importlib.import_module("unidex_bench.real.hardware")
    assert blocked.attempts == []
    assert set(module.HARDWARE_DRIVERS) == set(SPECS)


@pytest.mark.parametrize("kind", sorted(SPECS))
def test_connect_without_its_library_says_what_to_install(blocked, kind):
    driver = hw.build_driver(SPECS[kind])
    with pytest.raises(DeviceError) as error:
        driver.connect()
    message = str(error.value)
    assert PACKAGES[kind] in message
    assert "unidex-bench[real]" in message
    assert not driver.is_connected


def test_build_driver_builds_every_type_without_importing_its_library(blocked):
    expected = {"panda_py": (hw.PandaPyArm, ArmDriver), "franky": (hw.FrankyArm, ArmDriver),
                "realsense": (hw.RealSenseCamera, DepthCameraDriver), "allegro_ros": (hw.AllegroRosHand, HandDriver),
                "serial_tactile": (hw.SerialTactileArray, TactileDriver)}
    spec_before = {k: dict(v) for k, v in SPECS.items()}
    drivers = {kind: hw.build_driver(spec) for kind, spec in SPECS.items()}
    assert blocked.attempts == []
    assert SPECS == spec_before  # the rig file's dicts are not consumed
    for kind, (cls, interface) in expected.items():
        assert type(drivers[kind]) is cls and isinstance(drivers[kind], interface)
        assert hw.HARDWARE_DRIVERS[kind] is cls
        assert not drivers[kind].is_connected

    arm_names = [f"panda_joint{i}" for i in range(1, 8)]
    assert drivers["panda_py"].joint_names == arm_names and drivers["franky"].joint_names == arm_names
    assert drivers["allegro_ros"].joint_names == [f"joint_{i}.0" for i in range(16)]
    assert drivers["allegro_ros"].command_topic == "/allegroHand_1/joint_cmd"
    assert drivers["allegro_ros"].state_topic == "/allegroHand_1/joint_states"
    assert drivers["realsense"].features == {"depth": ((768, 1024), "uint16")}
    tactile = drivers["serial_tactile"]
    assert tactile.sensor_ids == ["th", "ix", "md", "rg"] and tactile.sensor_fingers == [0, 1, 2, 3]
    assert tactile.features == {"counts": ((4,), "int32")}


def test_build_driver_errors_are_clear():
    with pytest.raises(ValueError, match="unknown driver type 'ur5'") as error:
        hw.build_driver({"type": "ur5", "hostname": "x"})
    for kind in SPECS:
        assert kind in str(error.value)
    with pytest.raises(ValueError, match=r"'panda_py'.*\['host'\].*hostname"):
        hw.build_driver({"type": "panda_py", "host": "172.16.0.2"})
    with pytest.raises(ValueError, match=r"needs \['hostname'\]"):
        hw.build_driver({"type": "franky"})
    with pytest.raises(ValueError, match="'type' key"):
        hw.build_driver({"hostname": "172.16.0.2"})
    with pytest.raises(ValueError, match="'type' key"):
        hw.build_driver(["panda_py"])
    with pytest.raises(ValueError, match="one finger per sensor"):
        hw.build_driver({**SPECS["serial_tactile"], "sensor_fingers": [0, 1]})
    with pytest.raises(ValueError, match="sensor_fingers"):
        hw.build_driver({**SPECS["serial_tactile"], "sensor_fingers": [0, 1, 2, 4]})


@pytest.mark.parametrize("line, expected", [
    (b"0,8192,17,4000\n", [0, 8192, 17, 4000]),
    (b"1,2,3,4\r\n", [1, 2, 3, 4]),
    (b" 5, 6 ,7,8 \n", [5, 6, 7, 8]),
    (b"0009,10,11,12", [9, 10, 11, 12]),
])
def test_parse_tactile_line_accepts_good_lines(line, expected):
    counts = hw.parse_tactile_line(line, 4)
    assert counts.dtype == np.int32
    assert counts.tolist() == expected


@pytest.mark.parametrize("line", [
    b"", b"\n", b"   \r\n",
    b"1,2,3\n", b"1,2,3,4,5\n", b"1,2,3,4,\n", b"1,,3,4\n",  # wrong number of values
    b"1,2,3,8193\n", b"1,2,3,99999999999\n",  # out of range
    b"-1,2,3,4\n", b"+1,2,3,4\n", b"1.5,2,3,4\n", b"1e3,2,3,4\n", b"1_0,2,3,4\n",
    b"a,b,c,d\n", b"# hello\n", b"\xff\xfe,1,2,3\n", "\u0661,2,3,4\n".encode(),  # an Arabic-Indic digit
])
def test_parse_tactile_line_rejects_malformed_lines(line):
    assert hw.parse_tactile_line(line, 4) is None


def test_joint_messages_are_mapped_by_name_or_by_index():
    names = hw.ALLEGRO_JOINT_NAMES
    q = np.arange(16) * 0.1
    shuffled = list(reversed(names))
    mapped_q, mapped_dq = hw._joint_message_to_order(shuffled, q[::-1], -q[::-1], names)
    np.testing.assert_allclose(mapped_q, q)
    np.testing.assert_allclose(mapped_dq, -q)
    by_index_q, by_index_dq = hw._joint_message_to_order([], q, [], names)
    np.testing.assert_allclose(by_index_q, q)
    np.testing.assert_allclose(by_index_dq, np.zeros(16))
    assert "lacks" in hw._joint_message_to_order(names[:15] + ["other"], q, q, names)
    assert "15 unnamed" in hw._joint_message_to_order([], q[:15], [], names)


def _all_drivers():
    return {kind: hw.build_driver(spec) for kind, spec in SPECS.items()}


@pytest.mark.parametrize("kind, n", [("panda_py", 7), ("franky", 7), ("allegro_ros", 16)])
def test_joint_commands_on_a_driver_not_connected_raise(kind, n):
    driver = _all_drivers()[kind]
    with pytest.raises(DeviceError, match="not connected"):
        driver.send_target(np.zeros(n))
    with pytest.raises(DeviceError, match="not connected"):
        driver.move_to(np.zeros(n), max_speed=0.2)
    for call in (driver.get_state, driver.hold):
        with pytest.raises(DeviceError, match="not connected"):
            call()
    if isinstance(driver, ArmDriver):
        with pytest.raises(DeviceError, match="not connected"):
            driver.recover()


def test_sensors_not_connected_raise():
    drivers = _all_drivers()
    with pytest.raises(DeviceError, match="not connected"):
        drivers["realsense"].latest()
    with pytest.raises(DeviceError, match="not connected"):
        drivers["realsense"].intrinsics
    with pytest.raises(DeviceError, match="not connected"):
        drivers["serial_tactile"].read()


# --------------------------------------------------------------------- fakes for the drivers' own logic
class _FakeJointPosition:
    def __init__(self, **kwargs):
        self.kwargs, self.targets = kwargs, []

    def set_control(self, position, velocity):
        self.targets.append((np.array(position), np.array(velocity)))


class _FakePanda:
    def __init__(self, hostname, realtime_config=None):
        self.hostname, self.q = hostname, np.linspace(-0.5, 0.5, 7)
        self.controllers, self.error, self.moves, self.recovered = [], None, [], 0

    def get_state(self):
        return types.SimpleNamespace(q=list(self.q), dq=[0.0] * 7)

    def start_controller(self, ctrl):
        self.controllers.append(ctrl)

    def stop_controller(self):
        pass

    def raise_error(self):
        if self.error:
            error, self.error = self.error, None
            raise RuntimeError(error)

    def recover(self):
        self.recovered += 1

    def move_to_joint_position(self, positions, speed_factor=0.2):
        self.moves.append((np.array(positions), speed_factor))
        self.q = np.array(positions)
        return True


@pytest.fixture
def fake_panda_py(monkeypatch):
    panda_py = types.ModuleType("panda_py")
    panda_py.Panda = _FakePanda
    controllers = types.ModuleType("panda_py.controllers")
    controllers.JointPosition = _FakeJointPosition
    libfranka = types.ModuleType("panda_py.libfranka")
    libfranka.RealtimeConfig = types.SimpleNamespace(kEnforce="enforce", kIgnore="ignore")
    panda_py.controllers, panda_py.libfranka = controllers, libfranka
    for module in (panda_py, controllers, libfranka):
        monkeypatch.setitem(sys.modules, module.__name__, module)


def test_panda_py_arm_validates_and_streams_targets(fake_panda_py):
    arm = hw.build_driver(SPECS["panda_py"])
    arm.connect()
    panda = arm._panda
    ctrl = panda.controllers[-1]
    assert ctrl.kwargs == {"filter_coeff": 0.05}
    with pytest.raises(DeviceError, match=r"shape \(7,\)"):
        arm.send_target(np.zeros(6))
    with pytest.raises(DeviceError, match=r"non-finite values at joints \[2\]"):
        arm.send_target([0, 0, np.nan, 0, 0, 0, 0])
    with pytest.raises(DeviceError, match="7 numbers"):
        arm.send_target(["a"] * 7)
    assert ctrl.targets == []
    arm.send_target(np.full(7, 0.1))
    np.testing.assert_allclose(ctrl.targets[-1][0], 0.1)
    np.testing.assert_allclose(ctrl.targets[-1][1], 0.0)

    state = arm.get_state()
    np.testing.assert_allclose(state.position, panda.q)
    assert abs(state.timestamp - time.monotonic()) < 1.0
    arm.hold()
    np.testing.assert_allclose(ctrl.targets[-1][0], panda.q)

    arm.move_to(np.zeros(7), max_speed=0.261)
    q, speed_factor = panda.moves[-1]
    np.testing.assert_allclose(q, 0.0)
    assert speed_factor == pytest.approx(0.1)  # 0.261 rad/s over the fastest joint's 2.61 rad/s
    assert panda.controllers[-1] is not ctrl  # streaming resumed with a new controller
    with pytest.raises(DeviceError, match="max_speed"):
        arm.move_to(np.zeros(7), max_speed=0.0)

    panda.error = "cartesian_reflex"
    with pytest.raises(DeviceError, match="cartesian_reflex.*recover"):
        arm.send_target(np.zeros(7))
    with pytest.raises(DeviceError, match="recover"):
        arm.send_target(np.zeros(7))
    arm.recover()
    assert panda.recovered == 1
    arm.send_target(np.zeros(7))
    arm.disconnect()
    assert not arm.is_connected


class _FakeSerialPort:
    """Returns the scripted chunks, then times out (b"") like pyserial with a read timeout."""

    def __init__(self, chunks):
        self.chunks, self.closed = list(chunks), False

    def readline(self):
        if self.closed:
            raise TypeError("port closed")
        if self.chunks:
            return self.chunks.pop(0)
        time.sleep(0.005)
        return b""

    def reset_input_buffer(self):
        pass

    def close(self):
        self.closed = True


def _fake_serial_module(chunks):
    serial = types.ModuleType("serial")
    serial.SerialException = type("SerialException", (OSError,), {})
    serial.Serial = lambda port, baudrate, timeout: _FakeSerialPort(chunks)
    return serial


def _wait_for(condition, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.005)
    return condition()


def test_serial_tactile_keeps_the_newest_sample_and_counts_malformed_lines(monkeypatch):
    chunks = [b"99,99,99,99\n",  # the first line may start mid-sample: dropped
              b"1,2,3,4\n", b"garbage\n", b"1,2,3\n", b"1,2,3,8193\n", b"5,6,", b"7,8\r\n"]
    monkeypatch.setitem(sys.modules, "serial", _fake_serial_module(chunks))
    tactile = hw.build_driver(SPECS["serial_tactile"])
    before = time.monotonic()
    tactile.connect()
    try:
        assert _wait_for(lambda: tactile.samples_received == 2 and tactile.malformed_lines == 3)
        frame = tactile.read()
        assert frame.counts.tolist() == [5, 6, 7, 8]  # a line split over two reads is joined
        assert before <= frame.timestamp <= time.monotonic()
    finally:
        tactile.disconnect()
    assert not tactile.is_connected


def test_serial_tactile_read_before_any_sample_raises(monkeypatch):
    monkeypatch.setitem(sys.modules, "serial", _fake_serial_module([]))
    tactile = hw.build_driver(SPECS["serial_tactile"])
    tactile.connect()
    try:
        with pytest.raises(DeviceError, match="no tactile sample"):
            tactile.read()
    finally:
        tactile.disconnect()


class _FakeFrankyRobot:
    def __init__(self, hostname, realtime_config=None):
        self.realtime_config, self.moves, self.recovered = realtime_config, [], 0
        self.is_in_control, self.fail = False, None
        self.q = np.linspace(-0.5, 0.5, 7)
        self.joint_velocity_limit = types.SimpleNamespace(max=np.array([2.62] * 4 + [5.26, 4.18, 5.26]))
        self._factor = None

    @property
    def relative_dynamics_factor(self):
        return self._factor

    @relative_dynamics_factor.setter
    def relative_dynamics_factor(self, value):
        self._factor = types.SimpleNamespace(velocity=value, acceleration=value, jerk=value)

    @property
    def current_joint_state(self):
        return types.SimpleNamespace(position=self.q.copy(), velocity=np.zeros(7))

    def move(self, motion, asynchronous=False):
        if self.fail:
            raise RuntimeError(self.fail)
        self.moves.append((motion, asynchronous))
        if motion.kind == "joint" and not asynchronous:
            self.q = np.array(motion.target)
        self.is_in_control = asynchronous and not motion.return_when_finished

    def stop(self):
        self.is_in_control = False

    def join_motion(self, timeout=None):
        return True

    def recover_from_errors(self):
        self.recovered += 1
        self.fail = None
        return True


@pytest.fixture
def fake_franky(monkeypatch):
    franky = types.ModuleType("franky")
    franky.Robot = _FakeFrankyRobot
    franky.RealtimeConfig = types.SimpleNamespace(Enforce="enforce", Ignore="ignore")
    franky.JointState = lambda position: np.array(position)
    franky.RelativeDynamicsFactor = lambda velocity, acceleration, jerk: (velocity, acceleration, jerk)
    franky.JointMotion = lambda target, relative_dynamics_factor=1.0, return_when_finished=True: types.SimpleNamespace(
        kind="joint", target=target, relative_dynamics_factor=relative_dynamics_factor,
        return_when_finished=return_when_finished)
    franky.JointStopMotion = lambda: types.SimpleNamespace(kind="stop", return_when_finished=True)
    monkeypatch.setitem(sys.modules, "franky", franky)


def test_franky_arm_streams_asynchronous_motions_and_scales_move_to(fake_franky):
    arm = hw.build_driver(SPECS["franky"])
    arm.connect()
    robot = arm._robot
    assert robot.realtime_config == "ignore" and robot.relative_dynamics_factor.velocity == 0.2
    with pytest.raises(DeviceError, match=r"shape \(7,\)"):
        arm.send_target(np.zeros(8))
    arm.send_target(np.full(7, 0.1))
    motion, asynchronous = robot.moves[-1]
    assert asynchronous and not motion.return_when_finished
    np.testing.assert_allclose(motion.target, 0.1)
    assert robot.is_in_control

    arm.hold()
    assert robot.moves[-1][0].kind == "stop" and robot.moves[-1][1] is False

    arm.move_to(np.zeros(7), max_speed=0.262)
    motion, asynchronous = robot.moves[-1]
    assert not asynchronous
    # Robot-wide and motion factors multiply: 0.2 x factor x the fastest limit (5.26 rad/s) = 0.262 rad/s.
    assert motion.relative_dynamics_factor == pytest.approx((0.262 / (5.26 * 0.2),) * 3)

    robot.fail = "joint_velocity_violation"
    with pytest.raises(DeviceError, match="joint_velocity_violation"):
        arm.send_target(np.zeros(7))
    robot.fail = None
    with pytest.raises(DeviceError, match="recover"):
        arm.send_target(np.zeros(7))
    arm.recover()
    assert robot.recovered == 1
    arm.send_target(np.zeros(7))
    arm.disconnect()
    assert not arm.is_connected
