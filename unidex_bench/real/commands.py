"""``unidex-bench hardware ...``: calibrate, check, trial, table and the twin consistency check, on a rig
file (real hardware) or on the digital twin (``--twin``)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from unidex_bench.agents.panda_allegro import REST_ARM_QPOS, REST_HAND_QPOS


def open_rig(rig_file: Path | None, twin: bool, twin_realistic: bool = False):
    """(rig, clock, twin or None) for a rig file or for the digital twin."""
    if twin:
        from unidex_bench.real.clock import VirtualClock
        from unidex_bench.real.twin import DigitalTwin, TwinSensors

        clock = VirtualClock()
        sim = DigitalTwin(clock, TwinSensors.realistic() if twin_realistic else TwinSensors.ideal())
        rig = sim.rig()
        rig.connect()
        return rig, clock, sim
    if rig_file is None:
        raise ValueError("name the robot: --rig RIG.json (see docs/real_robot_drivers.md), or --twin for the digital twin")
    from unidex_bench.real.clock import WallClock
    from unidex_bench.real.rig import RigFile

    rig = RigFile.load(rig_file).build()
    rig.connect()
    return rig, WallClock(), None


def cmd_calibrate(rig_file, twin: bool, out: Path, seconds: float) -> Path:
    from unidex_bench.real.consistency import twin_calibration
    from unidex_bench.real.tactile import calibrate

    rig, clock, sim = open_rig(rig_file, twin)
    try:
        if sim is not None:
            cal = twin_calibration(sim, clock)
        else:
            cal = calibrate(rig.tactile, clock, input, seconds=seconds, rig=str(rig.extra.get("name", "")))
        cal.save(out)
    finally:
        rig.disconnect()
    print(f"tactile calibration of {len(cal.sensor_ids)} sensors -> {out}")
    for sid, b, s, t in zip(cal.sensor_ids, cal.baselines, cal.noise, cal.thresholds):
        print(f"  {sid}: baseline {b:.1f} +- {s:.1f}, threshold {t:.1f}")
    return out


def load_tactile_calibration(path: Path | None, rig, sim, clock):
    from unidex_bench.real.consistency import twin_calibration
    from unidex_bench.real.tactile import TactileCalibration

    path = path or rig.extra.get("tactile_calibration")  # the rig file's, unless one is named
    if path is None:
        if sim is None:
            raise ValueError("name the tactile calibration (--tactile-calibration FILE): run `unidex-bench hardware "
                             "calibrate` first")
        return twin_calibration(sim, clock)
    cal = TactileCalibration.load(path)
    cal.check_sensors(rig.tactile)
    return cal


def cmd_check(rig_file, twin: bool, tactile_calibration: Path | None, seconds: float) -> int:
    """Connect everything, read every device at 20 Hz for ``seconds`` and report rates, ages and the
    observation; exit status 1 when something would trip the loop's watchdog."""
    from unidex_bench.real.observation import ObservationBuilder
    from unidex_bench.real.safety import SafetyConfig

    rig, clock, sim = open_rig(rig_file, twin)
    limits = SafetyConfig()
    problems = []
    try:
        cal = load_tactile_calibration(tactile_calibration, rig, sim, clock)
        observer = ObservationBuilder(rig.camera_calibration, cal)
        for d in rig.devices:
            print(f"{d.name}: {type(d).__name__}, features {d.features}")
        frame_ages, tactile_ages, joint_ages, frames, samples = [], [], [], set(), set()
        end = clock.now() + seconds
        while clock.now() < end:
            now = clock.now()
            arm, hand, frame, tac = rig.arm.get_state(), rig.hand.get_state(), rig.camera.latest(), rig.tactile.read()
            frame_ages.append(now - frame.timestamp)
            tactile_ages.append(now - tac.timestamp)
            joint_ages.append(now - min(arm.timestamp, hand.timestamp))
            frames.add(frame.timestamp)
            samples.add(tac.timestamp)
            clock.sleep(0.05)
        ro = observer.build(arm, hand, frame, tac)
        domain = f", stamped in {frame.timestamp_domain}" if frame.timestamp_domain else ""
        print(f"depth: {frame.intrinsics.width}x{frame.intrinsics.height}, {len(frames) / seconds:.1f} new frames/s, "
              f"age max {1e3 * max(frame_ages):.0f} ms (from capture{domain}); {ro.num_camera_points} points in the "
              "workspace crop")
        print(f"joints: state age max {1e3 * max(joint_ages):.0f} ms")
        print(f"tactile: {len(samples) / seconds:.1f} new samples/s, age max {1e3 * max(tactile_ages):.0f} ms, counts "
              f"{ro.counts.tolist()}, bits {ro.bits.astype(int).tolist()}")
        print(f"arm q {np.round(arm.position, 3).tolist()}\nhand q {np.round(hand.position, 3).tolist()}")
        print(f"wrist (world) {np.round(ro.wrist_world[:3, 3], 3).tolist()}")
        if max(frame_ages) > limits.max_frame_age_s:
            problems.append(f"depth frames up to {1e3 * max(frame_ages):.0f} ms old (the loop stops at "
                            f"{1e3 * limits.max_frame_age_s:.0f} ms)")
        if max(joint_ages) > limits.max_joint_age_s:
            problems.append(f"joint states up to {1e3 * max(joint_ages):.0f} ms old (limit "
                            f"{1e3 * limits.max_joint_age_s:.0f} ms)")
        if max(tactile_ages) > limits.max_tactile_age_s:
            problems.append(f"tactile samples up to {1e3 * max(tactile_ages):.0f} ms old (limit "
                            f"{1e3 * limits.max_tactile_age_s:.0f} ms)")
        if ro.bits.any():
            problems.append(f"contact bits {ro.bits.astype(int).tolist()} with nothing touching: recalibrate")
        if ro.num_camera_points < 50:
            problems.append(f"only {ro.num_camera_points} depth points in the workspace: check the camera and its calibration")
    finally:
        rig.disconnect()
    for p in problems:
        print(f"PROBLEM: {p}")
    print("check passed" if not problems else f"check failed ({len(problems)} problem(s))")
    return 1 if problems else 0


