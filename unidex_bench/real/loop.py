"""The deployment loop: any evaluator policy on the robot at 20 Hz, through the same ``Policy`` interface
and adapters as the evaluator (ACT's temporal ensembling lives in its adapter), the same observation
functions and the same task-space IK as the simulator (``TaskSpaceIK``), with the safety filter between
the IK and the motors and a watchdog on every input.

Why not ManiSkill's ``Sim2RealEnv``: it builds observations before the real joint positions are copied
in, assumes RGB cameras (its default preprocessing resizes images), does not reset ``_elapsed_steps``,
and its agent's ``__getattr__`` falls back silently to the simulated agent, so a missing real reading
would come from the simulator unnoticed. The loop here reads every input from the drivers, stamps it on
its clock, and has nothing to fall back to. ``agent.py`` still offers the rig as a ``BaseRealAgent``.

One tick (period 1/20 s): check the operator stop and the tick's lateness; read the joints, the newest
depth frame and tactile sample and check their age; build the observation; ask the policy (within a
timeout); IK; target shaping (the simulator's shaper, its limits and its five 100 Hz substeps: the
drivers get the targets the simulated drives get); safety filter; send; log; sleep to the next tick. On
hardware a watchdog thread also polls the arm's velocities between ticks (200 Hz). Any watchdog fault,
operator stop or exception holds the robot and ends the trial; the log keeps every tick that ran.
"""

from __future__ import annotations

import secrets
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from unidex_bench.agents.action_layout import ACTION_DIM
from unidex_bench.agents.kinematics import ArmHandKinematics
from unidex_bench.agents.panda_allegro import ARM_JOINTS, HAND_JOINTS
from unidex_bench.agents.robot_description import build_robot_description, joint_limits
from unidex_bench.agents.target_shaping import ROBOT_LIMITS, JointLimits, TargetShaper, shaping_limits
from unidex_bench.agents.wrist_fingertip_controller import TaskSpaceIK, default_arm_ik, default_hand_ik
from unidex_bench.evaluation.policy import Policy
from unidex_bench.evaluation.protocol import trial_key
from unidex_bench.real.drivers import DeviceError, Rig
from unidex_bench.real.observation import ObservationBuilder, base_to_world
from unidex_bench.real.safety import STEP_CAP_FRACTION, ArmVelocityWatchdog, SafetyConfig, SafetyFilter, SafetyStop
from unidex_bench.real.trial_log import TrialLog
from unidex_bench.tasks.grasp_lift import EPISODE_STEPS
from unidex_bench.tasks.robot_table_scene import SIM_FREQ

CONTROL_HZ = 20.0
DEPLOYABLE_OBS_MODE = "visuotactile"
DEPLOYABLE_CONTROL_MODE = "pd_wrist_fingertip_target"
LOG_CLOUD_POINTS = 128  # the camera points kept per tick in the log (every 4th of the 508, and the 4 tips)


class StopSignal:
    """The operator's stop: set by Ctrl-C or by ``s`` + Enter (``ConsoleInput``) while a run is active
    (``during_run()``), or by anyone holding it. ``armed`` says whether a run is active."""

    def __init__(self):
        self._event = threading.Event()
        self.reason = ""
        self.armed = False

    def set(self, reason: str = "operator stop") -> None:
        self.reason = self.reason or reason
        self._event.set()

    def clear(self) -> None:
        self.reason = ""
        self._event.clear()

    def is_set(self) -> bool:
        return self._event.is_set()

    @contextmanager
    def during_run(self):
        """Arm the stop for one run: Ctrl-C sets it (the loop then holds the robot) instead of raising
        in the middle of a command."""
        self.armed = True
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, lambda *_: self.set("operator stop (Ctrl-C)")) if main else None
        try:
            yield
        finally:
            self.armed = False
            if main:
                signal.signal(signal.SIGINT, previous)


