"""The Franka Panda or FR3 through franky."""

from __future__ import annotations

import threading

import numpy as np

from unidex_bench.agents.target_shaping import PANDA_LIMITS, JointLimits, shaping_limits
from unidex_bench.real.drivers import ArmDriver, DeviceError, JointState
from unidex_bench.real.hardware.common import PANDA_JOINT_NAMES, DeviceClock, checked_speed, checked_vector, import_library
from unidex_bench.real.hardware.franka import ARM_BRAKING_DECELERATION, braking_plan, checked_plan, franka_joint_state
from unidex_bench.real.safety import STEP_CAP_FRACTION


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
        franky = import_library("franky", "pip install franky-control==2.0.0, for a Panda from franky's index for "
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
        return franka_joint_state(self._robot.state, self._clock)

    def send_target(self, q: np.ndarray) -> None:
        self._require_connected()
        q = checked_vector(q, 7, "arm target")
        self.send_plan(q[None], np.zeros((1, 7)))

    def send_plan(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        self._require_connected()
        positions, velocities = checked_plan(positions, velocities, 7)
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
        return np.minimum(ARM_BRAKING_DECELERATION, self.relative_dynamics_factor * np.asarray(self.applied_limits.acceleration))

    def move_to(self, q: np.ndarray, max_speed: float) -> None:
        self._require_connected()
        q = checked_vector(q, 7, "arm target")
        speed = checked_speed(max_speed)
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
