"""Joint-target shaping: the robot's velocity, acceleration and jerk limits applied to every joint target
before it reaches a drive, in the simulator's controllers and in the real robot's deployment loop alike.

One shaper, two users. The simulated controllers (``ShapedPDJointPosController``, in every control mode
of the agent) and ``unidex_bench.real.loop`` both call ``shape_step`` with the same limits and the same
period, so the arm and hand drivers of the real robot receive the targets the simulated drives received.

Where it runs: per physics substep (100 Hz, five per 20 Hz control step). A PD drive given a new target
once per control step sees a step input and answers it with its own, unbounded transient (a Panda joint
at 8.8 rad/s under task version 3); a target that moves smoothly at the physics rate, with its velocity
fed forward to the drive, is tracked closely, so the joints' measured velocities stay at the shaped ones.

The law is ``franka::limitRate``'s (libfranka ``rate_limiting.cpp``: clamp the commanded jerk, then the
acceleration, then keep the acceleration inside the band from which the velocity limit can still be
held), with one addition: libfranka's limiter only bounds the rate of a stream that is already smooth,
while the targets here jump every control step (IK solutions at 20 Hz), so the velocity asked of each
substep is the largest from which the joint can still stop at its target under the acceleration limit
(the discrete braking curve below). A stop therefore lands on the target without overshoot, as a
time-optimal profile with zero target velocity does (``ruckig`` is the tests' oracle for it). Within a
control step the substeps shape toward waypoints on the line from the previous step's target to this
one's (a first-order hold, as a robot's 1 kHz loop upsamples a slower command stream): shaping each
step's target alone would brake to a stop at every control step and start again, a 20 Hz sawtooth in
every joint's speed. Joints are
shaped independently, as limitRate does, not time-synchronized: each joint tracks its own target.

Written here rather than taken from ``ruckig``: ruckig plans one robot at a time on the CPU, and a
batched (GPU) scene needs every sub-scene shaped in one vectorized call, in torch; the law is a few
array operations, in numpy or torch alike (``shape_step`` takes either).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# Franka Emika Panda joint limits, from Franka's data sheet ("Robot and interface specifications",
# FCI documentation, limits for Panda; the same values libfranka's examples use): joints 1-7.
PANDA_MAX_VELOCITY = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)  # rad/s
PANDA_MAX_ACCELERATION = (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)  # rad/s^2
PANDA_MAX_JERK = (7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0)  # rad/s^3

# Allegro Hand V4: Wonik publishes no data-sheet limits. Its ROS driver's description
# (allegro_hand_ros_v4, allegro_hand_description_right.xacro, and the same in Wonik's ROS 2 package)
# declares 7 rad/s on every joint; the driver's PD node enforces none (it clamps torque only), and its
# velocity-saturation controller notes about 6 rad/s reached in practice. 7 rad/s is used: the only value
# the vendor states, close to what the hand does. (ManiSkill's allegro_hand_right_glb.urdf, which the
# suite loads for its geometry, says 3.14 rad/s: ManiSkill's own choice, found in no vendor file.)
# No acceleration or jerk is published either: 70 rad/s^2 brings a finger to full speed in 0.1 s, and the
# jerk limit is the one that leaves that ramp to the acceleration limit at the 100 Hz substep.
ALLEGRO_MAX_VELOCITY = 7.0  # rad/s, each of the 16 joints
ALLEGRO_MAX_ACCELERATION = 70.0  # rad/s^2
ALLEGRO_MAX_JERK = 14000.0  # rad/s^3

# The shaper runs below the robot's limits, and the deployment loop's safety caps sit between the two
# (``unidex_bench.real.safety``): shaped targets < step cap < velocity watchdog < the robot's own reflexes,
# so on the robot the safety layer binds only on faults. The margin also covers the drives' tracking: the
# simulated arm's joint 1, which carries the whole arm, lags its shaped acceleration and then overshoots
# the shaped speed by up to 30% (a large move with the other joints moving too; 11% alone), and under
# random actions the fastest joint in free motion reaches 0.81 of its limit (tested: within 5%). At 0.8 the
# digital twin's watchdog (0.95) stopped 12 of 30 runs of the shipped generalist on that overshoot.
SHAPING_FRACTION = 0.7


@dataclass(frozen=True)
class JointLimits:
    """Per-joint velocity (rad/s), acceleration (rad/s^2) and jerk (rad/s^3) limits, in joint order."""

    velocity: tuple
    acceleration: tuple
    jerk: tuple

    def __post_init__(self):
        n = len(self.velocity)
        if len(self.acceleration) != n or len(self.jerk) != n:
            raise ValueError(f"JointLimits needs one velocity, acceleration and jerk per joint; got "
                             f"{n}, {len(self.acceleration)} and {len(self.jerk)}")
        for name in ("velocity", "acceleration", "jerk"):
            if min(getattr(self, name)) <= 0:
                raise ValueError(f"JointLimits.{name} must be positive for every joint, got {getattr(self, name)}")

    def __len__(self) -> int:
        return len(self.velocity)

    def scaled(self, fraction: float) -> "JointLimits":
        """These limits times ``fraction`` (velocity, acceleration and jerk alike)."""
        return JointLimits(*(tuple(fraction * x for x in getattr(self, k)) for k in ("velocity", "acceleration", "jerk")))

    def __add__(self, other: "JointLimits") -> "JointLimits":
        """The limits of ``self``'s joints followed by ``other``'s."""
        return JointLimits(self.velocity + other.velocity, self.acceleration + other.acceleration, self.jerk + other.jerk)

    def to_dict(self) -> dict:
        return dict(velocity=list(self.velocity), acceleration=list(self.acceleration), jerk=list(self.jerk))


PANDA_LIMITS = JointLimits(PANDA_MAX_VELOCITY, PANDA_MAX_ACCELERATION, PANDA_MAX_JERK)
ALLEGRO_LIMITS = JointLimits((ALLEGRO_MAX_VELOCITY,) * 16, (ALLEGRO_MAX_ACCELERATION,) * 16, (ALLEGRO_MAX_JERK,) * 16)
ROBOT_LIMITS = PANDA_LIMITS + ALLEGRO_LIMITS  # arm joints 1-7, then the hand's joint_0.0 .. joint_15.0


def shaping_limits(fraction: float = SHAPING_FRACTION) -> JointLimits:
    """The limits the shaper applies to the 23 joints (arm, then hand in name order)."""
    return ROBOT_LIMITS.scaled(fraction)


def shape_step(position, velocity, acceleration, target, max_velocity, max_acceleration, max_jerk, dt: float):
    """One shaped substep, elementwise over any batch shape, in numpy or torch (all arrays the same kind).

    From the shaped state (position, velocity, acceleration) toward ``target``, returns the next
    (position, velocity, acceleration): the velocity that brakes onto the target (``braking_velocity``)
    capped at the velocity limit, reached within the jerk and acceleration limits and within the band
    from which the velocity limit still holds (limitRate's ``safe_max_acceleration``); the position
    integrates the new velocity (semi-implicit Euler, as PhysX integrates its joints). While the jerk
    clamp does not bind (jerk x dt >= 2 x acceleration, true of the Panda and the hand at 100 Hz), a stop
    lands on its target exactly and |velocity| <= max_velocity, |acceleration| <= max_acceleration."""
    xp = torch if isinstance(position, torch.Tensor) else np
    error = target - position
    wanted = xp.sign(error) * xp.minimum(braking_velocity(xp.abs(error), max_acceleration, dt), max_velocity)
    accel = (wanted - velocity) / dt
    accel = xp.minimum(xp.maximum(accel, acceleration - max_jerk * dt), acceleration + max_jerk * dt)
    # limitRate's band: where the velocity limit is close, the acceleration that can still be jerked
    # back to zero before crossing it; and the acceleration limit itself
    band = max_jerk / max_acceleration
    # Clamped to the acceleration limit both ways: a state above the velocity limit (one the deployment
    # loop's safety filter handed over, ``follow``) comes down at the limit, not at band x the excess. A
    # state within the limits (every one the shaper makes itself) is not affected.
    upper = xp.maximum(xp.minimum(band * (max_velocity - velocity), max_acceleration), -max_acceleration)
    lower = xp.minimum(xp.maximum(band * (-max_velocity - velocity), -max_acceleration), max_acceleration)
    accel = xp.minimum(xp.maximum(accel, lower), upper)
    new_velocity = velocity + accel * dt
    return position + new_velocity * dt, new_velocity, accel


def braking_velocity(distance, max_acceleration, dt: float):
    """The largest speed for the next substep from which a joint still stops exactly ``distance`` ahead,
    its speed falling by at most max_acceleration x dt per substep after it.

    With k the number of substeps after the next one that still move before the stop, the speeds
    v, v - a dt, ..., v - k a dt cover (k + 1) v dt - a dt^2 k (k + 1) / 2; the largest k whose minimum
    cover, a dt^2 k (k + 1) / 2, fits in the distance gives v = (d / dt + a dt k (k + 1) / 2) / (k + 1).
    k = 0 is the landing substep, v = d / dt. (The continuous sqrt(2 a d) overshoots in discrete time.)"""
    xp = torch if isinstance(distance, torch.Tensor) else np
    a_dt2 = max_acceleration * dt * dt
    k = xp.floor(0.5 * (xp.sqrt(1.0 + 8.0 * distance / a_dt2) - 1.0))
    return (distance / dt + 0.5 * max_acceleration * dt * k * (k + 1.0)) / (k + 1.0)


class TargetShaper:
    """The shaped state of a batch of robots (``num_envs`` x joints), stepped once per substep.

    numpy (float64) by default; ``device`` given: torch tensors on that device (a batched GPU scene).
    ``reset`` starts sub-scenes at rest at their measured positions; ``step`` shapes one substep toward
    a target; ``plan`` the ``substeps`` substeps of one control step toward one target."""

    def __init__(self, limits: JointLimits, dt: float, num_envs: int = 1, device=None):
        if dt <= 0:
            raise ValueError(f"the shaping period must be positive, got dt={dt}")
        self.limits, self.dt, self.num_envs = limits, float(dt), int(num_envs)
        self.device = None if device is None else torch.device(device)
        as_array = (lambda x: np.asarray(x, dtype=np.float64)) if self.device is None else (
            lambda x: torch.as_tensor(x, dtype=torch.float32, device=self.device))
        self._array = as_array
        self.max_velocity, self.max_acceleration, self.max_jerk = (
            as_array(limits.velocity), as_array(limits.acceleration), as_array(limits.jerk))
        zeros = as_array(np.zeros((self.num_envs, len(limits))))
        self.position, self.velocity, self.acceleration = zeros, zeros * 0, zeros * 0
        self.held = zeros * 0  # the previous control step's target, where this step's waypoints start

    def reset(self, position, env_idx=None) -> None:
        """Sub-scenes ``env_idx`` (None: all) at rest at ``position`` ((num_envs or len(env_idx)), joints)."""
        position = self._array(position).reshape(-1, len(self.limits))
        if env_idx is None:
            self.position = position.repeat(self.num_envs, 0) if position.shape[0] == 1 and self.num_envs > 1 \
                else position.copy() if self.device is None else position.clone()
            self.velocity = self.position * 0
            self.acceleration = self.position * 0
            self.held = self.position * 1
            return
        for array in (self.velocity, self.acceleration):
            array[env_idx] = 0.0
        self.position[env_idx] = position
        self.held[env_idx] = position

    def step(self, target):
        """The next shaped (position, velocity) toward ``target`` (num_envs, joints)."""
        self.position, self.velocity, self.acceleration = shape_step(
            self.position, self.velocity, self.acceleration, self._array(target),
            self.max_velocity, self.max_acceleration, self.max_jerk, self.dt)
        return self.position, self.velocity

    def substep(self, target, substep: int, substeps: int):
        """Substep ``substep`` (0 .. substeps - 1) of a control step toward ``target``: shaped toward the
        waypoint ``substep + 1`` of ``substeps`` along the line from the previous step's target (a
        first-order hold, as a robot's 1 kHz loop upsamples a slower stream), so that a stream of targets
        that moves steadily is followed at a steady speed, not in a stop and a start every control step."""
        target = self._array(target)
        waypoint = self.held + (target - self.held) * ((substep + 1) / substeps)
        out = self.step(waypoint)
        if substep == substeps - 1:
            self.held = target * 1
        return out

    def plan(self, target, substeps: int):
        """(positions, velocities), each (substeps, num_envs, joints): one control step toward ``target``."""
        target = self._array(target)
        steps = [self.substep(target, i, substeps) for i in range(substeps)]
        stack = np.stack if self.device is None else torch.stack
        return stack([p for p, _ in steps]), stack([v for _, v in steps])

    def follow(self, position, velocity) -> None:
        """Take the state a plan made elsewhere ended in (the deployment loop's, replayed on the twin)."""
        self.position, self.velocity = self._array(position).reshape(self.position.shape), \
            self._array(velocity).reshape(self.velocity.shape)
        self.acceleration = self.acceleration * 0
        self.held = self.position * 1

    def get_state(self) -> dict:
        return dict(position=self.position, velocity=self.velocity, acceleration=self.acceleration, held=self.held)

    def set_state(self, state: dict) -> None:
        for key in ("position", "velocity", "acceleration", "held"):
            setattr(self, key, self._array(state[key]).reshape(self.num_envs, len(self.limits)))
