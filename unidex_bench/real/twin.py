"""The digital twin: the rig's drivers backed by a ManiSkill simulation of the same scene, so the whole
hardware path (calibration, observation, loop, safety, trial protocol) runs in tests.

- Arm and hand follow the sent joint targets through the simulator's joint PD drives (control mode
  ``pd_joint_pos``: the same drives the evaluator's task-space controller sets after its IK).
- The depth camera is the task's camera at the task's pose, its image converted to the camera's raw
  format (z16 at the L515's 0.25 mm unit) with noise, dropout and latency when asked.
- The tactile array synthesizes raw counts from the fingertip pad force the task measures:
  baseline + gain x force + noise, clipped to 0..8192, one sensor per fingertip by default, so the
  1.0 N calibration routine itself runs (``apply_load`` is the calibration weight).
- Time is the loop's virtual clock: every control period that passes steps the simulation once, and the
  trial is scored from the object's pose by the evaluator's own success rule.

With ``TwinSensors.ideal()`` (no noise, no latency, float depth) the twin reproduces the simulator's
observations up to floating-point rounding; ``TwinSensors.realistic()`` adds what a real rig has.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from unidex_bench.agents.panda_allegro import ARM_JOINTS, FINGER_NAMES, HAND_JOINTS
from unidex_bench.evaluation.runner import EpisodeOutcome
from unidex_bench.real.clock import VirtualClock
from unidex_bench.real.drivers import (
    TACTILE_MAX_COUNT, ArmDriver, CameraCalibration, CameraIntrinsics, DepthCameraDriver, DepthFrame, DeviceError,
    HandDriver, JointState, Rig, TactileDriver, TactileFrame,
)
from unidex_bench.real.observation import base_to_world
from unidex_bench.tasks.observations.pointcloud import camera_intrinsics, sapien_to_opencv_camera
from unidex_bench.tasks.robot_table_scene import CONTROL_FREQ, SIM_FREQ

L515_DEPTH_UNIT = 0.00025  # m per z16 count: the L515's default depth unit


@dataclass
class TwinSensors:
    depth_noise_m: float = 0.0  # std of Gaussian depth noise at 1 m, growing with depth squared
    depth_dropout: float = 0.0  # fraction of returns lost
    depth_z16: bool = False  # quantize to the L515's raw z16 format (else float metres, exact)
    camera_latency_steps: int = 0  # the newest frame shows the scene this many control steps ago
    tactile_noise_counts: float = 0.0  # std of the raw count noise
    tactile_latency_steps: int = 0
    seed: int = 0

    @classmethod
    def ideal(cls, seed: int = 0) -> "TwinSensors":
        return cls(seed=seed)

    @classmethod
    def realistic(cls, seed: int = 0) -> "TwinSensors":
        """An L515-like camera (about 2 mm depth noise at 1 m, 2% dropout, one control step of latency)
        and barometric sensors with 6 counts of noise, read one step late."""
        return cls(depth_noise_m=0.002, depth_dropout=0.02, depth_z16=True, camera_latency_steps=1,
                   tactile_noise_counts=6.0, tactile_latency_steps=1, seed=seed)

    def to_dict(self) -> dict:
        return asdict(self)


def _delayed(samples: deque, steps: int):
    """The sample ``steps`` control steps old (the queue keeps steps + 1); the newest until that many exist."""
    return samples[0] if len(samples) > steps else samples[-1]


class _TwinDevice:
    """Connection state of a twin device (there is nothing to open: the simulation is in-process)."""

    _connected = False

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected


class _TwinJoints(_TwinDevice):
    def __init__(self, twin: "DigitalTwin", names: list[str], index_attr: str):
        self.twin, self.joint_names, self._index_attr = twin, list(names), index_attr
        self._connected = False
        self.target: np.ndarray | None = None
        self.plan: tuple | None = None  # the tick's shaped substeps (positions, velocities), if sent as a plan
        self.held = False

    def _index(self):
        return getattr(self.twin.agent, self._index_attr).cpu().numpy()

    # Where the reported velocity comes from: PhysX's joint velocity, or ("differenced") the positions'
    # change over the last physics substep, as a driver that differentiates its encoders reports it.
    differenced_velocity = False

    def get_state(self) -> JointState:
        self._require_connected()
        robot = self.twin.agent.robot
        i = self._index()
        q = robot.get_qpos()[0].cpu().numpy().astype(np.float64)
        previous = self.twin.qpos_before_last_substep
        if self.differenced_velocity and previous is not None:
            velocity = (q - previous) / self.twin.substep_s
        else:
            velocity = robot.get_qvel()[0].cpu().numpy().astype(np.float64)
        return JointState(position=q[i], velocity=velocity[i], timestamp=self.twin.state_time)

    def send_target(self, q: np.ndarray) -> None:
        self._require_connected()
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (len(self.joint_names),) or not np.isfinite(q).all():
            raise DeviceError(f"{self.name}: target must be {len(self.joint_names)} finite joint positions, got {q.shape}")
        self.target, self.held, self.plan = q.copy(), False, None

    def send_plan(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        """The loop's shaped substeps: the simulation's drives follow every one (as the simulator's own
        controller would have shaped them), not a second shaping of the tick's last target."""
        positions, velocities = np.asarray(positions, dtype=np.float64), np.asarray(velocities, dtype=np.float64)
        self.send_target(positions[-1])
        self.plan = (positions, velocities)

    def hold(self) -> None:
        # the hand keeps its last target, so a held object stays held; the arm stops where it is
        if self.name == "arm":
            self.target = self.get_state().position
        self.held, self.plan = True, None

    def move_to(self, q: np.ndarray, max_speed: float) -> None:
        """Interpolate to q at ``max_speed`` rad/s, stepping the simulation with the clock."""
        self._require_connected()
        q = np.asarray(q, dtype=np.float64)
        self.held = False
        start = self.get_state().position if self.target is None else self.target
        period = 1.0 / CONTROL_FREQ
        steps = max(1, int(np.ceil(np.abs(q - start).max() / (max_speed * period))))
        for k in range(1, steps + 1):
            self.target = start + (q - start) * k / steps
            self.twin.clock.sleep(period)


