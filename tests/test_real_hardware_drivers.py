"""The real-rig drivers without hardware: lazy imports, rig-file construction, validation, parsing.

The hardware libraries are blocked by an import hook here (so the tests mean the same on a machine that
has some of them), or replaced by small fakes where a test drives a driver's own logic.
"""

from __future__ import annotations

import importlib
import importlib.abc
import sys
import threading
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
    for name in [n for n in sys.modules if n == "unidex_bench.real.hardware" or n.startswith("unidex_bench.real.hardware.")]:
        monkeypatch.delitem(sys.modules, name)  # the package and every driver module run again under the blocker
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
    mapped_q, mapped_dq = hw.joint_message_to_order(shuffled, q[::-1], -q[::-1], names)
    np.testing.assert_allclose(mapped_q, q)
    np.testing.assert_allclose(mapped_dq, -q)
    by_index_q, by_index_dq = hw.joint_message_to_order([], q, [], names)
    np.testing.assert_allclose(by_index_q, q)
    np.testing.assert_allclose(by_index_dq, np.zeros(16))
    assert "lacks" in hw.joint_message_to_order(names[:15] + ["other"], q, q, names)
    assert "15 unnamed" in hw.joint_message_to_order([], q[:15], [], names)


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
# Each fake behaves as its library's source does where a driver depends on it (the versions the `real`
# extra pins); each test below that pins a defect's fix fails on the drivers as they were before it.
def _wait_for(condition, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.005)
    return condition()


class _Duration:
    """libfranka's Duration as panda-py and franky bind it."""

    def __init__(self, seconds):
        self.seconds = seconds

    def to_sec(self):
        return self.seconds


class _FakeJointPosition:
    """panda-py's controllers.JointPosition: set_control(position, velocity=zeros) under a mutex."""

    def __init__(self, **kwargs):
        self.kwargs, self.targets = kwargs, []

    def set_control(self, position, velocity=np.zeros(7)):
        self.targets.append((np.array(position), np.array(velocity), time.monotonic()))


class _FakeErrors:
    """libfranka's Errors as panda-py binds it: true when any flag is set, its repr lists the set flags."""

    def __init__(self, *flags):
        self.flags = list(flags)

    def __bool__(self):
        return bool(self.flags)

    def __repr__(self):
        return "[" + ", ".join(self.flags) + "]"


class _FakePanda:
    """panda-py 1.1.1: the control loop's errors are stored and handed over once by raise_error(); a reflex
    ends move_to_joint_position with False; while a controller is believed running, get_state() returns the
    loop's last state, frozen after a reflex until stop_controller(); states carry the robot's clock; starting
    a controller or a motion runs libfranka's automatic error recovery first."""

    initial_mode = "RobotMode.kIdle"
    initial_errors: tuple = ()

    def __init__(self, hostname, realtime_config=None):
        self.hostname, self.q, self.dq = hostname, np.linspace(-0.5, 0.5, 7), np.zeros(7)
        self.controllers, self.moves, self.recovered, self.auto_recoveries = [], [], 0, 0
        self.last_error, self.reflex_on_move = None, None
        self.mode, self.running, self.frozen = self.initial_mode, False, None
        self.errors = _FakeErrors(*self.initial_errors)
        self.t0 = time.monotonic()

    def _live(self):
        return types.SimpleNamespace(q=list(self.q), dq=list(self.dq), robot_mode=self.mode,
                                     current_errors=self.errors, time=_Duration(time.monotonic() - self.t0))

    def get_state(self):
        return self.frozen if (self.running and self.frozen is not None) else self._live()

    def reflex(self, error):
        """The 1 kHz loop catches a reflex: it stores the error and ends; the state stops updating."""
        self.frozen, self.last_error, self.mode = self._live(), error, "RobotMode.kReflex"

    def _automatic_error_recovery(self):
        if self.mode in ("RobotMode.kReflex", "RobotMode.kOther") or self.errors:
            self.auto_recoveries += 1
            self.mode, self.errors = "RobotMode.kIdle", _FakeErrors()

    def start_controller(self, ctrl):
        self.stop_controller()
        self._automatic_error_recovery()
        self.controllers.append(ctrl)
        self.running, self.mode = True, "RobotMode.kMove"

    def stop_controller(self):
        self.running, self.frozen = False, None
        if self.mode == "RobotMode.kMove":
            self.mode = "RobotMode.kIdle"

    def raise_error(self):
        if self.last_error:
            error, self.last_error = self.last_error, None
            raise RuntimeError(error)

    def recover(self):
        self.recovered += 1
        self.mode, self.errors = "RobotMode.kIdle", _FakeErrors()

    def move_to_joint_position(self, positions, speed_factor=0.2):
        self.stop_controller()
        self._automatic_error_recovery()
        self.moves.append((np.array(positions), speed_factor))
        if self.reflex_on_move:
            self.last_error, self.mode, self.reflex_on_move = self.reflex_on_move, "RobotMode.kReflex", None
            return False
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
    return panda_py


