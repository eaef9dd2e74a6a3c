"""Safety between the policy and the motors, and the watchdog of the deployment loop.

Target checks (every tick, on the joint targets the IK produced): finite numbers, joint limits with a
margin, a per-tick step cap (velocity) and a cap on the change of the step between ticks (acceleration)
against the targets sent before, and a workspace box on the wrist and the fingertips of the target
configuration (by forward kinematics). Limits and the caps bound a target; a target that fails a check
is not sent: the robot brakes instead, its step shrinking by at most the acceleration cap per tick
until it stands (never a stop in one tick, which would ask the arm for a deceleration past its limits),
and the event is logged; after ``max_rejected_ticks`` rejections in a row the trial stops.

Watchdog (every tick, on the inputs): a depth frame older than ``max_frame_age_s``, tactile data older
than ``max_tactile_age_s``, a tick that overran its period by ``max_overrun`` periods, a policy that did
not answer within ``policy_timeout_s``, measured joint velocities above their caps, or an operator stop
(Ctrl-C or the keyboard). Any of them holds the robot and ends the trial. On hardware the arm's
velocities are also polled between ticks (``ArmVelocityWatchdog``, ``velocity_watchdog_hz``): checked
only every 50 ms, a joint accelerating at its limit could cross the robot's own velocity limit first.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from unidex_bench.agents.target_shaping import (
    ALLEGRO_MAX_ACCELERATION, ALLEGRO_MAX_VELOCITY, PANDA_MAX_ACCELERATION, PANDA_MAX_VELOCITY, SHAPING_FRACTION,
    braking_velocity,
)

# One set of limits, one order (each a fraction of the data sheet's limits, ``agents.target_shaping``):
# the shaper's targets (0.7 of velocity and acceleration) < the per-tick caps on targets (0.875: the step,
# and the step's change between ticks) < the arm's velocity watchdog on measured velocities (0.95) < the
# robot's own reflexes (1.0). Shaped targets never meet the caps (their tick-to-tick second difference is
# a weighted mean of their accelerations over two ticks, so at most 0.7 x the limit x tick^2); the
# watchdog leaves room for the drives' tracking overshoot (the simulated arm's joint 1 up to 1.3x the
# shaped velocity, 0.91 of the limit), so a cap that binds is a fault.
STEP_CAP_FRACTION = 0.875
WATCHDOG_FRACTION = 0.95
CONTROL_PERIOD_S = 0.05  # the loop's 20 Hz tick, the period the step caps are per
# How often the arm's velocities are polled between ticks on hardware. A joint at the watchdog's cap that
# keeps accelerating at its limit a crosses the robot's velocity limit v after (1 - 0.95) v / a: 6.5 ms on
# joints 6-7 (20 rad/s^2 at 2.61 rad/s), so the poll must run at >= 153 Hz to see it first.
VELOCITY_WATCHDOG_HZ = 200.0
# The hand's watchdog is not derived from its 7 rad/s: a finger struck by the object or another finger is
# moved by the contact faster than its drive moves it (PhysX's velocity of a finger in contact reads 10-60
# rad/s for a substep; the twin now reports differenced positions, as the Allegro's driver does); on the
# real hand a finger that runs away is bounded by its PWM clamp.
HAND_VELOCITY_CAP = 15.0  # rad/s
assert SHAPING_FRACTION < STEP_CAP_FRACTION < WATCHDOG_FRACTION < 1.0


def _step_caps(velocity, fraction: float = STEP_CAP_FRACTION, period: float = CONTROL_PERIOD_S) -> tuple:
    return tuple(fraction * v * period for v in velocity)


def joints_over_cap(dq, cap) -> list[int]:
    """The joints whose measured speed is above its cap (a NaN speed is)."""
    return np.flatnonzero(~(np.abs(np.asarray(dq, dtype=np.float64)) <= cap)).tolist()


def _step_change_caps(acceleration, fraction: float = STEP_CAP_FRACTION, period: float = CONTROL_PERIOD_S) -> tuple:
    return tuple(fraction * a * period * period for a in acceleration)


def slowest_safe_watchdog_hz(cap_fraction: float = WATCHDOG_FRACTION) -> float:
    """The lowest polling rate at which the arm's velocity watchdog sees a joint that accelerates at its
    limit past the watchdog's cap before it crosses the robot's velocity limit."""
    return max(a / ((1.0 - cap_fraction) * v) for v, a in zip(PANDA_MAX_VELOCITY, PANDA_MAX_ACCELERATION))


assert VELOCITY_WATCHDOG_HZ >= slowest_safe_watchdog_hz()


class SafetyStop(RuntimeError):
    """The watchdog or the operator stopped the trial; ``reason`` is one of the loop's stop reasons."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason, self.detail = reason, detail