class TwinArm(_TwinJoints, ArmDriver):
    name = "arm"

    def __init__(self, twin):
        super().__init__(twin, ARM_JOINTS, "arm_qpos_index")

    def recover(self) -> None:
        self.held = False


class TwinHand(_TwinJoints, HandDriver):
    name = "hand"
    # The Allegro's driver reports velocities differentiated from its encoders' positions (and filtered).
    # PhysX's velocity of a finger in contact carries its solver's correction, 10-60 rad/s for a substep
    # while the finger's position moves at the shaped speed: reported as is, it stopped 9 of 30 runs of
    # the shipped generalist on the hand's velocity watchdog with no finger moving that fast.
    differenced_velocity = True

    def __init__(self, twin):
        super().__init__(twin, HAND_JOINTS, "hand_qpos_index")


class TwinCamera(_TwinDevice, DepthCameraDriver):
    name = "camera"

    def __init__(self, twin: "DigitalTwin"):
        self.twin = twin
        self._connected = False
        spec = twin.env.unwrapped.depth_camera
        fx, fy, cx, cy = camera_intrinsics(spec)
        self._intrinsics = CameraIntrinsics(spec.width, spec.height, fx, fy, cx, cy)
        self.frozen = False  # fault injection: no new frames arrive

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    def latest(self) -> DepthFrame:
        self._require_connected()
        if not self.twin.frames:
            raise DeviceError("camera: no frame has arrived yet")
        t, depth = _delayed(self.twin.frames, self.twin.sensors.camera_latency_steps)
        s = self.twin.sensors
        if s.depth_z16:
            return DepthFrame(np.round(depth / L515_DEPTH_UNIT).clip(0, 65535).astype(np.uint16), L515_DEPTH_UNIT, t,
                              self._intrinsics)
        return DepthFrame(depth, 1.0, t, self._intrinsics)


@dataclass
class TwinTactileModel:
    """Per sensor: raw count = baseline + gain x (pad force + calibration load) + noise."""

    baselines: list
    gains: list  # counts per N

    @classmethod
    def sample(cls, num_sensors: int, seed: int = 0) -> "TwinTactileModel":
        rng = np.random.default_rng([seed, 7])
        return cls(baselines=rng.uniform(900, 1500, num_sensors).round().tolist(),
                   gains=rng.uniform(250, 450, num_sensors).round(1).tolist())


