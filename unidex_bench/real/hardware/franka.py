"""What both Franka drivers share: checked plans, libfranka states stamped by the robot's clock, and the
brake a streamed motion ends with."""

from __future__ import annotations

import threading
import time

import numpy as np

from unidex_bench.agents.target_shaping import PANDA_LIMITS, PANDA_MAX_VELOCITY
from unidex_bench.real.drivers import DeviceError, JointState
from unidex_bench.real.hardware.common import DeviceClock
from unidex_bench.real.safety import STEP_CAP_FRACTION

# The Panda's joint speed limits (rad/s, datasheet; panda-py plans its moves with these).
PANDA_MAX_JOINT_SPEED = np.array(PANDA_MAX_VELOCITY)
# How fast a driver brakes a streamed motion it must stop (a late tick, a hold): the loop's acceleration cap.
ARM_BRAKING_DECELERATION = STEP_CAP_FRACTION * np.array(PANDA_LIMITS.acceleration)


def checked_plan(positions, velocities, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A tick's shaped substeps as two finite (substeps, n) float64 arrays, or a DeviceError."""
    p, v = np.asarray(positions, dtype=np.float64), np.asarray(velocities, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != n or v.shape != p.shape or len(p) == 0:
        raise DeviceError(f"a plan is (substeps, {n}) positions and velocities, got {p.shape} and {v.shape}")
    if not (np.isfinite(p).all() and np.isfinite(v).all()):
        raise DeviceError("a plan has non-finite positions or velocities")
    return p, v


def franka_joint_state(state, clock: DeviceClock) -> JointState:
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