def test_panda_py_arm_validates_and_streams_targets(fake_panda_py):
    arm = hw.build_driver(SPECS["panda_py"])
    arm.connect()
    panda = arm._panda
    ctrl = panda.controllers[-1]
    assert ctrl.kwargs == {"filter_coeff": 0.1}
    with pytest.raises(DeviceError, match=r"shape \(7,\)"):
        arm.send_target(np.zeros(6))
    with pytest.raises(DeviceError, match=r"non-finite values at joints \[2\]"):
        arm.send_target([0, 0, np.nan, 0, 0, 0, 0])
    with pytest.raises(DeviceError, match="7 numbers"):
        arm.send_target(["a"] * 7)
    with pytest.raises(DeviceError, match=r"\(substeps, 7\)"):
        arm.send_plan(np.zeros((5, 7)), np.zeros((4, 7)))
    assert ctrl.targets == []
    arm.send_target(np.full(7, 0.1))
    assert _wait_for(lambda: len(ctrl.targets) == 1)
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

    panda.reflex("cartesian_reflex")
    with pytest.raises(DeviceError, match="cartesian_reflex.*recover"):
        arm.send_target(np.zeros(7))
    with pytest.raises(DeviceError, match="recover"):
        arm.send_target(np.zeros(7))
    arm.recover()
    assert panda.recovered == 1 and panda.auto_recoveries == 0
    arm.send_target(np.zeros(7))
    arm.disconnect()
    assert not arm.is_connected


def test_panda_py_streams_the_shaped_plan_substep_by_substep_with_its_velocities(fake_panda_py):
    arm = hw.build_driver(SPECS["panda_py"])
    arm.connect()
    try:
        ctrl = arm._panda.controllers[-1]
        positions = np.linspace(0.0, 0.04, 5)[:, None] * np.ones(7)
        velocities = np.full((5, 7), 0.8)
        arm.send_plan(positions, velocities)
        assert _wait_for(lambda: len(ctrl.targets) == 5)
        np.testing.assert_allclose([t[0] for t in ctrl.targets], positions)
        np.testing.assert_allclose([t[1] for t in ctrl.targets], velocities)  # not a stop at every target
        # one substep apart each, not sent at once (3 of the 4 gaps' worth: a loaded machine may start late)
        assert ctrl.targets[-1][2] - ctrl.targets[0][2] >= 3 * arm.substep_s
        # no next plan in time (a late tick): the arm brakes from the last substep, never coasting at 0.8 rad/s
        assert _wait_for(lambda: not np.any(ctrl.targets[-1][1]))
        _assert_brakes_within_the_cap(ctrl.targets[4:])
        assert arm._streamer.late_brakes == 1
        # a hold brakes at once, and the rest of the plan it interrupts never follows
        arm.send_plan(positions + 1.0, velocities)
        assert _wait_for(lambda: len(ctrl.targets) > 12)
        start = len(ctrl.targets)
        arm.hold()
        assert _wait_for(lambda: not np.any(ctrl.targets[-1][1]))
        _assert_brakes_within_the_cap(ctrl.targets[start - 1:])
    finally:
        arm.disconnect()