class TwinTactile(_TwinDevice, TactileDriver):
    name = "tactile"

    def __init__(self, twin: "DigitalTwin", sensors_per_finger: int = 1):
        self.twin = twin
        self.sensor_fingers = [f for f in range(4) for _ in range(sensors_per_finger)]
        self.sensor_ids = [f"{FINGER_NAMES[f]}-{k}" for f in range(4) for k in range(sensors_per_finger)]
        self.model = TwinTactileModel.sample(len(self.sensor_ids), twin.sensors.seed)
        self.loads = np.zeros(len(self.sensor_ids))
        self._rng = np.random.default_rng([twin.sensors.seed, 11])
        self._connected = False
        self.dead = False  # fault injection: the board stops sending

    def apply_load(self, sensor: int, newtons: float) -> None:
        """The calibration weight on one sensor (what the operator does by hand on the rig)."""
        self.loads[:] = 0.0
        self.loads[sensor] = newtons

    def release(self) -> None:
        self.loads[:] = 0.0

    def read(self) -> TactileFrame:
        self._require_connected()
        twin = self.twin
        if self.dead:
            t = twin.dead_since if twin.dead_since is not None else twin.state_time
            forces = twin.forces[-1][1] if twin.forces else np.zeros(4)
        else:
            t, forces = _delayed(twin.forces, twin.sensors.tactile_latency_steps)
            if not twin.physics:
                t = twin.clock.now()  # at rest (calibration): a fresh sample at every read
        force = forces[self.sensor_fingers] + self.loads
        counts = np.asarray(self.model.baselines) + np.asarray(self.model.gains) * force
        if twin.sensors.tactile_noise_counts > 0:
            counts = counts + self._rng.normal(0.0, twin.sensors.tactile_noise_counts, counts.shape)
        return TactileFrame(np.clip(np.round(counts), 0, TACTILE_MAX_COUNT).astype(np.int32), t)


