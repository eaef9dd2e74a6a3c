"""Safety between the policy and the motors, and the watchdog of the deployment loop.

Target checks (every tick, on the joint targets the IK produced): finite numbers, joint limits with a
margin, a per-tick step cap against the last target sent, and a workspace box on the wrist and the
fingertips of the target configuration (by forward kinematics). Limits and the step cap bound a
target; a target that fails a check is not sent: the last safe target is repeated (the robot holds)
and the event is logged; after ``max_rejected_ticks`` rejections in a row the trial stops.

Watchdog (every tick, on the inputs): a depth frame older than ``max_frame_age_s``, tactile data older
than ``max_tactile_age_s``, a tick that overran its period by ``max_overrun`` periods, a policy that did
not answer within ``policy_timeout_s``, measured joint velocities above their caps, or an operator stop
(Ctrl-C or the keyboard). Any of them holds the robot and ends the trial.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from unidex_bench.agents.target_shaping import (
    ALLEGRO_MAX_VELOCITY, PANDA_MAX_VELOCITY, SHAPING_FRACTION,
)

# One set of limits, one order (each a fraction of the data sheet's velocity, ``agents.target_shaping``):
# the shaper's targets (0.7) < the per-tick step cap on targets (0.875) < the arm's velocity watchdog on
# measured velocities (0.95) < the robot's own reflexes (1.0). Shaped targets never meet the step cap; the
# watchdog leaves room for the drives' tracking overshoot (the simulated arm's joint 1 up to 1.3x the
# shaped velocity, 0.91 of the limit), so a cap that binds is a fault.
STEP_CAP_FRACTION = 0.875
WATCHDOG_FRACTION = 0.95
CONTROL_PERIOD_S = 0.05  # the loop's 20 Hz tick, the period the step caps are per
# The hand's watchdog is not derived from its 7 rad/s: a finger struck by the object or another finger is
# moved by the contact faster than its drive moves it (PhysX's velocity of a finger in contact reads 10-60
# rad/s for a substep; the twin now reports differenced positions, as the Allegro's driver does); on the
# real hand a finger that runs away is bounded by its PWM clamp.
HAND_VELOCITY_CAP = 15.0  # rad/s
assert SHAPING_FRACTION < STEP_CAP_FRACTION < WATCHDOG_FRACTION < 1.0


def _step_caps(velocity, fraction: float = STEP_CAP_FRACTION, period: float = CONTROL_PERIOD_S) -> tuple:
    return tuple(fraction * v * period for v in velocity)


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
    arm_velocity_cap: tuple = tuple(WATCHDOG_FRACTION * v for v in PANDA_MAX_VELOCITY)
    hand_velocity_cap: float = HAND_VELOCITY_CAP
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
                               arm_velocity_cap=(big,) * 7, hand_velocity_cap=big), **overrides))


@dataclass
class TargetCheck:
    sent: np.ndarray  # (23,) what goes to the motors
    rejected: list[str] = field(default_factory=list)  # why the requested target was not sent at all
    limited: list[str] = field(default_factory=list)  # how it was bounded before it was sent


class SafetyFilter:
    """Checks the joint targets (arm 7 + hand 16) before they are sent.

    Bounded (sent after clamping): a target beyond a joint limit's margin (the IK clamps to the raw
    limits, so this is routine near a limit) and a step above the per-tick cap (the robot then moves
    toward the target at the capped rate). Rejected (the last safe target is repeated): a wrong shape,
    NaN or inf, a target far outside the limits, and a target whose wrist or fingertips leave the
    workspace box."""

    def __init__(self, config: SafetyConfig, lower: np.ndarray, upper: np.ndarray, fk, n_arm: int = 7):
        """``lower``/``upper``: (23,) joint limits; ``fk(q_arm, q_hand) -> (wrist (4, 4), tips (4, 3))``
        in the world frame."""
        self.config, self.fk, self.n_arm = config, fk, n_arm
        self.raw_lower, self.raw_upper = np.asarray(lower, float), np.asarray(upper, float)
        margin = np.array([config.arm_limit_margin] * n_arm + [config.hand_limit_margin] * (len(lower) - n_arm))
        self.lower, self.upper = self.raw_lower + margin, self.raw_upper - margin
        self.max_step = np.concatenate([np.broadcast_to(np.asarray(config.arm_max_step, float), (n_arm,)),
                                        np.full(len(lower) - n_arm, float(config.hand_max_step))])
        self.velocity_cap = np.concatenate([np.asarray(config.arm_velocity_cap, float),
                                            np.full(len(lower) - n_arm, config.hand_velocity_cap)])
        self.last_safe: np.ndarray | None = None
        self.rejected_in_a_row = 0

    def reset(self, q_now: np.ndarray) -> None:
        self.last_safe = np.asarray(q_now, dtype=np.float64).copy()
        self.rejected_in_a_row = 0

    def _reject(self, why: str) -> TargetCheck:
        self.rejected_in_a_row += 1
        return TargetCheck(sent=self.last_safe.copy(), rejected=[why])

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
        q = self.last_safe + capped
        wrist, tips = self.fk(q[: self.n_arm], q[self.n_arm:])
        pts = np.concatenate([wrist[None, :3, 3], tips])
        low, high = np.asarray(self.config.workspace_low), np.asarray(self.config.workspace_high)
        outside = ~np.all((pts >= low) & (pts <= high), axis=-1)
        if outside.any():
            names = np.array(["wrist", "thumb", "index", "middle", "ring"])[outside]
            return self._reject(f"workspace box left by {', '.join(names)}")
        self.rejected_in_a_row = 0
        self.last_safe = q.copy()
        return TargetCheck(sent=q, limited=limited)

    def too_many_rejections(self) -> bool:
        return self.rejected_in_a_row >= self.config.max_rejected_ticks

    def check_velocity(self, dq: np.ndarray) -> str | None:
        dq = np.abs(np.asarray(dq, dtype=np.float64))
        over = dq > self.velocity_cap
        if over.any():
            return f"joint velocity above its cap at joints {np.flatnonzero(over).tolist()} (max {dq.max():.2f} rad/s)"
        return None