def _assert_brakes_within_the_cap(targets):
    """Speeds fall to zero, by at most the loop's acceleration cap per substep, along the direction moved."""
    speeds = np.array([t[1] for t in targets])
    drops = speeds[:-1] - speeds[1:]
    assert (drops >= -1e-12).all() and (drops <= hw.ARM_BRAKING_DECELERATION * 0.01 + 1e-9).all()
    np.testing.assert_allclose(speeds[-1], 0.0)


def test_panda_py_reflex_while_streaming_is_reported_and_never_cleared_unasked(fake_panda_py):
    arm = hw.build_driver(SPECS["panda_py"])
    arm.connect()
    panda = arm._panda
    panda.reflex("joint_velocity_violation")
    # panda-py would hand back the frozen last state; the driver reports the stored reflex instead
    with pytest.raises(DeviceError, match="joint_velocity_violation.*recover"):
        arm.get_state()
    assert not panda.running  # the dead loop was stopped, so the robot's own state is read again
    with pytest.raises(DeviceError, match="recover"):
        arm.send_plan(np.zeros((5, 7)), np.zeros((5, 7)))
    with pytest.raises(DeviceError, match="recover"):
        arm.move_to(np.zeros(7), max_speed=0.2)
    assert panda.moves == [] and len(panda.controllers) == 1 and panda.auto_recoveries == 0
    arm.hold()  # after a reflex the robot holds itself: nothing is sent, nothing raises
    arm.recover()
    assert panda.recovered == 1 and len(panda.controllers) == 2
    arm.get_state()
    arm.disconnect()


def test_panda_py_states_are_stamped_by_the_robots_clock(fake_panda_py):
    arm = hw.build_driver(SPECS["panda_py"])
    arm.connect()
    try:
        first = arm.get_state().timestamp
        time.sleep(0.03)
        assert arm.get_state().timestamp >= first + 0.02  # a live robot's clock runs
        panda = arm._panda
        panda.frozen = panda._live()  # a state that stopped updating, with no error stored
        frozen = arm.get_state().timestamp
        time.sleep(0.03)
        assert arm.get_state().timestamp == pytest.approx(frozen, abs=1e-5)  # it ages: the joint-age check fires
    finally:
        arm.disconnect()


def test_panda_py_move_to_stopped_by_a_reflex_raises_and_stays_stopped(fake_panda_py):
    arm = hw.build_driver(SPECS["panda_py"])
    arm.connect()
    panda = arm._panda
    panda.reflex_on_move = "cartesian_reflex"
    with pytest.raises(DeviceError, match="move_to stopped.*cartesian_reflex"):
        arm.move_to(np.zeros(7), max_speed=0.2)
    # no controller was started after it: that would have run the automatic error recovery
    assert len(panda.controllers) == 1 and panda.auto_recoveries == 0 and panda.mode == "RobotMode.kReflex"
    with pytest.raises(DeviceError, match="recover"):
        arm.send_target(np.zeros(7))
    arm.recover()
    arm.send_target(np.zeros(7))
    arm.disconnect()


def test_panda_py_connect_to_a_robot_in_reflex_leaves_it_stopped(fake_panda_py, monkeypatch):
    monkeypatch.setattr(_FakePanda, "initial_mode", "RobotMode.kReflex")
    arm = hw.build_driver(SPECS["panda_py"])
    arm.connect()
    panda = arm._panda
    assert panda.controllers == [] and panda.auto_recoveries == 0
    with pytest.raises(DeviceError, match="kReflex.*recover"):
        arm.send_target(np.zeros(7))
    arm.recover()  # the operator's decision, after checking the robot
    assert len(panda.controllers) == 1
    arm.send_target(np.zeros(7))
    arm.disconnect()


def test_panda_py_error_flags_without_a_reflex_mode_are_never_cleared_unasked(fake_panda_py, monkeypatch):
    # current_errors can be set while robot_mode reads idle: starting a controller would clear them unseen
    monkeypatch.setattr(_FakePanda, "initial_errors", ("joint_position_limits_violation",))
    arm = hw.build_driver(SPECS["panda_py"])
    arm.connect()
    panda = arm._panda
    assert panda.controllers == [] and panda.auto_recoveries == 0
    with pytest.raises(DeviceError, match="joint_position_limits_violation.*recover"):
        arm.move_to(np.zeros(7), max_speed=0.2)
    assert panda.moves == [] and panda.auto_recoveries == 0
    arm.recover()
    assert len(panda.controllers) == 1 and not panda.errors
    arm.send_target(np.zeros(7))
    arm.disconnect()