@dataclass
class SafetyConfig:
    arm_limit_margin: float = 0.02  # rad inside the Panda's limits (its reflexes fire at the limits)
    hand_limit_margin: float = 0.0  # the Allegro's limits are mechanical stops the hand rests on
    # rad per tick between consecutive targets, per joint: 0.875 x the data sheet's velocity x 50 ms
    # (0.095 rad on joints 1-4, 0.114 on 5-7, 0.306 on the hand's), above what shaped targets move (0.7 x)
    arm_max_step: tuple = _step_caps(PANDA_MAX_VELOCITY)
    hand_max_step: float = _step_caps((ALLEGRO_MAX_VELOCITY,))[0]
    # rad per tick^2: how much the step may change from one tick to the next, 0.875 x the data sheet's
    # acceleration x (50 ms)^2 (0.0164 rad on joint 2, 0.0328 on joint 1; 0.153 on the hand's)
    arm_max_step_change: tuple = _step_change_caps(PANDA_MAX_ACCELERATION)
    hand_max_step_change: float = _step_change_caps((ALLEGRO_MAX_ACCELERATION,))[0]
    arm_velocity_cap: tuple = tuple(WATCHDOG_FRACTION * v for v in PANDA_MAX_VELOCITY)
    hand_velocity_cap: float = HAND_VELOCITY_CAP
    velocity_watchdog_hz: float = VELOCITY_WATCHDOG_HZ  # on the wall clock only (hardware)
    # The box the wrist and the fingertips of a target must stay in (task world frame, m): over the table,
    # fingertips at most 2 cm below its top (a squeeze aims into the object, never deep into the table).
    workspace_low: tuple = (-0.55, -0.50, -0.02)
    workspace_high: tuple = (0.35, 0.50, 0.90)
    max_rejected_ticks: int = 10
    # watchdog
    max_frame_age_s: float = 0.10
    max_joint_age_s: float = 0.10  # a joint driver that stopped updating (e.g. the hand's ROS node died)
    max_tactile_age_s: float = 0.10
    max_overrun: float = 0.5  # a tick may run up to 1.5 periods
    policy_timeout_s: float = 0.5

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    @classmethod
    def simulation_bounds(cls, **overrides) -> "SafetyConfig":
        """The checks that never bind on a policy the simulator accepts: no limit margins, no step or
        velocity caps (the simulator's drives bound the motion); NaN, joint-range and workspace checks and
        the watchdog stay. For comparing the hardware path with the simulator, never for a real robot."""
        big = 1e9
        return cls(**dict(dict(arm_limit_margin=0.0, hand_limit_margin=0.0, arm_max_step=(big,) * 7, hand_max_step=big,
                               arm_max_step_change=(big,) * 7, hand_max_step_change=big,
                               arm_velocity_cap=(big,) * 7, hand_velocity_cap=big), **overrides))


@dataclass
class TargetCheck:
    sent: np.ndarray  # (23,) what goes to the motors
    rejected: list[str] = field(default_factory=list)  # why the requested target was not sent at all
    limited: list[str] = field(default_factory=list)  # how it was bounded before it was sent


