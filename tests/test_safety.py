"""The deployment loop's safety layer on its own: one order of limits (shaper < per-tick caps < velocity
watchdog < the robot's own), shaped streams that never meet the caps, rejections that brake within the
acceleration cap and inside the workspace box, and the arm's velocity watchdog between ticks."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from unidex_bench.agents.target_shaping import PANDA_LIMITS, ROBOT_LIMITS, TargetShaper, shaping_limits
from unidex_bench.real.drivers import JointState
from unidex_bench.real.safety import (
    ArmVelocityWatchdog, SafetyConfig, SafetyFilter, VELOCITY_WATCHDOG_HZ, slowest_safe_watchdog_hz,
)

PERIOD, SUBSTEPS = 0.05, 5
LOWER = np.r_[[-2.9, -1.76, -2.9, -3.07, -2.9, -0.02, -2.9], np.full(16, -0.5)]
UPPER = np.r_[[2.9, 1.76, 2.9, -0.07, 2.9, 3.75, 2.9], np.full(16, 1.7)]


def _fk_wrist_height(q_arm, q_hand):
    """A stand-in kinematics: the wrist (and the fingertips with it) at height 0.3 + 0.2 q_1, over the origin."""
    wrist = np.eye(4)
    wrist[2, 3] = 0.3 + 0.2 * q_arm[0]
    return wrist, np.repeat(wrist[None, :3, 3], 4, 0)


def _filter(config=None):
    f = SafetyFilter(config or SafetyConfig(), LOWER, UPPER, _fk_wrist_height)
    f.reset(np.clip(np.zeros(23), f.lower, f.upper))
    return f


def test_the_limits_are_ordered_shaper_caps_watchdog_robot():
    cfg = SafetyConfig()
    shaped = shaping_limits()
    step_cap = np.r_[cfg.arm_max_step, [cfg.hand_max_step] * 16]
    change_cap = np.r_[cfg.arm_max_step_change, [cfg.hand_max_step_change] * 16]
    # per tick: the most a shaped target moves, and the most its step can change (its acceleration)
    assert (np.asarray(shaped.velocity) * PERIOD < step_cap).all()
    assert (np.asarray(shaped.acceleration) * PERIOD ** 2 < change_cap).all()
    assert (change_cap < np.asarray(ROBOT_LIMITS.acceleration) * PERIOD ** 2).all()
    arm_watchdog = np.asarray(cfg.arm_velocity_cap)
    assert (step_cap[:7] / PERIOD < arm_watchdog).all() and (arm_watchdog < PANDA_LIMITS.velocity).all()
    # between two polls a joint accelerating at its limit from the watchdog's cap stays under the robot's own
    # velocity limit, so the watchdog sees it first
    assert (arm_watchdog + np.asarray(PANDA_LIMITS.acceleration) / cfg.velocity_watchdog_hz
            < np.asarray(PANDA_LIMITS.velocity)).all()
    assert VELOCITY_WATCHDOG_HZ >= slowest_safe_watchdog_hz() > 20.0  # the loop's own 20 Hz check is too slow


def test_shaped_streams_never_meet_the_caps():
    """Random targets shaped as the loop shapes them (five 100 Hz substeps a tick) pass the filter untouched."""
    rng = np.random.default_rng(0)
    f = _filter()
    shaper = TargetShaper(shaping_limits(), PERIOD / SUBSTEPS)
    shaper.reset(f.last_safe[None])
    for tick in range(400):
        if tick % 7 == 0:
            target = rng.uniform(f.lower, f.upper)
            target[0] = rng.uniform(-1.0, 1.0)  # the stand-in wrist stays inside the box
        positions, _ = shaper.plan(target[None], SUBSTEPS)
        check = f.check(positions[-1, 0])
        assert not check.rejected and not check.limited, (tick, check.rejected, check.limited)


def test_a_rejected_target_brakes_within_the_acceleration_cap():
    f = _filter()
    caps = f.max_step_change
    q = f.last_safe.copy()
    for _ in range(20):  # speed up along every joint, as fast as the caps let it
        q = q + f.max_step * 0.999
        check = f.check(np.clip(q, f.lower, f.upper))
        q = check.sent.copy()
    moving = np.abs(f.last_step) > 1e-9
    assert moving[:7].any()
    expected_stop = np.clip(f.last_safe + f.braking_distance(f.last_step), f.lower, f.upper)
    previous_step, sent = f.last_step.copy(), []
    for _ in range(40):
        check = f.check(np.full(23, np.nan))
        assert check.rejected
        step = f.last_step
        assert (np.abs(step - previous_step) <= caps + 1e-12).all()  # never a stop in one tick
        assert (np.abs(step) <= np.abs(previous_step) + 1e-12).all()
        previous_step = step.copy()
        sent.append(check.sent)
    np.testing.assert_allclose(previous_step, 0.0, atol=1e-12)  # it stands
    np.testing.assert_allclose(sent[-1], expected_stop, atol=1e-9)


def test_the_workspace_box_leaves_room_to_brake_inside_it():
    cfg = SafetyConfig()
    f = _filter()
    top = cfg.workspace_high[2]
    for _ in range(60):  # the stand-in wrist rises as fast as the caps let it, toward past the box's top
        f.check(np.r_[f.last_safe[0] + f.max_step[0], f.last_safe[1:]])
    heights = []
    for _ in range(40):
        check = f.check(np.full(23, np.nan))
        heights.append(_fk_wrist_height(check.sent[:7], None)[0][2, 3])
    assert max(heights) <= top + 1e-9  # it stopped inside the box, having been refused before the edge


class _Arm:
    def __init__(self):
        self.velocity, self.held = np.zeros(7), threading.Event()

    def get_state(self):
        return JointState(position=np.zeros(7), velocity=self.velocity.copy(), timestamp=time.monotonic())


def test_the_arm_velocity_watchdog_trips_between_ticks():
    arm, trips = _Arm(), []
    cfg = SafetyConfig()
    watchdog = ArmVelocityWatchdog(arm, cfg.arm_velocity_cap, cfg.velocity_watchdog_hz,
                                   lambda reason: (trips.append(reason), arm.held.set()))
    watchdog.start()
    try:
        time.sleep(0.05)
        assert watchdog.polls >= 2 and watchdog.tripped is None
        arm.velocity[3] = 2.1  # above joint 4's cap of 0.95 x 2.175 rad/s, below its limit
        assert arm.held.wait(5.0)
        assert "joints [3]" in watchdog.tripped and len(trips) == 1
    finally:
        watchdog.stop()
    with pytest.raises(ValueError, match="positive"):
        ArmVelocityWatchdog(arm, cfg.arm_velocity_cap, 0.0, print)


class _StallingArm(_Arm):
    """An arm whose state read stalls once (another thread holding the interpreter, a slow driver call)."""

    def __init__(self, stall_s):
        super().__init__()
        self.stall_s, self.reads = stall_s, 0

    def get_state(self):
        self.reads += 1
        if self.reads == 3:
            time.sleep(self.stall_s)
        return super().get_state()


def test_the_arm_velocity_watchdog_counts_polls_later_than_its_guarantee():
    cfg = SafetyConfig()
    watchdog = ArmVelocityWatchdog(_StallingArm(0.03), cfg.arm_velocity_cap, cfg.velocity_watchdog_hz, print)
    assert watchdog.safe_gap_s == pytest.approx(1.0 / slowest_safe_watchdog_hz())  # 6.5 ms on the Panda
    watchdog.start()
    try:
        time.sleep(0.08)
    finally:
        watchdog.stop()
    assert watchdog.late_polls >= 1 and watchdog.max_gap_s >= 0.03 and watchdog.tripped is None
