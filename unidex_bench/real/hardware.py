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
"""

from __future__ import annotations

import importlib
import inspect
import threading
import time
from collections.abc import Mapping

import numpy as np

from unidex_bench.agents.target_shaping import PANDA_LIMITS, PANDA_MAX_VELOCITY, JointLimits, shaping_limits
from unidex_bench.real.drivers import (
    TACTILE_MAX_COUNT,
    ArmDriver,
    CameraIntrinsics,
    DepthCameraDriver,
    DepthFrame,
    Device,
    DeviceError,
    HandDriver,
    JointState,
    TactileDriver,
    TactileFrame,
)
from unidex_bench.real.safety import STEP_CAP_FRACTION

PANDA_JOINT_NAMES = [f"panda_joint{i}" for i in range(1, 8)]
# allegro_hand_ros's order: index 0-3, middle 4-7, ring 8-11, thumb 12-15 (also the twin's).
ALLEGRO_JOINT_NAMES = [f"joint_{i}.0" for i in range(16)]

# The Panda's joint speed limits (rad/s, datasheet; panda-py plans its moves with these).
_PANDA_MAX_JOINT_SPEED = np.array(PANDA_MAX_VELOCITY)
# How fast a driver brakes a streamed motion it must stop (a late tick, a hold): the loop's acceleration cap.
_ARM_BRAKING_DECELERATION = STEP_CAP_FRACTION * np.array(PANDA_LIMITS.acceleration)

_REAL_EXTRA = "pip install 'unidex-bench[real]'"
_DOCS = "docs/real_robot_drivers.md"


def _import_library(module: str, install: str, in_extra: bool = True):
    """Import ``module`` for a driver, or raise a DeviceError saying how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        extra = (f"or every real-robot driver with `{_REAL_EXTRA}`" if in_extra else
                 f"it is not in `{_REAL_EXTRA}`, which installs panda-python for a Panda")
        raise DeviceError(
            f"the Python module {module!r} is not available ({e}): install it with `{install}` ({extra}); see {_DOCS}"
        ) from e


def _checked_vector(q, n: int, what: str) -> np.ndarray:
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


def _checked_speed(max_speed) -> float:
    try:
        speed = float(max_speed)
    except (TypeError, ValueError):
        speed = float("nan")
    if not np.isfinite(speed) or speed <= 0:
        raise DeviceError(f"max_speed must be a positive number of rad/s, got {max_speed!r}")
    return speed