class SafetyFilter:
    """Checks the joint targets (arm 7 + hand 16) before they are sent.

    Bounded (sent after clamping): a target beyond a joint limit's margin (the IK clamps to the raw
    limits, so this is routine near a limit), a step above the per-tick cap and a step that differs from
    the previous tick's by more than the acceleration cap, and a step toward a joint limit too large to
    brake before it (the robot then moves toward the target at the capped rate). Rejected (the robot brakes: ``brake``): a wrong shape, NaN or inf, a target far outside
    the limits, and a target whose wrist or fingertips leave the workspace box."""

    def __init__(self, config: SafetyConfig, lower: np.ndarray, upper: np.ndarray, fk, n_arm: int = 7):
        """``lower``/``upper``: (23,) joint limits; ``fk(q_arm, q_hand) -> (wrist (4, 4), tips (4, 3))``
        in the world frame."""
        self.config, self.fk, self.n_arm = config, fk, n_arm
        self.raw_lower, self.raw_upper = np.asarray(lower, float), np.asarray(upper, float)
        margin = np.array([config.arm_limit_margin] * n_arm + [config.hand_limit_margin] * (len(lower) - n_arm))
        self.lower, self.upper = self.raw_lower + margin, self.raw_upper - margin
        self.max_step = np.concatenate([np.broadcast_to(np.asarray(config.arm_max_step, float), (n_arm,)),
                                        np.full(len(lower) - n_arm, float(config.hand_max_step))])
        self.max_step_change = np.concatenate([
            np.broadcast_to(np.asarray(config.arm_max_step_change, float), (n_arm,)),
            np.full(len(lower) - n_arm, float(config.hand_max_step_change))])
        self.velocity_cap = np.concatenate([np.asarray(config.arm_velocity_cap, float),
                                            np.full(len(lower) - n_arm, config.hand_velocity_cap)])
        self.last_safe: np.ndarray | None = None
        self.last_step: np.ndarray | None = None  # the last tick's step between sent targets
        self.rejected_in_a_row = 0

    def reset(self, q_now: np.ndarray) -> None:
        """A trial starts with the robot at rest at ``q_now``."""
        self.last_safe = np.asarray(q_now, dtype=np.float64).copy()
        self.last_step = np.zeros_like(self.last_safe)
        self.rejected_in_a_row = 0

    def _accept(self, q: np.ndarray) -> None:
        self.last_step = q - self.last_safe
        self.last_safe = q.copy()

    def brake(self) -> np.ndarray:
        """The next target of a robot that must stop: the last step shrunk by the acceleration cap (within
        the joint limits), so that the arm decelerates within its limits instead of being told to stand
        still in one tick; once it stands this is the last safe target again."""
        step = np.sign(self.last_step) * np.maximum(np.abs(self.last_step) - self.max_step_change, 0.0)
        q = np.clip(self.last_safe + step, self.lower, self.upper)
        self._accept(q)
        return q

    def moved_to(self, q: np.ndarray) -> None:
        """The tick's target ended at ``q`` instead of the one the check sent (the loop's shaped path toward a
        bounded or braking target, within the caps, may fall short of it): the next check starts there."""
        previous = self.last_safe - self.last_step
        self.last_safe = np.asarray(q, dtype=np.float64).copy()
        self.last_step = self.last_safe - previous

    def _reject(self, why: str) -> TargetCheck:
        self.rejected_in_a_row += 1
        return TargetCheck(sent=self.brake(), rejected=[why])

    def check(self, q_target) -> TargetCheck:
        q = np.asarray(q_target, dtype=np.float64).reshape(-1)
        if q.shape != self.lower.shape:
            return self._reject(f"target has {q.shape[0]} joints, expected {self.lower.shape[0]}")
        if not np.isfinite(q).all():
            return self._reject(f"non-finite target at joints {np.flatnonzero(~np.isfinite(q)).tolist()}")
        far = (q < self.raw_lower - 0.1) | (q > self.raw_upper + 0.1)
        if far.any():
            return self._reject(f"target beyond joint limits at joints {np.flatnonzero(far).tolist()}")
        limited = []
        inside = np.clip(q, self.lower, self.upper)
        if (np.abs(inside - q) > 1e-9).any():
            limited.append(f"limit margin at joints {np.flatnonzero(np.abs(inside - q) > 1e-9).tolist()}")
        step = inside - self.last_safe
        capped = np.clip(step, -self.max_step, self.max_step)
        if (np.abs(capped - step) > 1e-12).any():
            limited.append(f"step cap at joints {np.flatnonzero(np.abs(capped - step) > 1e-12).tolist()} "
                           f"(requested {np.abs(step).max():.3f} rad)")
        # The last step is within the step cap, so this band always meets the one above.
        smooth = np.clip(capped, self.last_step - self.max_step_change, self.last_step + self.max_step_change)
        if (np.abs(smooth - capped) > 1e-12).any():
            change = np.abs(capped - self.last_step).max()
            limited.append(f"acceleration cap at joints {np.flatnonzero(np.abs(smooth - capped) > 1e-12).tolist()} "
                           f"(the step would change by {change:.3f} rad in one tick)")
        # Room to brake before a joint limit: the largest step from which the brake still stops at the limit
        # (``braking_velocity`` in tick units). Shaped streams brake earlier (0.7 of the acceleration), so
        # this binds only on streams that would otherwise be stopped at the limit in one tick.
        room_up = braking_velocity(np.maximum(self.upper - self.last_safe, 0.0), self.max_step_change, 1.0)
        room_down = braking_velocity(np.maximum(self.last_safe - self.lower, 0.0), self.max_step_change, 1.0)
        roomy = np.clip(smooth, -room_down, room_up)
        if (np.abs(roomy - smooth) > 1e-12).any():
            limited.append(f"braking room at the limits of joints {np.flatnonzero(np.abs(roomy - smooth) > 1e-12).tolist()}")
        q = np.clip(self.last_safe + roomy, self.lower, self.upper)
        # The box holds the target and the place a brake from it would stop at: a rejection brakes rather
        # than stops, so an accepted target must leave room to brake inside the box (by induction the
        # robot then always stops inside it).
        stop = np.clip(q + self.braking_distance(q - self.last_safe), self.lower, self.upper)
        for where, config in (("", q), (" braking", stop)):
            outside = self._outside_workspace(config)
            if outside:
                return self._reject(f"workspace box left by {outside}{where}")
        self.rejected_in_a_row = 0
        self._accept(q)
        return TargetCheck(sent=q, limited=limited)

    def braking_distance(self, step: np.ndarray) -> np.ndarray:
        """How far each joint still moves when its step ``step`` shrinks by the acceleration cap per tick
        (``brake``) until it stands: sum over i of (|step| - i c) for i = 1 .. floor(|step| / c)."""
        c = self.max_step_change
        n = np.floor(np.abs(step) / c)
        return np.sign(step) * (n * np.abs(step) - c * n * (n + 1) / 2)

    def _outside_workspace(self, q: np.ndarray) -> str:
        wrist, tips = self.fk(q[: self.n_arm], q[self.n_arm:])
        pts = np.concatenate([wrist[None, :3, 3], tips])
        low, high = np.asarray(self.config.workspace_low), np.asarray(self.config.workspace_high)
        outside = ~np.all((pts >= low) & (pts <= high), axis=-1)
        return ", ".join(np.array(["wrist", "thumb", "index", "middle", "ring"])[outside])

    def too_many_rejections(self) -> bool:
        return self.rejected_in_a_row >= self.config.max_rejected_ticks

    def check_velocity(self, dq: np.ndarray) -> str | None:
        over = joints_over_cap(dq, self.velocity_cap)
        if over:
            return f"joint velocity above its cap at joints {over} (max {np.abs(dq).max():.2f} rad/s)"
        return None