def test_plan_streamer_preempts_an_older_plan():
    sent = []
    streamer = hw.PlanStreamer(lambda q, dq: sent.append(float(q[0])), dt=0.02, deceleration=10.0)
    try:
        streamer.submit(np.arange(5.0)[:, None], np.zeros((5, 1)))
        streamer.submit(np.arange(10.0, 12.0)[:, None], np.zeros((2, 1)))
        assert _wait_for(lambda: sent[-1:] == [11.0])
        time.sleep(0.1)
        assert sent[-2:] == [10.0, 11.0] and all(x < 1.0 for x in sent[:-2])  # the first plan did not go on
    finally:
        streamer.close()


def test_device_clock_keeps_the_least_delayed_offset_and_ages_a_stopped_clock():
    clock = hw.DeviceClock()
    assert clock.to_monotonic(10.0, arrival=100.05) == pytest.approx(100.05)
    assert clock.to_monotonic(10.1, arrival=100.13) == pytest.approx(100.13)  # less delay: a new offset
    assert clock.to_monotonic(10.2, arrival=100.30) == pytest.approx(100.23)  # delivered late: still 10.2
    assert clock.to_monotonic(10.2, arrival=100.50) == pytest.approx(100.23)  # a stopped clock ages
    # a device clock 50 ppm slower than the host's is followed, not aged by the hour
    slow = hw.DeviceClock()
    ages = [t - slow.to_monotonic(t * (1 - 5e-5), arrival=t) for t in np.arange(0.0, 7200.0, 0.05)]
    assert max(ages) < 1e-3
    # a counter that wraps (the camera's 32-bit microseconds) starts the mapping again
    assert clock.to_monotonic(0.5, arrival=101.0) == pytest.approx(101.0)


class _FakeSerialPort:
    """pyserial 3.5 on POSIX: ``read(size)`` returns what the kernel holds up to ``size`` or blocks up to the
    timeout for more (each call costs a system call); ``readline`` is io's, one ``read(1)`` per byte;
    ``cancel_read`` wakes a waiting read, ``close`` does not; ``feed`` is the device writing."""

    CALL_S = 0.0005

    def __init__(self, timeout):
        self.timeout, self.buffer, self.closed, self._abort = timeout, bytearray(), False, False
        self.cond = threading.Condition()

    def feed(self, data: bytes):
        with self.cond:
            self.buffer += data
            self.cond.notify_all()

    @property
    def in_waiting(self):
        return len(self.buffer)

    def read(self, size=1):
        if self.closed:
            raise TypeError("port closed")
        time.sleep(self.CALL_S)
        with self.cond:
            self.cond.wait_for(lambda: self.buffer or self._abort, timeout=self.timeout)
            self._abort = False
            out = bytes(self.buffer[:size])
            del self.buffer[:size]
            return out

    def readline(self):
        line = b""
        while not line.endswith(b"\n"):
            c = self.read(1)
            if not c:
                break
            line += c
        return line

    def cancel_read(self):
        with self.cond:
            self._abort = True
            self.cond.notify_all()

    def reset_input_buffer(self):
        with self.cond:
            self.buffer.clear()

    def close(self):
        self.closed = True


@pytest.fixture
def fake_serial(monkeypatch):
    ports = []
    serial = types.ModuleType("serial")
    serial.SerialException = type("SerialException", (OSError,), {})
    serial.Serial = lambda port, baudrate, timeout: ports.append(_FakeSerialPort(timeout)) or ports[-1]
    monkeypatch.setitem(sys.modules, "serial", serial)
    return ports