def parse_policies(specs: list[str]) -> dict[str, str]:
    out = {}
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise ValueError(f"--policy takes LABEL=SPEC (e.g. pcd_contact=assets/checkpoints/act_pcd_contact_cpu), "
                             f"got {spec!r}")
        if label in out:
            raise ValueError(f"policy label {label!r} given twice")
        out[label] = path
    return out


def cmd_trial(rig_file, twin: bool, policy_specs: list[str], objects, trials: int, schedule_seed: int, out: Path,
              tactile_calibration: Path | None, max_steps: int, twin_realistic: bool = False,
              simulation_bounds: bool = False) -> dict:
    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.real.loop import ConsoleInput, LoopConfig, StopSignal, check_deployable
    from unidex_bench.real.observation import ObservationBuilder
    from unidex_bench.real.protocol import HardwareSession, TerminalOperator, TwinOperator, placement_schedule
    from unidex_bench.real.safety import SafetyConfig
    from unidex_bench.runs.identity import hardware_session_identity

    if not twin and (twin_realistic or simulation_bounds):
        raise ValueError("--twin-realistic-sensors and --twin-simulation-bounds are for the digital twin (--twin) only; "
                         "a robot always runs the hardware safety defaults")
    specs = parse_policies(policy_specs)
    policies = {label: load_policy(spec) for label, spec in specs.items()}
    for p in policies.values():
        check_deployable(p)
    schedule = placement_schedule(objects, trials, sorted(policies), schedule_seed)
    rig, clock, sim = open_rig(rig_file, twin, twin_realistic)
    try:
        cal = load_tactile_calibration(tactile_calibration, rig, sim, clock)
        observer = ObservationBuilder(rig.camera_calibration, cal)
        if sim is None:
            safety = SafetyConfig()
        else:  # the twin's clock is virtual: the wall-clock policy budget does not apply
            safety = (SafetyConfig.simulation_bounds if simulation_bounds else SafetyConfig)(policy_timeout_s=120.0)
        stop = StopSignal()
        console = None
        if sim is None:  # one reader of the terminal: prompts' answers, and 's' as a stop during a run
            console = ConsoleInput(stop)
        operator = TwinOperator(sim) if sim is not None else TerminalOperator(input_fn=console.input)
        loop = LoopConfig(max_steps=max_steps, safety=safety)
        identity = hardware_session_identity(
            policies, schedule, loop.to_dict(), rig=rig.extra.get("name", "digital twin" if sim else ""), specs=specs,
            simulation_bounds=simulation_bounds, twin_sensors=sim.sensors.to_dict() if sim else None,
            # the twin recalibrates on every start (same thresholds): its date must not block a resume
            tactile_calibration=dict(sensor_ids=cal.sensor_ids, thresholds=cal.thresholds,
                                     date=None if sim is not None else cal.date),
            camera_calibration=rig.camera_calibration.camera_to_base)
        session = HardwareSession(out, policies, rig, clock, observer, operator, schedule, (REST_ARM_QPOS, REST_HAND_QPOS),
                                  loop, identity=identity, stop=stop)
        if sim is None:
            print("Type s + Enter (or Ctrl-C) during a run to stop it; the robot then holds.")
        done = session.run()
    finally:
        rig.disconnect()
    print(f"{len(done)} runs recorded in {session.records_path}")
    return done


def cmd_table(session: Path, out: Path | None) -> list[Path]:
    from unidex_bench.real.protocol import hardware_table, write_hardware_table
    from unidex_bench.runs.records import load_records

    records = load_records(Path(session) / "records.jsonl")
    table = hardware_table(records)
    paths = write_hardware_table(table, out or Path(session) / "table_1")
    print(Path(paths[0]).read_text())
    return paths


def cmd_consistency(policy_spec: str, objects, per_object: int, out: Path, settings, workers: int) -> dict:
    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.real.consistency import consistency_check

    policy = load_policy(policy_spec)
    t = time.time()
    result = consistency_check(policy, policy_spec, objects, per_object, out, settings, workers)
    print(json.dumps(result["summary"], indent=1))
    print(f"comparison {Path(out) / 'comparison.csv'}, run file {Path(out) / 'run.json'} ({time.time() - t:.0f} s)")
    return result