class ArmVelocityWatchdog:
    """Polls the arm's measured joint velocities at ``hz`` on the wall clock, between the loop's ticks.

    On the first velocity above its cap it calls ``on_trip(reason)`` once, from its own thread (the loop
    then holds the arm at once and ends the trial at its next check); ``tripped`` keeps the reason. A
    driver error while polling is the loop's to see on its next tick, not a trip. The digital twin's
    virtual clock has no time between ticks, so there the loop's per-tick check is the only one.

    Python threads share the interpreter, so a poll can come late. ``late_polls`` counts the gaps longer
    than ``safe_gap_s`` (the inverse of ``slowest_safe_watchdog_hz``: 6.5 ms on the Panda), the polls after
    which the guarantee above did not hold; a late poll is reported, not a stop, as the robot's own
    velocity reflex stays the last layer."""

    def __init__(self, arm, velocity_cap, hz: float, on_trip, safe_gap_s: float | None = None):
        if hz <= 0:
            raise ValueError(f"the velocity watchdog's rate must be positive, got {hz} Hz")
        self.arm, self.cap, self.period, self.on_trip = arm, np.asarray(velocity_cap, float), 1.0 / float(hz), on_trip
        self.safe_gap_s = 1.0 / slowest_safe_watchdog_hz() if safe_gap_s is None else float(safe_gap_s)
        self.tripped: str | None = None
        self.polls = 0
        self.late_polls = 0
        self.max_gap_s = 0.0  # the longest time between two polls
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.tripped, self.polls, self.late_polls, self.max_gap_s = None, 0, 0, 0.0
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="arm-velocity-watchdog", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None

    def _run(self) -> None:
        next_poll, last = time.monotonic(), None
        while not self._stop.is_set():
            try:
                dq = np.abs(np.asarray(self.arm.get_state().velocity, dtype=np.float64))
            except Exception:  # noqa: BLE001 - the loop reads the same driver next tick and stops on it
                dq = None
            self.polls += 1
            now = time.monotonic()
            if last is not None:
                self.max_gap_s = max(self.max_gap_s, now - last)
                self.late_polls += (now - last) > self.safe_gap_s
            last = now
            over = joints_over_cap(dq, self.cap) if dq is not None and dq.shape == self.cap.shape else []
            if over:
                self.tripped = (f"arm joint velocity above its cap at joints {over} (max {dq.max():.2f} rad/s), "
                                f"seen between ticks")
                self.on_trip(self.tripped)
                return
            next_poll += self.period
            self._stop.wait(max(0.0, next_poll - time.monotonic()))