def test_serial_tactile_keeps_the_newest_sample_and_counts_malformed_lines(fake_serial):
    tactile = hw.build_driver(SPECS["serial_tactile"])
    before = time.monotonic()
    tactile.connect()
    try:
        port = fake_serial[-1]
        # the first line may start mid-sample: dropped
        port.feed(b"99,99,99,99\n1,2,3,4\ngarbage\n1,2,3\n1,2,3,8193\n5,6,")
        assert _wait_for(lambda: tactile.samples_received == 1 and tactile.malformed_lines == 3)
        assert tactile.read().counts.tolist() == [1, 2, 3, 4]
        port.feed(b"7,8\r\n")
        assert _wait_for(lambda: tactile.samples_received == 2)
        frame = tactile.read()
        assert frame.counts.tolist() == [5, 6, 7, 8]  # a line split over two reads is joined
        assert before <= frame.timestamp <= time.monotonic()
    finally:
        tactile.disconnect()
    assert not tactile.is_connected


def test_serial_tactile_backlog_is_never_stamped_as_new(fake_serial):
    tactile = hw.build_driver(SPECS["serial_tactile"])
    tactile.connect()
    try:
        port = fake_serial[-1]
        port.feed(b"0,0,0,0\n1,1,1,1\n")
        assert _wait_for(lambda: tactile.samples_received == 1)
        # the process stalled while the board went on: 40 old lines wait in front of the newest
        port.feed(b"2,2,2,2\n" * 40 + b"9,9,9,9\n")
        assert _wait_for(lambda: tactile.samples_received > 1)
        assert tactile.read().counts.tolist() == [9, 9, 9, 9]  # the first sample after the stall is the newest
        assert tactile.superseded_lines >= 39
    finally:
        tactile.disconnect()


def test_serial_tactile_disconnect_wakes_the_waiting_read(fake_serial):
    tactile = hw.build_driver({**SPECS["serial_tactile"], "read_timeout": 3.0})
    tactile.connect()
    time.sleep(0.05)  # the reader waits in read()
    start = time.monotonic()
    tactile.disconnect()
    assert time.monotonic() - start < 1.0  # not the 3 s read timeout
    assert fake_serial[-1].closed


def test_serial_tactile_read_before_any_sample_raises(fake_serial):
    tactile = hw.build_driver(SPECS["serial_tactile"])
    tactile.connect()
    try:
        with pytest.raises(DeviceError, match="no tactile sample"):
            tactile.read()
    finally:
        tactile.disconnect()


class _Limit:
    """franky's VectorDynamicsLimit: set() refuses values above max, get() returns what is set."""

    def __init__(self, value):
        self.value, self.max = list(value), list(value)

    def set(self, value):
        if any(v > m for v, m in zip(value, self.max)):
            raise RuntimeError("limit cannot be greater than the maximum value")
        self.value = list(value)

    def get(self):
        return list(self.value)


class _FakeFrankyRobot:
    """franky 2.0.0 as built for libfranka 0.9.2 (a Panda): its default limits are above the Panda's (its
    build selects the FR3's values); a joint motion whose target velocity is zero stops at the target;
    a motion error is raised by the next move; states carry the robot's clock."""

    def __init__(self, hostname, realtime_config=None):
        self.realtime_config, self.moves, self.recovered = realtime_config, [], 0
        self.is_in_control, self.fail = False, None
        self.q = np.linspace(-0.5, 0.5, 7)
        self.joint_velocity_limit = _Limit([2.62] * 4 + [5.26, 4.18, 5.26])
        self.joint_acceleration_limit = _Limit([10.0] * 7)
        self.joint_jerk_limit = _Limit([5000.0] * 7)
        self.stops_at_waypoints = 0
        self._factor = None
        self.t0 = time.monotonic()

    @property
    def relative_dynamics_factor(self):
        return self._factor

    @relative_dynamics_factor.setter
    def relative_dynamics_factor(self, value):
        self._factor = types.SimpleNamespace(velocity=value, acceleration=value, jerk=value)

    @property
    def state(self):
        return types.SimpleNamespace(q=self.q.copy(), dq=np.zeros(7), time=_Duration(time.monotonic() - self.t0))

    def move(self, motion, asynchronous=False):
        if self.fail:
            raise RuntimeError(self.fail)
        self.moves.append((motion, asynchronous))
        if motion.kind == "joint":
            self.stops_at_waypoints += not np.any(motion.target.velocity)
            if not asynchronous:
                self.q = np.array(motion.target.position)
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
    franky.JointState = lambda position, velocity=None: types.SimpleNamespace(
        position=np.array(position), velocity=np.zeros(7) if velocity is None else np.array(velocity))
    franky.RelativeDynamicsFactor = lambda velocity, acceleration, jerk: (velocity, acceleration, jerk)
    franky.JointMotion = lambda target, relative_dynamics_factor=1.0, return_when_finished=True: types.SimpleNamespace(
        kind="joint", target=target, relative_dynamics_factor=relative_dynamics_factor,
        return_when_finished=return_when_finished, minimum_time=None)
    franky.Duration = lambda ms: _Duration(ms / 1000.0)
    franky.JointWaypoint = lambda target, minimum_time=None: types.SimpleNamespace(target=target, minimum_time=minimum_time)
    franky.JointWaypointMotion = lambda waypoints, relative_dynamics_factor=1.0, return_when_finished=True: (
        types.SimpleNamespace(kind="joint", target=waypoints[-1].target, minimum_time=waypoints[-1].minimum_time,
                              relative_dynamics_factor=relative_dynamics_factor, return_when_finished=return_when_finished))
    franky.JointStopMotion = lambda: types.SimpleNamespace(kind="stop", return_when_finished=True)
    monkeypatch.setitem(sys.modules, "franky", franky)


