"""The Franka Panda through panda-py."""

from __future__ import annotations

import numpy as np

from unidex_bench.real.drivers import ArmDriver, DeviceError, JointState
from unidex_bench.real.hardware.common import PANDA_JOINT_NAMES, DeviceClock, checked_speed, checked_vector, import_library
from unidex_bench.real.hardware.franka import (ARM_BRAKING_DECELERATION, PANDA_MAX_JOINT_SPEED, PlanStreamer, checked_plan,
                                               franka_joint_state)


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
        panda_py = import_library("panda_py", "pip install panda-python==1.1.1")
        controllers = import_library("panda_py.controllers", "pip install panda-python==1.1.1")
        libfranka = import_library("panda_py.libfranka", "pip install panda-python==1.1.1")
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
        self._streamer = PlanStreamer(self._set_control, self.substep_s, ARM_BRAKING_DECELERATION, name="panda-py-plan")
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
            kwargs["stiffness"] = checked_vector(self.stiffness, 7, "stiffness")
        if self.damping is not None:
            kwargs["damping"] = checked_vector(self.damping, 7, "damping")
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
        return franka_joint_state(self._panda.get_state(), self._clock)

    def _set_control(self, q: np.ndarray, dq: np.ndarray) -> None:
        ctrl = self._ctrl
        if ctrl is None:
            raise DeviceError("the Panda stopped streaming")
        ctrl.set_control(q, dq)

    def send_target(self, q: np.ndarray) -> None:
        self._require_connected()
        q = checked_vector(q, 7, "arm target")
        self.send_plan(q[None], np.zeros((1, 7)))

    def send_plan(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        self._require_connected()
        positions, velocities = checked_plan(positions, velocities, 7)
        self._require_no_fault()
        if self._ctrl is None:
            raise DeviceError("the Panda is not streaming: call recover() first")
        self._streamer.submit(positions, velocities)

    def move_to(self, q: np.ndarray, max_speed: float) -> None:
        self._require_connected()
        q = checked_vector(q, 7, "arm target")
        speed = checked_speed(max_speed)
        self._require_no_fault()
        error = self._robot_error()
        if error:  # move_to_joint_position would run the automatic error recovery first
            self._fault = error
            raise DeviceError(f"the Panda reports {error}: call recover() first")
        # panda-py scales every joint's limit by speed_factor, so the fastest limit bounds them all.
        speed_factor = min(1.0, speed / float(PANDA_MAX_JOINT_SPEED.max()))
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