class DigitalTwin:
    """A simulated rig: ``rig()`` gives its drivers; ``reset(object_id, seed)`` places the object as the
    evaluator's trial with that seed; ``outcome()`` scores the trial as the evaluator does."""

    def __init__(self, clock: VirtualClock | None = None, sensors: TwinSensors | None = None,
                 object_id: str = "005_tomato_soup_can", sensors_per_finger: int = 1):
        import gymnasium as gym

        import unidex_bench  # noqa: F401  (registers the tasks)

        self.clock = clock or VirtualClock()
        if not getattr(self.clock, "virtual", False):
            raise ValueError("the digital twin runs on a VirtualClock (simulated time), not the wall clock")
        self.sensors = sensors or TwinSensors.ideal()
        # the evaluator's environment, but driven by joint targets and without observations
        self.env = gym.make("UniDexGraspLift-v1", object_ids=[object_id], obs_mode="none", control_mode="pd_joint_pos",
                            reconfiguration_freq=1, reward_mode="none")
        self.object_id = object_id
        self.period = 1.0 / CONTROL_FREQ
        self.substep_s = 1.0 / SIM_FREQ
        self._physics = True
        self.arm, self.hand = TwinArm(self), TwinHand(self)
        self.camera = TwinCamera(self)
        self._depth_rng = np.random.default_rng([self.sensors.seed, 5])
        self.frames: deque = deque()
        self.forces: deque = deque()
        self.dead_since: float | None = None
        self.tactile = TwinTactile(self, sensors_per_finger)
        self.clock.on_advance(self._on_advance)
        self.reset(object_id, 0)

    @property
    def physics(self) -> bool:
        """Whether the simulation steps as time passes (off while the robot rests, e.g. calibration)."""
        return self._physics

    @physics.setter
    def physics(self, on: bool) -> None:
        if on and not self._physics:
            # resume from now: the time that passed at rest is not simulated after the fact
            self.state_time = self.clock.now()
            self._next_step = self.state_time + self.period
            self._physics = True
            self._record_sensors()
        self._physics = bool(on)

    @property
    def task(self):
        return self.env.unwrapped

    @property
    def agent(self):
        return self.task.agent

    def camera_calibration(self) -> CameraCalibration:
        """What a hand-eye calibration of this rig gives: the camera's optical frame in the robot base."""
        cam_world = sapien_to_opencv_camera(self.task.depth_camera_pose())
        T = np.linalg.inv(base_to_world()) @ cam_world
        return CameraCalibration(camera_to_base=T.tolist(), serial="twin", method="digital twin (exact)")

    def rig(self) -> Rig:
        return Rig(arm=self.arm, hand=self.hand, camera=self.camera, tactile=self.tactile,
                   camera_calibration=self.camera_calibration(), extra=dict(twin=self))

    def reset(self, object_id: str, seed: int) -> None:
        """A fresh scene for the evaluator's trial ``seed`` of ``object_id``: the same placement, the
        robot at rest, the outcome counters cleared."""
        self.env.reset(seed=int(seed), options={"object_id": object_id})
        self.qpos_before_last_substep = None  # at rest: PhysX's (zero) velocities until the first step
        self.object_id, self.seed = object_id, int(seed)
        self.state_time = self.clock.now()
        self._next_step = self.state_time + self.period
        q = self.agent.robot.get_qpos()[0].cpu().numpy()
        self.arm.target = q[self.agent.arm_qpos_index.cpu().numpy()].astype(np.float64)
        self.hand.target = q[self.agent.hand_qpos_index.cpu().numpy()].astype(np.float64)
        self.arm.held = self.hand.held = False
        self.outcome_tracker = EpisodeOutcome(1)
        self.steps = 0
        self.max_lift = 0.0
        depth_keep = max(1, self.sensors.camera_latency_steps + 1)
        self.frames = deque(maxlen=depth_keep)
        self.forces = deque(maxlen=max(1, self.sensors.tactile_latency_steps + 1))
        self._record_sensors()

    def _record_sensors(self) -> None:
        depth = self.task.depth_images()[0]
        s = self.sensors
        if s.depth_noise_m > 0 or s.depth_dropout > 0:
            hit = depth > 0
            noisy = depth + self._depth_rng.normal(0.0, 1.0, depth.shape).astype(np.float32) * s.depth_noise_m * depth**2
            keep = self._depth_rng.random(depth.shape) >= s.depth_dropout
            depth = np.where(hit & keep, np.maximum(noisy, 1e-3), 0.0).astype(np.float32)
        if not self.camera.frozen:
            self.frames.append((self.state_time, depth))
        forces = self.task.tip_forces[0].cpu().numpy().astype(np.float64)
        if not self.tactile.dead:
            self.forces.append((self.state_time, forces))
            self.dead_since = None
        elif self.dead_since is None:
            self.dead_since = self.forces[-1][0] if self.forces else self.state_time

    def _on_advance(self, t: float) -> None:
        while self.physics and t >= self._next_step - 1e-9:
            self.step()

    def step(self) -> None:
        """One control step with the current targets (through their shaped substeps, where sent as a plan)."""
        controllers = getattr(self.agent.controller, "controllers", {})
        for device in (self.arm, self.hand):
            if device.plan is not None:
                controllers[device.name].follow_plan(device.plan[0][:, None], device.plan[1][:, None])
                device.plan = None  # one control step's plan; the target then holds
        action = np.concatenate([self.arm.target, self.hand.target]).astype(np.float32)
        scene, robot = self.task.scene, self.agent.robot
        physics_step, before = scene.step, []

        def substep():
            before.append(robot.get_qpos()[0].cpu().numpy().astype(np.float64))
            physics_step()

        scene.step = substep  # the positions before each substep, for differenced velocities
        try:
            _, _, _, _, info = self.env.step(action[None])
        finally:
            scene.step = physics_step
        self.qpos_before_last_substep = before[-1] if before else None
        self.outcome_tracker.update({k: np.asarray(v.cpu() if hasattr(v, "cpu") else v) for k, v in info.items()
                                     if k in ("success", "num_contacts", "lift_height")})
        self.steps += 1
        self.state_time = self._next_step
        self._next_step += self.period
        self._record_sensors()

    def object_lift(self) -> float:
        return float(self.task.obj.pose.p[0, 2] - self.task.init_obj_pos[0, 2])

    def outcome(self) -> dict:
        """The trial scored as the evaluator scores it (success = lifted >= 0.20 m and held 3 s)."""
        rec = self.outcome_tracker.records([None])[0]
        return dict(rec, steps=self.steps, object_id=self.object_id, seed=self.seed)

    def close(self) -> None:
        self.env.close()