def test_franky_arm_streams_asynchronous_motions_and_scales_move_to(fake_franky):
    arm = hw.build_driver(SPECS["franky"])
    arm.connect()
    robot = arm._robot
    assert robot.realtime_config == "ignore" and robot.relative_dynamics_factor.velocity == 0.875
    with pytest.raises(DeviceError, match=r"shape \(7,\)"):
        arm.send_target(np.zeros(8))
    arm.send_target(np.full(7, 0.1))
    motion, asynchronous = robot.moves[-1]
    assert asynchronous and not motion.return_when_finished
    np.testing.assert_allclose(motion.target.position, 0.1)
    assert robot.is_in_control

    arm.hold()
    assert robot.moves[-1][0].kind == "stop" and robot.moves[-1][1] is False

    arm.move_to(np.zeros(7), max_speed=0.2)
    motion, asynchronous = robot.moves[-1]
    assert not asynchronous
    # Robot-wide and motion factors multiply: 0.875 x factor x the fastest limit set (2.61 rad/s) = 0.2 rad/s.
    assert motion.relative_dynamics_factor == pytest.approx((0.2 / (2.61 * 0.875),) * 3)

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


def test_franky_streams_shaped_targets_with_their_velocity(fake_franky):
    arm = hw.build_driver(SPECS["franky"])
    arm.connect()
    robot = arm._robot
    positions, velocities = np.linspace(0, 0.04, 5)[:, None] * np.ones(7), np.full((5, 7), 0.8)
    arm.send_plan(positions, velocities)
    motion, asynchronous = robot.moves[-1]
    assert asynchronous and not motion.return_when_finished
    np.testing.assert_allclose(motion.target.position, positions[-1])
    np.testing.assert_allclose(motion.target.velocity, velocities[-1])
    assert robot.stops_at_waypoints == 0  # moving on through the target, not stopping at it
    assert motion.minimum_time.to_sec() == pytest.approx(0.05)  # reached when the plan ends, not before
    assert abs(arm.get_state().timestamp - time.monotonic()) < 1.0
    # no next plan in time (a late tick): a target at rest where the cap's brake would stop
    assert _wait_for(lambda: arm.late_brakes == 1)
    stop = robot.moves[-1][0].target
    assert not np.any(stop.velocity) and (stop.position > positions[-1]).all()
    assert (stop.position - positions[-1] < 0.8 ** 2 / (2 * 0.8 * hw.ARM_BRAKING_DECELERATION.min())).all()
    arm.disconnect()