class ConsoleInput:
    """The one reader of the terminal, so that a stop key and the operator's answers never compete for
    a line: while a run is active, ``s`` (or ``stop``) sets the stop and other lines are dropped;
    between runs, lines answer the pending prompt (``input``)."""

    STOP_WORDS = ("s", "stop")

    def __init__(self, stop: StopSignal, stream=None):
        import queue
        import sys

        self.stop, self.stream = stop, stream or sys.stdin
        self._lines: "queue.Queue[str | None]" = queue.Queue()
        threading.Thread(target=self._read, daemon=True, name="console").start()

    def _read(self) -> None:
        for line in self.stream:
            if self.stop.armed:
                if line.strip().lower() in self.STOP_WORDS:
                    self.stop.set("operator stop (keyboard)")
                continue
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def input(self, prompt: str = "") -> str:
        print(prompt, end="", flush=True)
        line = self._lines.get()
        if line is None:
            raise EOFError("the terminal closed")
        return line


@dataclass
class LoopConfig:
    rate_hz: float = CONTROL_HZ
    max_steps: int = EPISODE_STEPS  # 10 s: the simulated episode's length
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    # The simulator's target shaping (task version 4): the same limits, shaped per physics substep.
    # None sends the IK's targets unshaped (task version 3's controllers, for comparing with it).
    shaping: JointLimits | None = field(default_factory=shaping_limits)
    shaping_hz: float = SIM_FREQ

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def substeps(self) -> int:
        n = self.shaping_hz / self.rate_hz
        if abs(n - round(n)) > 1e-9 or n < 1:
            raise ValueError(f"the shaping rate ({self.shaping_hz:g} Hz) must be a whole multiple of the loop's "
                             f"rate ({self.rate_hz:g} Hz), as the simulator's physics substeps are of its control steps")
        return int(round(n))

    def to_dict(self) -> dict:
        return dict(rate_hz=self.rate_hz, max_steps=self.max_steps, safety=self.safety.to_dict(),
                    shaping=None if self.shaping is None else self.shaping.to_dict(), shaping_hz=self.shaping_hz)


@dataclass
class TrialResult:
    steps: int
    stop_reason: str | None  # None: the trial ran its full length
    stop_detail: str = ""
    rejected_ticks: int = 0
    limited_ticks: int = 0
    max_lift_estimate_m: float = 0.0
    first_contact_step: int | None = None
    log_path: str | None = None
    wall_s: float = 0.0
    extras: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def check_deployable(policy: Policy) -> None:
    """Hardware runs policies that see what the robot sees and act in the 21-D task space."""
    if policy.control_mode != DEPLOYABLE_CONTROL_MODE or policy.action_dim != ACTION_DIM:
        raise ValueError(
            f"{policy.name} acts in {policy.control_mode!r} ({policy.action_dim}-D); the robot takes the 21-D "
            f"{DEPLOYABLE_CONTROL_MODE!r} targets (residual specialists need the human reference of their episode)")
    if policy.obs_mode != DEPLOYABLE_OBS_MODE:
        raise ValueError(
            f"{policy.name} observes {policy.obs_mode!r}; the robot provides {DEPLOYABLE_OBS_MODE!r} (point cloud, "
            "proprioception, contact bits). State baselines need the object's ground-truth pose, which hardware "
            "does not have; deploy a visuo-tactile generalist")


def task_space_ik(kinematics: ArmHandKinematics) -> TaskSpaceIK:
    """The simulator's IK (its solver settings) with the URDF's joint limits."""
    lower, upper = joint_limits(build_robot_description().urdf.read_text(), ARM_JOINTS + HAND_JOINTS)
    return TaskSpaceIK(kinematics, lower, upper, default_arm_ik(), default_hand_ik(), len(ARM_JOINTS))


class PolicyTimeout(TimeoutError):
    """The policy did not answer in time; ``thread`` is its call, still running."""

    def __init__(self, message: str, thread: threading.Thread):
        super().__init__(message)
        self.thread = thread