# ------------------------------------------------------------------------------------------- arms
def _checked_plan(positions, velocities, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A tick's shaped substeps as two finite (substeps, n) float64 arrays, or a DeviceError."""
    p, v = np.asarray(positions, dtype=np.float64), np.asarray(velocities, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != n or v.shape != p.shape or len(p) == 0:
        raise DeviceError(f"a plan is (substeps, {n}) positions and velocities, got {p.shape} and {v.shape}")
    if not (np.isfinite(p).all() and np.isfinite(v).all()):
        raise DeviceError("a plan has non-finite positions or velocities")
    return p, v


def _franka_joint_state(state, clock: DeviceClock) -> JointState:
    """A libfranka ``RobotState`` (panda-py's or franky's) as a JointState stamped by the robot's clock
    (``RobotState.time``, a ``Duration``), or at arrival where a state has no time."""
    now = time.monotonic()
    t = getattr(state, "time", None)
    if t is not None:
        now = clock.to_monotonic(float(t.to_sec()) if hasattr(t, "to_sec") else float(t), now)
    return JointState(position=np.array(state.q, dtype=np.float64), velocity=np.array(state.dq, dtype=np.float64),
                      timestamp=now)


def braking_plan(position, velocity, deceleration, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Substeps (positions, velocities), each (k, joints), from moving at ``velocity`` at ``position`` to
    rest, every joint's speed falling by ``deceleration x dt`` per substep; at rest: one substep, there."""
    q, v = np.array(position, dtype=np.float64), np.array(velocity, dtype=np.float64)
    step = np.broadcast_to(np.asarray(deceleration, dtype=np.float64) * dt, v.shape)
    positions, velocities = [], []
    while np.any(v != 0.0) and len(positions) < 10_000:
        v = np.sign(v) * np.maximum(np.abs(v) - step, 0.0)
        q = q + v * dt
        positions.append(q.copy())
        velocities.append(v.copy())
    if not positions:
        positions, velocities = [q], [v]
    return np.array(positions), np.array(velocities)


class PlanStreamer:
    """Hands one tick's shaped substeps to a streaming controller at their times, from its own thread.

    ``submit`` starts a plan: substep i is sent ``i x dt`` after it, as the simulator's physics substeps
    apply it, each position with its velocity; a newer plan preempts the rest of an older one. A plan that
    ends with no successor one substep later (a late tick) is followed by a brake from its last substep
    (``braking_plan`` at ``deceleration``), so the arm never coasts on the last velocity it was given;
    ``brake`` starts that brake at once (the driver's ``hold``), ``cancel`` stops streaming. Sends happen
    under the same lock as ``cancel``, so no substep of a cancelled plan follows it. Written here because
    no library streams a 100 Hz plan into panda-py's 1 kHz controller; franky plans its own motions."""

    def __init__(self, send, dt: float, deceleration, name: str = "plan-streamer"):
        self.send, self.dt, self.deceleration = send, float(dt), np.asarray(deceleration, dtype=np.float64)
        self.error: Exception | None = None  # the first error of a send, raised by the next submit
        self.late_brakes = 0  # plans that ended with no successor in time
        self.last_sent: tuple[np.ndarray, np.ndarray] | None = None
        self._cond = threading.Condition()
        self._plan = None
        self._generation = 0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        with self._cond:
            if self.error is not None:
                error, self.error = self.error, None
                raise DeviceError(f"streaming the last plan failed: {error}") from error
            self._start(positions, velocities, brake_after=True)

    def _start(self, positions, velocities, brake_after: bool) -> None:
        self._generation += 1
        self._plan = (positions, velocities, time.monotonic(), self._generation, brake_after)
        self._cond.notify_all()

    def brake(self) -> bool:
        """Brake from the last substep sent, at once; False (nothing started) when that was at rest."""
        with self._cond:
            if self.last_sent is None or not np.any(self.last_sent[1]):
                return False
            self._start(*braking_plan(*self.last_sent, self.deceleration, self.dt), brake_after=False)
            return True

    def cancel(self, then=None) -> None:
        """Stop streaming; ``then()`` runs under the lock, before any later substep could."""
        with self._cond:
            self._generation += 1
            self._plan = None
            if then is not None:
                then()
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._closed, self._plan = True, None
            self._cond.notify_all()
        self._thread.join(timeout=1.0)

    def _stream(self, positions, velocities, t0: float, generation: int) -> bool:
        """Send every substep at its time; False when preempted, cancelled, closed or failed."""
        for i in range(len(positions)):
            with self._cond:
                if not self._wait_until(t0 + i * self.dt, generation):
                    return False
                try:
                    self.send(positions[i], velocities[i])
                except Exception as e:  # noqa: BLE001 - raised to the loop by its next submit
                    self.error = e
                    return False
                self.last_sent = (np.array(positions[i]), np.array(velocities[i]))
        return True

    def _wait_until(self, t: float, generation: int) -> bool:
        """(Under the lock.) Wait until ``t``; False if a newer plan, a cancel or close came first."""
        self._cond.wait_for(lambda: self._generation != generation or self._closed,
                            timeout=max(0.0, t - time.monotonic()))
        return self._generation == generation and not self._closed

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._plan is not None or self._closed)
                if self._closed:
                    return
                positions, velocities, t0, generation, brake_after = self._plan
                self._plan = None
            if not self._stream(positions, velocities, t0, generation) or not brake_after:
                continue
            with self._cond:
                # the next tick's plan is due one substep after this one's last: brake if it is late
                if not self._wait_until(t0 + len(positions) * self.dt, generation) or not np.any(self.last_sent[1]):
                    continue
                self.late_brakes += 1
                self._start(*braking_plan(*self.last_sent, self.deceleration, self.dt), brake_after=False)


class PandaPyArm(ArmDriver):
    """Franka Panda (FER) or FR3 through panda-py (``panda-python``), a torque controller at 1 kHz.

    Install: ``pip install panda-python==1.1.1`` (the ``real`` extra): its PyPI wheels bundle libfranka
    0.9.2, the one for a Panda with system version >= 4.2.1 (robot server version 5); an FR3 needs the
    wheel for its libfranka from panda-py's GitHub releases.
    Connect: the workstation is cabled to the Control's FCI port (e.g. robot ``172.16.0.2``, PC
    ``172.16.0.1/24``); in Desk (``https://<robot>``) open the brakes and activate FCI. That can
    be scripted with ``panda_py.Desk(hostname, username, password)``, ``.unlock()``,
    ``.activate_fci()``, or the ``panda-unlock <host> <user> <password>`` command (both steps); this
    driver does not touch Desk.

    Streaming: ``connect()`` starts a ``panda_py.controllers.JointPosition`` (joint PD, ``tau = K (q_d -
    q) + D (dq_d - dq)``) holding the current position. ``send_plan`` streams the loop's shaped substeps
    through a ``PlanStreamer``: every 10 ms a position target with its velocity (``set_control(q,
    dq)``), so the arm moves as the simulated drives do instead of stopping at every 20 Hz target;
    ``send_target`` sends one target at rest. ``filter_coeff`` is the controller's per-millisecond
    low-pass on the targets (0.1 smooths each 10 ms substep over about 10 ms).

    Faults: panda-py's control loop runs in its own thread; a reflex ends it, is stored, and surfaces
    only through ``raise_error()`` (which clears it), while ``get_state()`` keeps returning the loop's
    last state. This driver polls it on every call, keeps the fault, stops the dead loop so the robot's
    state is read again, and refuses commands with DeviceError until ``recover()``.
    ``move_to_joint_position`` returns False after a reflex instead of raising: ``move_to`` raises.
    panda-py runs libfranka's automatic error recovery whenever it starts a controller or a motion, so
    this driver starts neither while a fault is kept or the robot reports an error mode: clearing a
    reflex is the operator's ``recover()`` alone. States are stamped from the robot's clock
    (``RobotState.time``), so a frozen state ages and the loop's joint-age watchdog fires.
    """

    joint_names = list(PANDA_JOINT_NAMES)

    def __init__(
        self,
        hostname: str,
        filter_coeff: float = 0.1,
        stiffness: list | None = None,
        damping: list | None = None,
        realtime: bool = False,
        move_tolerance: float = 0.05,
        substep_s: float = 0.01,
    ):
        if not hostname:
            raise ValueError("PandaPyArm needs the robot's FCI hostname or IP address")
        if not 0.0 < float(filter_coeff) <= 1.0:
            raise ValueError(f"filter_coeff must be in (0, 1], got {filter_coeff}")
        if float(substep_s) <= 0:
            raise ValueError(f"substep_s must be positive, got {substep_s}")
        self.hostname = str(hostname)
        self.filter_coeff = float(filter_coeff)
        self.stiffness = None if stiffness is None else [float(k) for k in stiffness]
        self.damping = None if damping is None else [float(d) for d in damping]
        self.realtime = bool(realtime)  # libfranka's RealtimeConfig: Enforce needs a PREEMPT_RT kernel
        self.move_tolerance = float(move_tolerance)
        self.substep_s = float(substep_s)  # the plan's substep, the simulator's physics step
        self._panda = None
        self._controllers = None
        self._ctrl = None  # the running JointPosition controller; None while not streaming
        self._streamer: PlanStreamer | None = None
        self._fault: str | None = None
        self._clock = DeviceClock()

    @property
    def is_connected(self) -> bool:
        return self._panda is not None

    def connect(self) -> None:
        if self.is_connected:
            return
        panda_py = _import_library("panda_py", "pip install panda-python==1.1.1")
        controllers = _import_library("panda_py.controllers", "pip install panda-python==1.1.1")
        libfranka = _import_library("panda_py.libfranka", "pip install panda-python==1.1.1")
        rt = libfranka.RealtimeConfig.kEnforce if self.realtime else libfranka.RealtimeConfig.kIgnore
        try:
            panda = panda_py.Panda(self.hostname, realtime_config=rt)
        except Exception as e:
            raise DeviceError(
                f"cannot connect to the Panda at {self.hostname}: {e}. Check the cable to the FCI port, "
                "that the brakes are open and FCI is active in Desk, and that the wheel's libfranka "
                "matches the robot's system version (panda-python's PyPI wheel: libfranka 0.9.2, a Panda)"
            ) from e
        self._panda, self._controllers, self._fault = panda, controllers, None
        self._clock.reset()
        self._streamer = PlanStreamer(self._set_control, self.substep_s, _ARM_BRAKING_DECELERATION, name="panda-py-plan")
        error = self._robot_error()
        if error:
            # Connected, but not streaming: starting a controller would clear the error unseen.
            self._fault = f"the robot reports {error} at connect"
            return
        try:
            self._start_streaming()
        except DeviceError:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        if self._streamer is not None:
            self._streamer.close()
            self._streamer = None
        if self._panda is not None:
            try:
                self._panda.stop_controller()
            except Exception:  # the loop may already have died; nothing left to stop
                pass
        self._panda = self._ctrl = None

    def _robot_error(self) -> str:
        """The robot's error ('' if none), read before a controller or motion starts: an error mode, or
        error flags set in ``current_errors`` (libfranka's ``Errors``, true when any flag is; panda-py binds
        its ``__bool__`` and its ``__repr__`` lists the flags set)."""
        state = self._panda.get_state()
        mode = str(getattr(state, "robot_mode", ""))
        problems = [f"robot mode {mode}"] if mode.split(".")[-1] in ("kReflex", "kOther") else []
        errors = getattr(state, "current_errors", None)
        if errors is not None and bool(errors):
            problems.append(f"errors {errors!r}")
        return " with ".join(problems)

    def _start_streaming(self) -> None:
        kwargs = {"filter_coeff": self.filter_coeff}
        if self.stiffness is not None:
            kwargs["stiffness"] = _checked_vector(self.stiffness, 7, "stiffness")
        if self.damping is not None:
            kwargs["damping"] = _checked_vector(self.damping, 7, "damping")
        try:
            ctrl = self._controllers.JointPosition(**kwargs)
            self._panda.start_controller(ctrl)  # its target starts at the measured position
        except Exception as e:
            raise DeviceError(f"cannot start panda-py's JointPosition controller: {e}") from e
        self._ctrl = ctrl

    def _poll_fault(self) -> None:
        """Keep an error panda-py's loop stored (``raise_error`` hands it over once, then forgets it)."""
        try:
            self._panda.raise_error()
        except Exception as e:
            self._fault = str(e) or type(e).__name__
            if self._ctrl is not None:
                self._ctrl = None
                try:
                    self._panda.stop_controller()  # joins the dead loop: get_state reads the robot again
                except Exception:
                    pass

    def _require_no_fault(self) -> None:
        self._poll_fault()
        if self._fault is not None:
            raise DeviceError(f"the Panda's control loop stopped ({self._fault}): call recover() first")

    def get_state(self) -> JointState:
        self._require_connected()
        self._require_no_fault()
        return _franka_joint_state(self._panda.get_state(), self._clock)

    def _set_control(self, q: np.ndarray, dq: np.ndarray) -> None:
        ctrl = self._ctrl
        if ctrl is None:
            raise DeviceError("the Panda stopped streaming")
        ctrl.set_control(q, dq)

    def send_target(self, q: np.ndarray) -> None:
        self._require_connected()
        q = _checked_vector(q, 7, "arm target")
        self.send_plan(q[None], np.zeros((1, 7)))

    def send_plan(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        self._require_connected()
        positions, velocities = _checked_plan(positions, velocities, 7)
        self._require_no_fault()
        if self._ctrl is None:
            raise DeviceError("the Panda is not streaming: call recover() first")
        self._streamer.submit(positions, velocities)

    def move_to(self, q: np.ndarray, max_speed: float) -> None:
        self._require_connected()
        q = _checked_vector(q, 7, "arm target")
        speed = _checked_speed(max_speed)
        self._require_no_fault()
        error = self._robot_error()
        if error:  # move_to_joint_position would run the automatic error recovery first
            self._fault = error
            raise DeviceError(f"the Panda reports {error}: call recover() first")
        # panda-py scales every joint's limit by speed_factor, so the fastest limit bounds them all.
        speed_factor = min(1.0, speed / float(_PANDA_MAX_JOINT_SPEED.max()))
        self._streamer.cancel()
        self._ctrl = None  # move_to_joint_position stops the streaming controller first
        try:
            reached = self._panda.move_to_joint_position(q, speed_factor=speed_factor)
        except Exception as e:
            self._fault = str(e)
            raise DeviceError(f"the Panda's move_to failed: {e}") from e
        if not reached:  # a reflex ended the motion: panda-py stored it and returned False
            self._poll_fault()
            self._fault = self._fault or "move_to_joint_position did not reach its goal"
            raise DeviceError(f"the Panda's move_to stopped ({self._fault}): call recover() first")
        self._start_streaming()
        error = float(np.max(np.abs(self.get_state().position - q)))
        if error > self.move_tolerance:
            raise DeviceError(f"the Panda stopped {error:.3f} rad from the move_to target "
                              f"(tolerance {self.move_tolerance} rad)")

    def hold(self) -> None:
        """Brake from the streamed motion to rest within the loop's acceleration cap (a target at rest at
        once would be a stop in one tick); at rest, hold the measured position."""
        self._require_connected()
        self._poll_fault()
        ctrl = self._ctrl  # the watchdog's thread may clear it meanwhile
        if self._fault is not None or ctrl is None:
            self._streamer.cancel()
            return  # after a reflex the robot has already stopped and holds itself
        if self._streamer.brake():
            return
        q = np.array(self._panda.get_state().q, dtype=np.float64)
        self._streamer.cancel(then=lambda: ctrl.set_control(q, np.zeros(7)))

    def recover(self) -> None:
        self._require_connected()
        self._streamer.cancel()
        try:
            self._panda.stop_controller()  # libfranka cannot recover while a control loop runs
        except Exception:
            pass
        self._ctrl = None
        try:
            self._panda.raise_error()  # drop the stored error of the stopped loop
        except Exception:
            pass
        try:
            self._panda.recover()
        except Exception as e:
            raise DeviceError(f"the Panda's error recovery failed: {e}") from e
        self._fault = None
        self._start_streaming()


class FrankyArm(ArmDriver):
    """Franka Panda or FR3 through franky (``franky-control``), libfranka's joint position interface.

    Install (not in the ``real`` extra: franky's default wheel is not the one a Panda needs):
    ``pip install franky-control==2.0.0`` bundles libfranka 0.21.x, which only talks to an FR3 with
    system >= 5.9; a Panda (FER, system >= 4.2.1, robot server version 5) needs the libfranka 0.9.2
    build: ``pip install franky-control==2.0.0 --extra-index-url
    https://timschneider42.github.io/franky/whl/by-robot-server-version/5/``. A wrong build fails at
    connect with libfranka's ``IncompatibleVersionException`` (server version vs library version).
    franky wants a PREEMPT_RT kernel and rtprio rights (``realtime=True``, its default);
    ``realtime=False`` passes ``RealtimeConfig.Ignore``. Connect as for panda-py: FCI port, brakes
    open, FCI active in Desk (from Python: ``franky.Desk(host, user, password)``, ``take_control()``,
    ``unlock_brakes()``, ``enable_fci()``; on older system versions ``franky.DeskWebSession``).

    Limits: franky's default joint limits depend on its build (its libfranka 0.9.2 build defaults to
    values above the Panda's: 2.62-5.26 rad/s, 10 rad/s^2 on joint 2), and ``move()`` does not
    rate-limit. ``connect`` sets the robot's velocity, acceleration and jerk limits to the Panda's data
    sheet (``agents.target_shaping``), and ``relative_dynamics_factor`` (the robot-wide share of them
    that Ruckig plans within) may not exceed the loop's step cap (0.875): Ruckig then follows the
    shaped targets (0.7) with room to catch up and stays below the velocity watchdog (0.95).

    Streaming: each ``send_plan`` hands franky a new ``JointWaypointMotion`` toward the tick's last
    shaped substep, ``JointState(q, dq)`` with its velocity (franky stops at a waypoint whose target
    velocity is zero, the default), reached no earlier than the plan's end (``minimum_time``: a moving
    target reached early is held still, a velocity jump), ``return_when_finished=False``,
    asynchronously; franky preempts the running motion and re-plans (same control mode), so the 1 kHz
    loop keeps running. (franky's ``JointImpedanceTracker`` is for references that change every 1 kHz
    cycle; these change at 20 Hz.) When the next plan is a substep late, a timer sends a target at rest
    where the loop's acceleration cap would stop the arm. ``send_target`` sends a target to stop at. ``move_to`` runs one blocking ``JointMotion`` with its
    velocity factor set from ``max_speed``. ``hold`` runs a ``JointStopMotion`` (decelerate within the
    limits and stop; the robot then holds itself). Asynchronous errors are raised by franky on the
    next ``move``: commands then raise DeviceError until ``recover()`` (``recover_from_errors``).
    States are stamped from the robot's clock (``robot.state.time``).
    """

    joint_names = list(PANDA_JOINT_NAMES)

    def __init__(
        self,
        hostname: str,
        relative_dynamics_factor: float = STEP_CAP_FRACTION,
        realtime: bool = True,
        move_tolerance: float = 0.05,
    ):
        if not hostname:
            raise ValueError("FrankyArm needs the robot's FCI hostname or IP address")
        if not 0.0 < float(relative_dynamics_factor) <= STEP_CAP_FRACTION:
            raise ValueError(f"relative_dynamics_factor must be in (0, {STEP_CAP_FRACTION}] (the loop's step cap, "
                             f"as a share of the Panda's limits), got {relative_dynamics_factor}")
        self.hostname = str(hostname)
        self.relative_dynamics_factor = float(relative_dynamics_factor)
        self.realtime = bool(realtime)
        self.move_tolerance = float(move_tolerance)
        self.substep_s = 0.01  # the plans' substep (the simulator's physics step)
        self.applied_limits = PANDA_LIMITS  # the limits set on the robot at connect
        self.lagging_joints: list[int] = []  # joints whose applied limits are below the shaper's
        self.late_brakes = 0
        self._late_timer: threading.Timer | None = None
        self._franky = None
        self._robot = None
        self._fault: str | None = None
        self._clock = DeviceClock()

    @property
    def is_connected(self) -> bool:
        return self._robot is not None

    def connect(self) -> None:
        if self.is_connected:
            return
        franky = _import_library("franky", "pip install franky-control==2.0.0, for a Panda from franky's index for "
                                 "robot server version 5", in_extra=False)
        rt = franky.RealtimeConfig.Enforce if self.realtime else franky.RealtimeConfig.Ignore
        try:
            robot = franky.Robot(self.hostname, realtime_config=rt)
        except Exception as e:
            hint = (" franky's default wheel (libfranka 0.21) talks to an FR3 only; for a Panda install the build for "
                    "robot server version 5 (see docs/real_robot_drivers.md)") if "version" in str(e).lower() else ""
            raise DeviceError(
                f"cannot connect to the Franka at {self.hostname} through franky: {e}.{hint} Check the FCI "
                "cable, brakes and FCI in Desk, the wheel's libfranka against the robot's server "
                "version, and (with realtime=True) the PREEMPT_RT kernel and rtprio limits"
            ) from e
        try:
            self.applied_limits = self._set_panda_limits(robot)
            robot.relative_dynamics_factor = self.relative_dynamics_factor
        except Exception as e:
            raise DeviceError(f"cannot set the Franka's joint limits through franky: {e}") from e
        self._franky, self._robot, self._fault = franky, robot, None
        self._clock.reset()
        # franky's libfranka 0.9.2 build allows at most 10 rad/s^2 and 5000 rad/s^3 on every joint: below
        # what the shaper asks of joints 1 and 5-7, which then follow the shaped targets late.
        followed = self.applied_limits.scaled(self.relative_dynamics_factor)
        shaped = shaping_limits()
        self.lagging_joints = [j for j in range(7) if any(
            getattr(followed, k)[j] < getattr(shaped, k)[j] - 1e-9 for k in ("velocity", "acceleration", "jerk"))]

    @staticmethod
    def _set_panda_limits(robot) -> JointLimits:
        """The Panda data sheet's limits, or franky's maximum where that is lower (franky refuses more)."""
        applied = {}
        for key, name, limit in (("velocity", "joint_velocity_limit", PANDA_LIMITS.velocity),
                                 ("acceleration", "joint_acceleration_limit", PANDA_LIMITS.acceleration),
                                 ("jerk", "joint_jerk_limit", PANDA_LIMITS.jerk)):
            dynamics = getattr(robot, name)
            value = np.minimum(np.asarray(limit, dtype=np.float64), np.asarray(dynamics.max, dtype=np.float64))
            dynamics.set(value.tolist())
            applied[key] = tuple(float(x) for x in value)
        return JointLimits(**applied)

    def disconnect(self) -> None:
        self._cancel_late_brake()
        if self._robot is not None:
            try:
                self.hold()
            except Exception:
                pass
        self._robot = None

    def _move(self, motion, asynchronous: bool) -> None:
        if self._fault is not None:
            raise DeviceError(f"the Franka stopped with an error ({self._fault}): call recover() first")
        try:
            self._robot.move(motion, asynchronous=asynchronous)
        except Exception as e:  # franky re-raises here what went wrong in its control thread
            self._fault = str(e)
            raise DeviceError(f"the Franka refused or aborted a motion: {e}; call recover()") from e

    def get_state(self) -> JointState:
        self._require_connected()
        return _franka_joint_state(self._robot.state, self._clock)

    def send_target(self, q: np.ndarray) -> None:
        self._require_connected()
        q = _checked_vector(q, 7, "arm target")
        self.send_plan(q[None], np.zeros((1, 7)))

    def send_plan(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        self._require_connected()
        positions, velocities = _checked_plan(positions, velocities, 7)
        f = self._franky
        self._cancel_late_brake()
        target = f.JointState(positions[-1], velocities[-1])  # arrive moving on, not stopped
        # Arrive when the plan does, not earlier: a moving target reached early is then held still, a
        # velocity jump the robot answers with a reflex.
        duration_ms = max(1, int(round(1e3 * len(positions) * self.substep_s)))
        waypoint = f.JointWaypoint(target, minimum_time=f.Duration(duration_ms))
        self._move(f.JointWaypointMotion([waypoint], return_when_finished=False), asynchronous=True)
        if np.any(velocities[-1]):
            # If the next tick's plan is late (one substep after this one ends), stop within the cap.
            timer = threading.Timer(1e-3 * duration_ms + self.substep_s, self._late_brake,
                                    args=(positions[-1], velocities[-1]))
            timer.daemon = True
            self._late_timer = timer
            timer.start()

    def _cancel_late_brake(self) -> None:
        timer, self._late_timer = self._late_timer, None
        if timer is not None:
            timer.cancel()

    def _late_brake(self, position: np.ndarray, velocity: np.ndarray) -> None:
        """From the timer's thread: the loop's next target is late; a target at rest where braking from
        the last one at the acceleration cap would stop (Ruckig decelerates to it within the limits)."""
        stop = braking_plan(position, velocity, self._braking_deceleration(), self.substep_s)[0][-1]
        try:
            self._move(self._franky.JointMotion(self._franky.JointState(stop), return_when_finished=False),
                       asynchronous=True)
        except Exception:  # noqa: BLE001 - a fault (kept by _move): the loop sees it on its next command
            pass
        self.late_brakes += 1

    def _braking_deceleration(self) -> np.ndarray:
        return np.minimum(_ARM_BRAKING_DECELERATION, self.relative_dynamics_factor * np.asarray(self.applied_limits.acceleration))

    def move_to(self, q: np.ndarray, max_speed: float) -> None:
        self._require_connected()
        q = _checked_vector(q, 7, "arm target")
        speed = _checked_speed(max_speed)
        self._cancel_late_brake()
        f = self._franky
        # Factors multiply (robot x motion): the motion's share that keeps every joint under max_speed.
        v_max = float(np.max(np.asarray(self._robot.joint_velocity_limit.get(), dtype=np.float64)))  # as set at connect
        robot_factor = float(self._robot.relative_dynamics_factor.velocity)
        factor = float(min(1.0, speed / (v_max * robot_factor)))
        limits = f.RelativeDynamicsFactor(factor, factor, factor)  # velocity, acceleration, jerk
        motion = f.JointMotion(f.JointState(q), relative_dynamics_factor=limits)
        self._move(motion, asynchronous=False)  # preempts the streaming motion and blocks until done
        error = float(np.max(np.abs(self.get_state().position - q)))
        if error > self.move_tolerance:
            raise DeviceError(f"the Franka stopped {error:.3f} rad from the move_to target "
                              f"(tolerance {self.move_tolerance} rad)")

    def hold(self) -> None:
        self._require_connected()
        self._cancel_late_brake()
        if self._fault is None and self._robot.is_in_control:
            self._move(self._franky.JointStopMotion(), asynchronous=False)

    def recover(self) -> None:
        self._require_connected()
        self._cancel_late_brake()
        try:
            if self._robot.is_in_control:
                self._robot.stop()
            self._robot.join_motion()  # collects (and drops) the error of the aborted motion
        except Exception:
            pass
        try:
            ok = self._robot.recover_from_errors()
        except Exception as e:
            raise DeviceError(f"the Franka's error recovery failed: {e}") from e
        if not ok:
            raise DeviceError("the Franka still reports errors after recovery: check Desk and the E-stop")
        self._fault = None


# ----------------------------------------------------------------------------------------- camera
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
        rs = _import_library("pyrealsense2", "pip install pyrealsense2==2.54.2.5684")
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


# ------------------------------------------------------------------------------------------- hand
def _joint_message_to_order(names, position, velocity, joint_names: list[str]):
    """Positions and velocities of a sensor_msgs/JointState in the order of ``joint_names``.

    By name when the message names its joints, by index otherwise. Returns ``(q, dq)`` or a string
    saying why the message cannot be used.
    """
    position = np.asarray(position, dtype=np.float64)
    velocity = np.asarray(velocity, dtype=np.float64)
    n = len(joint_names)
    if len(names):
        if len(names) != len(position):
            return f"the message has {len(names)} names but {len(position)} positions"
        index = {str(name): i for i, name in enumerate(names)}
        missing = [j for j in joint_names if j not in index]
        if missing:
            return f"the message lacks the joints {missing}"
        order = [index[j] for j in joint_names]
    elif len(position) == n:
        order = list(range(n))
    else:
        return f"the message has {len(position)} unnamed positions, expected {n}"
    q = position[order]
    dq = velocity[order] if len(velocity) == len(position) else np.zeros(n)
    return q, dq


class AllegroRosHand(HandDriver):
    """Allegro hand (v4, 16 joints) through ROS 1 (``rospy``) and the allegro_hand_ros controller nodes.

    Install: on the machine with the hand's PCAN-USB adapter, ROS Noetic (``ros-noetic-ros-base``),
    the PEAK PCAN driver, and allegro_hand_ros v4 (``allegro_hand_controllers``) built in a catkin
    workspace. This process needs ``rospy`` and ``sensor_msgs`` (not on PyPI: ROS's apt packages
    ``ros-noetic-rospy ros-noetic-sensor-msgs`` are for Ubuntu 20.04's Python 3.8, so for this
    project's Python use RoboStack's conda packages of the same names; see the docs).
    Connect: start ``roscore`` and ``roslaunch allegro_hand_controllers allegro_hand.launch HAND:=right
    CONTROLLER:=pd KEYBOARD:=false`` (JSP_GUI must stay false: it publishes on the same command topic);
    set ``ROS_MASTER_URI`` (and ``ROS_IP``) here.

    Topics (``topic_prefix`` is ``/allegroHand_<NUM>``): ``<prefix>/joint_states`` in,
    ``<prefix>/joint_cmd`` out, both sensor_msgs/JointState. The controllers read the command's
    ``position`` by index (all 16, no ``effort``: with both the node warns and keeps its last torques),
    in allegro_hand_ros's order, which is ``joint_names``.

    What the PD node does that a driver must answer: it applies zero torque (the hand is limp) until
    the first ``joint_cmd`` arrives, so ``connect`` sends the measured position as the first command;
    it publishes positions through its smoothing filter (``f = 0.6 f + 0.198 (q_prev + q)``, a
    steady-state gain of 0.99: a joint at 1.5 rad reads 1.485) and drives that filtered position to the
    command, so reported positions and velocities are divided by ``state_filter_gain`` and commands
    multiplied by it (1.0 for a node without that filter); the filter's lag (two of the node's cycles on
    a ramp) stays. ``effort`` in its states is the commanded torque, not a measurement.
    ``move_to`` interpolates targets at ``command_rate`` Hz at a bounded joint speed (blocking);
    ``hold`` re-sends the last target (a grasp squeezes by aiming inside the object), or the measured
    position before any target.
    """

    joint_names = list(ALLEGRO_JOINT_NAMES)

    def __init__(
        self,
        topic_prefix: str = "/allegroHand_0",
        node_name: str = "unidex_bench",
        connect_timeout: float = 5.0,
        command_rate: float = 50.0,
        state_filter_gain: float = 0.99,
    ):
        if not 0.5 <= float(state_filter_gain) <= 1.0:
            raise ValueError(f"state_filter_gain is the node's steady-state filter gain in [0.5, 1], got {state_filter_gain}")
        self.state_filter_gain = float(state_filter_gain)
        self.topic_prefix = "/" + str(topic_prefix).strip("/")
        self.node_name = str(node_name)
        self.connect_timeout = float(connect_timeout)
        if float(command_rate) <= 0:
            raise ValueError(f"command_rate must be positive, got {command_rate}")
        self.command_rate = float(command_rate)
        self._rospy = None
        self._msg_type = None
        self._pub = None
        self._sub = None
        self._lock = threading.Lock()
        self._state: JointState | None = None
        self._state_error = ""
        self._last_target: np.ndarray | None = None

    @property
    def state_topic(self) -> str:
        return f"{self.topic_prefix}/joint_states"

    @property
    def command_topic(self) -> str:
        return f"{self.topic_prefix}/joint_cmd"

    @property
    def is_connected(self) -> bool:
        return self._pub is not None

    def connect(self) -> None:
        if self.is_connected:
            return
        install = "ROS Noetic's ros-noetic-rospy and ros-noetic-sensor-msgs (apt or RoboStack conda)"
        rospy = _import_library("rospy", install)
        rosgraph = _import_library("rosgraph", install)
        msg = _import_library("sensor_msgs.msg", install)
        if not rosgraph.Master(f"/{self.node_name}").is_online():
            raise DeviceError("no ROS master is reachable: start roscore and set ROS_MASTER_URI (and ROS_IP)")
        if not rospy.core.is_initialized():
            # disable_signals: the deployment loop keeps its own Ctrl-C handling.
            rospy.init_node(self.node_name, anonymous=True, disable_signals=True)
        self._rospy, self._msg_type = rospy, msg.JointState
        self._state, self._state_error = None, ""
        self._pub = rospy.Publisher(self.command_topic, msg.JointState, queue_size=1)
        self._sub = rospy.Subscriber(self.state_topic, msg.JointState, self._on_state, queue_size=1)
        # Wait for the first state and for the controller to subscribe, else the first commands are lost.
        deadline = time.monotonic() + self.connect_timeout
        while time.monotonic() < deadline and (self._state is None or self._pub.get_num_connections() == 0):
            time.sleep(0.02)
        problem = ""
        if self._state is None:
            problem = f"no message on {self.state_topic}" + (f" ({self._state_error})" if self._state_error else "")
        elif self._pub.get_num_connections() == 0:
            problem = f"nobody subscribes to {self.command_topic}"
        if problem:
            self.disconnect()
            raise DeviceError(f"the Allegro hand is not answering within {self.connect_timeout} s: {problem}. "
                              "Is allegro_hand.launch running with this NUM (topic_prefix)?")
        # The PD node holds nothing until its first command: hold where the fingers are.
        self._last_target = None
        self._publish(self.get_state().position)

    def _on_state(self, msg) -> None:
        # Runs in rospy's receive thread.
        arrival = time.monotonic()
        result = _joint_message_to_order(msg.name, msg.position, msg.velocity, self.joint_names)
        with self._lock:
            if isinstance(result, str):
                self._state_error = f"{self.state_topic}: {result}"
            else:
                gain = self.state_filter_gain
                self._state = JointState(position=result[0] / gain, velocity=result[1] / gain, timestamp=arrival)
                self._state_error = ""

    def disconnect(self) -> None:
        # rospy cannot shut its node down and init again in one process: only drop the topics.
        for handle in (self._sub, self._pub):
            if handle is not None:
                try:
                    handle.unregister()
                except Exception:
                    pass
        self._pub = self._sub = None

    def get_state(self) -> JointState:
        self._require_connected()
        with self._lock:
            state, error = self._state, self._state_error
        if error:
            raise DeviceError(f"unusable Allegro joint state: {error}")
        if state is None:
            raise DeviceError(f"no Allegro joint state received on {self.state_topic}")
        return state

    def _publish(self, q: np.ndarray) -> None:
        self._last_target = np.array(q, dtype=np.float64)
        msg = self._msg_type()
        msg.header.stamp = self._rospy.Time.now()
        msg.name = list(self.joint_names)
        # The node's PD drives its filtered position (the gain times the real one) to the command.
        msg.position = [float(x) * self.state_filter_gain for x in q]  # no effort: position + effort is refused
        self._pub.publish(msg)

    def send_target(self, q: np.ndarray) -> None:
        self._require_connected()
        self._publish(_checked_vector(q, 16, "hand target"))

    def move_to(self, q: np.ndarray, max_speed: float) -> None:
        self._require_connected()
        q = _checked_vector(q, 16, "hand target")
        speed = _checked_speed(max_speed)
        start = self.get_state().position
        duration = float(np.max(np.abs(q - start))) / speed
        steps = max(1, int(np.ceil(duration * self.command_rate)))
        for k in range(1, steps + 1):
            self._publish(start + (q - start) * (k / steps))
            time.sleep(1.0 / self.command_rate)

    def hold(self) -> None:
        # Keep the last target, not the measured position: a grasp squeezes by aiming inside the object,
        # so re-sending where the fingers are would let a held object slip out.
        self._require_connected()
        self._publish(self._last_target if self._last_target is not None else self.get_state().position)


# ---------------------------------------------------------------------------------------- tactile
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
        serial = _import_library("serial", "pip install pyserial")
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


# --------------------------------------------------------------------------------------- registry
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