def test_franky_runs_within_the_pandas_limits(fake_franky):
    from unidex_bench.agents.target_shaping import PANDA_LIMITS

    arm = hw.build_driver(SPECS["franky"])
    arm.connect()
    robot = arm._robot
    assert robot.joint_velocity_limit.get() == list(PANDA_LIMITS.velocity)  # not franky's 2.62-5.26 rad/s
    assert robot.joint_acceleration_limit.get() == [min(a, 10.0) for a in PANDA_LIMITS.acceleration]
    assert robot.joint_acceleration_limit.get()[1] == 7.5 and robot.joint_jerk_limit.get()[1] == 3750.0
    # the Panda build's 10 rad/s^2 and 5000 rad/s^3 are below what the shaper asks of joints 1 and 5-7
    assert arm.lagging_joints == [0, 4, 5, 6]
    arm.disconnect()
    with pytest.raises(ValueError, match=r"\(0, 0.875\]"):
        hw.build_driver({**SPECS["franky"], "relative_dynamics_factor": 1.0})


class _FakeRealSense:
    """pyrealsense2 2.54: a pipeline whose depth frames reach the process ``latency`` s after capture, stamped
    in global time (the host's wall clock, ms) once the sensor's global_time_enabled is on (the L515 ships
    with it off: hardware_clock, the camera's own clock), with the lens model of its intrinsics."""

    class _Enum:
        def __init__(self, name):
            self.name = name

    def __init__(self, latency=0.04, model="none", coeffs=(0.0,) * 5):
        self.latency, self.model, self.coeffs = latency, model, list(coeffs)
        self.global_time = 0.0
        rs = types.ModuleType("pyrealsense2")
        rs.stream = types.SimpleNamespace(depth="depth")
        rs.format = types.SimpleNamespace(z16="z16")
        rs.option = types.SimpleNamespace(global_time_enabled="global_time_enabled", laser_power="laser_power")
        rs.camera_info = types.SimpleNamespace(serial_number="serial", usb_type_descriptor="usb")
        rs.l500_visual_preset = types.SimpleNamespace()
        rs.pipeline, rs.config = lambda: _FakePipeline(self), lambda: types.SimpleNamespace(
            enable_device=lambda serial: None, enable_stream=lambda *args: None)
        self.module = rs
        self.frame_number = 0


class _FakePipeline:
    def __init__(self, cam):
        self.cam = cam

    def start(self, config):
        cam = self.cam
        sensor = types.SimpleNamespace(
            supports=lambda option: True, get_depth_scale=lambda: 0.00025,
            set_option=lambda option, value: setattr(cam, "global_time", value) if option == "global_time_enabled" else None)
        device = types.SimpleNamespace(first_depth_sensor=lambda: sensor, get_info=lambda info: "f0000000",
                                       supports=lambda info: True)
        intr = types.SimpleNamespace(width=64, height=48, fx=50.0, fy=50.0, ppx=32.0, ppy=24.0,
                                     model=_FakeRealSense._Enum(cam.model), coeffs=cam.coeffs)
        stream = types.SimpleNamespace(as_video_stream_profile=lambda: types.SimpleNamespace(get_intrinsics=lambda: intr))
        return types.SimpleNamespace(get_device=lambda: device, get_stream=lambda kind: stream)

    def wait_for_frames(self, timeout_ms=1000):
        cam = self.cam
        time.sleep(1 / 30)
        captured_wall = time.time() - cam.latency
        cam.frame_number += 1
        if cam.global_time:
            domain, ms = "global_time", captured_wall * 1000.0
        else:
            domain, ms = "hardware_clock", (time.monotonic() - cam.latency) * 1000.0 + 12345.0
        depth = types.SimpleNamespace(
            get_data=lambda: np.zeros((48, 64), np.uint16), get_timestamp=lambda: ms, get_frame_number=lambda: cam.frame_number,
            get_frame_timestamp_domain=lambda: _FakeRealSense._Enum(domain), __bool__=lambda: True)
        return types.SimpleNamespace(get_depth_frame=lambda: depth)

    def stop(self):
        pass


def test_realsense_stamps_frames_when_captured_not_when_delivered(monkeypatch):
    cam = _FakeRealSense(latency=0.04)
    monkeypatch.setitem(sys.modules, "pyrealsense2", cam.module)
    camera = hw.build_driver({"type": "realsense", "width": 64, "height": 48})
    camera.connect()
    try:
        assert cam.global_time == 1.0  # switched on at connect (the L515 ships with it off)
        assert _wait_for(lambda: camera.frames_received >= 3)
        frame = camera.latest()
        assert frame.timestamp_domain == "global_time" and camera.timestamp_domain == "global_time"
        # the 40 ms from capture to delivery count in the frame's age
        assert frame.arrival - frame.timestamp == pytest.approx(0.04, abs=0.01)
        assert camera.distortion_model == "none"
    finally:
        camera.disconnect()