def _call_with_timeout(fn, timeout: float):
    """Run ``fn()`` on a daemon thread; (value, None) or (None, exception); raises PolicyTimeout if it has
    not returned within ``timeout`` wall seconds (the thread is then left to finish, and the loop refuses
    to start another run while it has not)."""
    box: dict = {}
    done = threading.Event()

    def run():
        try:
            box["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - reported to the loop, which holds the robot
            box["error"] = e
        done.set()

    thread = threading.Thread(target=run, daemon=True, name="policy-call")
    thread.start()
    if not done.wait(timeout):
        raise PolicyTimeout(f"the policy did not answer within {timeout:g} s", thread)
    return box.get("value"), box.get("error")


class DeploymentLoop:
    def __init__(self, rig: Rig, policy: Policy, observer: ObservationBuilder, clock, config: LoopConfig = LoopConfig(),
                 stop: StopSignal | None = None, ik: TaskSpaceIK | None = None):
        check_deployable(policy)
        self.rig, self.policy, self.observer, self.clock, self.config = rig, policy, observer, clock, config
        self.stop = stop or StopSignal()
        self.ik = ik or task_space_ik(observer.kinematics)
        self.root_world = torch.as_tensor(base_to_world())[None]
        self.safety = SafetyFilter(config.safety, self.ik.lower.numpy(), self.ik.upper.numpy(),
                                   observer.forward_kinematics, n_arm=len(ARM_JOINTS))
        self.shaper = None if config.shaping is None else TargetShaper(config.shaping, config.period / config.substeps)
        # The path toward a target the filter bounded or braked to: shaped too, at the filter's caps (0.875 of the
        # robot's limits), so that within a tick as between ticks no substep asks for more than the caps allow.
        self.cap_shaper = None if config.shaping is None else TargetShaper(
            ROBOT_LIMITS.scaled(STEP_CAP_FRACTION), config.period / config.substeps)
        self._pending_call: threading.Thread | None = None  # a timed-out policy call still running
        self._key_secret = secrets.token_bytes(32)  # the policies' trial keys (protocol.trial_key), never sent
        # Between ticks on hardware: the arm's velocities polled faster than the loop runs (see safety.py).
        self._send_lock = threading.Lock()
        self.watchdog = None if clock.virtual or not config.safety.velocity_watchdog_hz else ArmVelocityWatchdog(
            rig.arm, self.safety.velocity_cap[:len(ARM_JOINTS)], config.safety.velocity_watchdog_hz, self._watchdog_trip)

    def _watchdog_trip(self, reason: str) -> None:
        """From the watchdog's thread: hold the arm now; the loop sends nothing more and stops next check."""
        with self._send_lock:
            try:
                self.rig.arm.hold()
            except Exception:  # noqa: BLE001 - the loop holds every device again when it stops
                pass

    def _joint_states(self, now: float):
        arm, hand = self.rig.arm.get_state(), self.rig.hand.get_state()
        limit = self.config.safety.max_joint_age_s
        for device, state, n in ((self.rig.arm, arm, len(ARM_JOINTS)), (self.rig.hand, hand, len(HAND_JOINTS))):
            if np.shape(state.position) != (n,) or not np.isfinite(state.position).all():
                raise SafetyStop("device_fault", f"{device.name} reported joint positions {np.shape(state.position)} "
                                 "that are not finite or not of its joint count")
            if now - state.timestamp > limit:
                raise SafetyStop("device_fault", f"{device.name}'s newest joint state is {1e3 * (now - state.timestamp):.0f} "
                                 f"ms old (limit {1e3 * limit:.0f} ms): is its driver still running?")
        return arm, hand

    def _inputs(self, now: float):
        """The newest depth frame and tactile sample, each checked for age."""
        cfg = self.config.safety
        frame = self._fresh(self.rig.camera.latest, now, cfg.max_frame_age_s, "stale_frame", "depth frame")
        tactile = self._fresh(self.rig.tactile.read, now, cfg.max_tactile_age_s, "tactile_dropout", "tactile sample")
        return frame, tactile

    @staticmethod
    def _fresh(read, now: float, max_age: float, reason: str, what: str):
        try:
            sample = read()
        except DeviceError as e:
            raise SafetyStop(reason, str(e)) from None
        if now - sample.timestamp > max_age:
            raise SafetyStop(reason, f"newest {what} is {1e3 * (now - sample.timestamp):.0f} ms old "
                             f"(limit {1e3 * max_age:.0f} ms)")
        return sample

    def _policy_action(self, obs: dict) -> tuple[np.ndarray, np.ndarray | None]:
        try:
            action, error = _call_with_timeout(lambda: self.policy.act(obs), self.config.safety.policy_timeout_s)
        except PolicyTimeout as e:
            self._pending_call = e.thread
            raise SafetyStop("policy_timeout", str(e)) from None
        if error is not None:
            raise SafetyStop("policy_error", f"{type(error).__name__}: {error}")
        chunk = getattr(self.policy, "last_chunk", None)
        return np.asarray(action, dtype=np.float64), (None if chunk is None else np.asarray(chunk)[0])

    def hold(self) -> None:
        for device in (self.rig.arm, self.rig.hand):
            try:
                device.hold()
            except Exception:  # hold every device we can
                pass

    def run_trial(self, log_path: Path | None = None, meta: dict | None = None, seed: int = 0,
                  policy_key: int | None = None) -> TrialResult:
        """One trial from the robot's current (reset) configuration; the robot holds at its end. The policy's
        reset gets ``policy_key`` (None: a key derived from ``seed`` with this loop's own secret), never the
        placement's seed, as in the evaluator."""
        cfg, clock, period = self.config, self.clock, self.config.period
        wall0 = time.monotonic()
        log = TrialLog(log_path, dict(meta or {}, policy=self.policy.metadata(), loop=cfg.to_dict())) if log_path else None
        result = TrialResult(steps=0, stop_reason=None, log_path=str(log_path) if log_path else None)
        self.stop.clear()  # a stop belongs to the run it was given in
        contact_wrist_z = None
        try:
            with self.stop.during_run():
                self._check_policy_idle()
                self.policy.reset(1, [trial_key(self._key_secret, seed) if policy_key is None else int(policy_key)])
                self.observer.reset()
                arm, hand = self._joint_states(clock.now())
                q_now = np.concatenate([arm.position, hand.position])
                self.safety.reset(q_now)
                if self.shaper is not None:
                    self.shaper.reset(q_now[None])
                if self.watchdog is not None:
                    self.watchdog.start()
                ik_q = torch.as_tensor(q_now, dtype=torch.float64)[None]  # warm start, as the simulated controller
                t0 = clock.now()
                for k in range(cfg.max_steps):
                    scheduled = t0 + k * period
                    now = clock.now()
                    self._check_in_time(scheduled, k)
                    arm, hand = self._joint_states(now) if k else (arm, hand)
                    fast = self.safety.check_velocity(np.concatenate([arm.velocity, hand.velocity]))
                    if fast:
                        raise SafetyStop("velocity", fast)
                    frame, tactile = self._inputs(now)
                    ro = self.observer.build(arm, hand, frame, tactile)
                    t_policy = time.monotonic()
                    action, chunk = self._policy_action(ro.obs)
                    policy_ms = 1e3 * (time.monotonic() - t_policy)
                    if action.shape != (1, ACTION_DIM) or not np.isfinite(action).all():
                        q_ik = np.full(len(q_now), np.nan)  # the filter rejects it: the robot holds
                    else:
                        ik_q = self.ik.solve(torch.as_tensor(action), ik_q, self.root_world)
                        q_ik = ik_q[0].numpy()
                    plan = self._shape(q_ik)
                    check = self.safety.check(q_ik if plan is None else plan[0][-1])
                    # The inputs were fresh when read; a slow policy or a stop during its call must not let a
                    # target computed from them out late.
                    self._check_in_time(scheduled, k)
                    self._inputs(clock.now())
                    self._send(check, plan)
                    result.rejected_ticks += bool(check.rejected)
                    result.limited_ticks += bool(check.limited)
                    # Lift estimate for the operator's record: the wrist's rise since two fingertips first
                    # touched, while at least two still do.
                    if ro.bits.sum() >= 2 and contact_wrist_z is None:
                        contact_wrist_z, result.first_contact_step = float(ro.wrist_world[2, 3]), k
                    lift = float(ro.wrist_world[2, 3]) - contact_wrist_z if (contact_wrist_z is not None and ro.bits.sum() >= 2) else 0.0
                    result.max_lift_estimate_m = max(result.max_lift_estimate_m, lift)
                    if log is not None:
                        log.append(self._log_row(now, clock, policy_ms, frame, tactile, arm, hand, action, q_ik, check, ro,
                                                 chunk, lift, None if plan is None else plan[0][-1]))
                    result.steps = k + 1
                    if self.safety.too_many_rejections():
                        raise SafetyStop("rejected_targets", f"{cfg.safety.max_rejected_ticks} targets in a row failed the "
                                         f"safety checks (last: {check.rejected[-1]})")
                    clock.sleep_until(t0 + (k + 1) * period)
        except SafetyStop as stop:
            result.stop_reason, result.stop_detail = stop.reason, stop.detail
        except DeviceError as e:
            result.stop_reason, result.stop_detail = "device_fault", str(e)
        except BaseException as e:
            result.stop_reason, result.stop_detail = "error", f"{type(e).__name__}: {e}"
            self.hold()
            result.wall_s = time.monotonic() - wall0
            if log is not None:
                log.close(result.to_dict(), complete=False)
            raise
        finally:
            if self.watchdog is not None:
                self.watchdog.stop()
                result.extras.update(watchdog_polls=self.watchdog.polls, watchdog_late_polls=self.watchdog.late_polls,
                                     watchdog_max_gap_ms=round(1e3 * self.watchdog.max_gap_s, 2))
            self.hold()  # after a stop, and at the end of every run: the operator judges the hold
        result.wall_s = time.monotonic() - wall0
        if log is not None:
            log.close(result.to_dict())
        return result

    def _shape(self, q_ik: np.ndarray):
        """The tick's shaped substeps (positions, velocities), each (substeps, 23), toward the IK's target;
        None without shaping, or for a target the filter will reject anyway (not finite)."""
        if self.shaper is None or not np.isfinite(q_ik).all() or q_ik.shape != self.shaper.position.shape[1:]:
            return None
        # inside the filter's joint-limit margins, so that the filter's routine clamp never cuts a plan
        target = np.clip(q_ik, self.safety.lower, self.safety.upper)
        self._shaper_before = {k: v.copy() for k, v in self.shaper.get_state().items()}  # if the filter binds
        positions, velocities = self.shaper.plan(target[None], self.config.substeps)
        return positions[:, 0], velocities[:, 0]

    def _send(self, check, plan) -> None:
        """The shaped plan when the safety filter passed its end unchanged; else a path shaped at the filter's
        caps toward the filter's target (bounded, or braking after a rejection), which the next check starts
        from. Nothing is sent once the velocity watchdog has tripped."""
        n = len(ARM_JOINTS)
        if plan is None or check.rejected or check.limited:
            if self.shaper is None:
                plan = None  # unshaped (task version 3's controllers): the bare targets
            else:
                cap = self.cap_shaper
                # from the tick's start: the shaper's own plan for it (if any) is not what is sent
                cap.set_state(self._shaper_before if plan is not None else self.shaper.get_state())
                if check.rejected:  # braking: straight for where the filter's brake stops, landing on it exactly
                    target = np.clip(check.sent + self.safety.braking_distance(self.safety.last_step),
                                     self.safety.lower, self.safety.upper)
                    cap.held = cap.position * 0 + target
                else:  # bounded: from where the path is, not from the IK's last (unreached) target
                    target = check.sent
                    cap.held = cap.position * 1
                positions, velocities = cap.plan(target[None], self.config.substeps)
                plan = (positions[:, 0], velocities[:, 0])
                self.shaper.set_state(self.cap_shaper.get_state())  # it brings a faster state down at its limit
                self.safety.moved_to(plan[0][-1])
                check.sent = plan[0][-1].copy()
        with self._send_lock:
            self._raise_if_watchdog_tripped()
            if plan is None:
                self.rig.arm.send_target(check.sent[:n])
                self.rig.hand.send_target(check.sent[n:])
                return
            positions, velocities = plan
            self.rig.arm.send_plan(positions[:, :n], velocities[:, :n])
            self.rig.hand.send_plan(positions[:, n:], velocities[:, n:])

    def _raise_if_watchdog_tripped(self) -> None:
        if self.watchdog is not None and self.watchdog.tripped:
            raise SafetyStop("velocity", self.watchdog.tripped)

    def _check_in_time(self, scheduled: float, k: int) -> None:
        self._raise_if_watchdog_tripped()
        if self.stop.is_set():
            raise SafetyStop("operator_stop", self.stop.reason)
        late = self.clock.now() - scheduled
        limit = self.config.safety.max_overrun * self.config.period
        if late > limit:
            raise SafetyStop("overrun", f"tick {k} is {1e3 * late:.0f} ms behind its schedule (limit {1e3 * limit:.0f} ms)")

    def _check_policy_idle(self) -> None:
        """A policy call that timed out may still be running; it would write into the next trial's state."""
        pending = self._pending_call
        if pending is not None and pending.is_alive():
            pending.join(1.0)
            if pending.is_alive():
                raise SafetyStop("policy_timeout", "the policy is still busy with a call that timed out; restart it "
                                 "(or its server) before the next run")
        self._pending_call = None

    @staticmethod
    def _log_row(now, clock, policy_ms, frame, tactile, arm, hand, action, q_ik, check, ro, chunk, lift, q_shaped) -> dict:
        pcd = ro.obs["pcd"][0]
        keep = np.linspace(0, len(pcd) - 5, LOG_CLOUD_POINTS).round().astype(int)  # spread over all camera points
        row = dict(
            t=now, tick_ms=1e3 * (clock.now() - now), policy_ms=policy_ms,
            frame_age_ms=1e3 * (now - frame.timestamp), tactile_age_ms=1e3 * (now - tactile.timestamp),
            arm_q=arm.position, arm_dq=arm.velocity, hand_q=hand.position, hand_dq=hand.velocity,
            action=action.reshape(-1)[:ACTION_DIM] if action.size >= ACTION_DIM else np.full(ACTION_DIM, np.nan),
            target_ik=q_ik, target_shaped=q_ik if q_shaped is None else q_shaped, target_sent=check.sent, rejected=bool(check.rejected), limited=bool(check.limited),
            safety_events="; ".join(check.rejected + check.limited), tactile_counts=ro.counts, contact_bits=ro.bits,
            cloud=np.concatenate([pcd[keep], pcd[-4:]]), num_camera_points=ro.num_camera_points, lift_estimate_m=lift,
        )
        if chunk is not None:
            row["chunk"] = chunk
        return row


def reset_robot(rig: Rig, arm_q: np.ndarray, hand_q: np.ndarray, confirm, max_speed: float = 0.3) -> bool:
    """The slow, confirmed reset: the operator confirms, the hand opens, then the arm moves home, no joint
    faster than ``max_speed`` rad/s. Returns False when the operator declines (the robot stays held)."""
    if not confirm(f"Reset the robot to its start pose at {max_speed:g} rad/s? The hand opens first. [y/N] "):
        return False
    rig.hand.move_to(np.asarray(hand_q, dtype=float), max_speed=3 * max_speed)
    rig.arm.recover()
    rig.arm.move_to(np.asarray(arm_q, dtype=float), max_speed=max_speed)
    return True