def test_realsense_refuses_a_depth_stream_with_lens_distortion(monkeypatch):
    cam = _FakeRealSense(model="brown_conrady", coeffs=(0.1, -0.02, 0.0, 0.0, 0.0))
    monkeypatch.setitem(sys.modules, "pyrealsense2", cam.module)
    camera = hw.build_driver({"type": "realsense", "width": 64, "height": 48})
    with pytest.raises(DeviceError, match="brown_conrady.*pinhole"):
        camera.connect()
    assert not camera.is_connected
    # the L515's depth reports 'none' with calibration coefficients librealsense does not apply: a pinhole
    cam = _FakeRealSense(model="none", coeffs=(0.1, -0.02, 0.0, 0.0, 0.0))
    monkeypatch.setitem(sys.modules, "pyrealsense2", cam.module)
    camera = hw.build_driver({"type": "realsense", "width": 64, "height": 48})
    camera.connect()
    camera.disconnect()


class _FakeAllegroNode:
    """allegro_hand_ros_v4's PD node behind rospy: limp (zero torque) until its first joint_cmd; it publishes
    positions through its smoothing filter, whose steady-state gain is 0.99."""

    def __init__(self, monkeypatch):
        self.q = np.linspace(0.1, 1.6, 16)
        self.commands, self.limp = [], True
        node = self
        rospy = types.ModuleType("rospy")
        rospy.core = types.SimpleNamespace(is_initialized=lambda: True)
        rospy.Time = types.SimpleNamespace(now=lambda: 0.0)

        class Publisher:
            def __init__(self, topic, msg_type, queue_size=1):
                pass

            def get_num_connections(self):
                return 1

            def publish(self, msg):
                node.commands.append(np.array(msg.position))
                node.limp = False

            def unregister(self):
                pass

        class Subscriber:
            def __init__(self, topic, msg_type, callback, queue_size=1):
                msg = msg_type()
                msg.name, msg.position, msg.velocity = list(hw.ALLEGRO_JOINT_NAMES), list(0.99 * node.q), [0.0] * 16
                callback(msg)

            def unregister(self):
                pass

        rospy.Publisher, rospy.Subscriber = Publisher, Subscriber
        rosgraph = types.ModuleType("rosgraph")
        rosgraph.Master = lambda name: types.SimpleNamespace(is_online=lambda: True)
        msg_module = types.ModuleType("sensor_msgs.msg")
        msg_module.JointState = lambda: types.SimpleNamespace(header=types.SimpleNamespace(stamp=None), name=[],
                                                              position=[], velocity=[])
        sensor_msgs = types.ModuleType("sensor_msgs")
        sensor_msgs.msg = msg_module
        for module in (rospy, rosgraph, sensor_msgs, msg_module):
            monkeypatch.setitem(sys.modules, module.__name__, module)


def test_allegro_connect_holds_the_hand_and_reads_through_the_nodes_filter(monkeypatch):
    node = _FakeAllegroNode(monkeypatch)
    hand = hw.build_driver(SPECS["allegro_ros"])
    hand.connect()
    assert not node.limp  # the first command went out at connect: the PD node holds the fingers
    # the node drives its filtered position (0.99 of the real one) to the command: at connect, where it is
    np.testing.assert_allclose(node.commands[0], 0.99 * node.q)
    np.testing.assert_allclose(hand.get_state().position, node.q)  # the filter's 0.99 gain is undone
    hand.send_target(node.q + 0.1)
    np.testing.assert_allclose(node.commands[-1], 0.99 * (node.q + 0.1))
    hand.hold()  # the last target again (a grasp squeezes by aiming inside the object)
    np.testing.assert_allclose(node.commands[-1], 0.99 * (node.q + 0.1))
    hand.disconnect()
