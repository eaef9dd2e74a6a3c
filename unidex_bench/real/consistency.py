"""The twin-versus-simulator consistency check: one policy through the twin's full hardware path (depth
image -> deprojection -> crop -> FPS, FK proprioception, tactile counts -> calibrated bits, the loop, its
IK and safety filter, the virtual clock) and through the simulation evaluator, on the same placements
(the evaluator's trial seeds), compared placement by placement.

Settings of the twin (each a separate column of the comparison):
- ``ideal``: no sensor noise, no latency, float depth; safety checks that do not bind
  (``SafetyConfig.simulation_bounds``). What remains between the two paths is floating-point rounding
  (depth -> points, FK vs the simulator's link poses).
- ``sensors``: an L515-like camera and noisy, late tactile counts (``TwinSensors.realistic``), the same
  non-binding safety checks: what the sensors alone change.
- ``hardware_safety``: ideal sensors with the hardware safety defaults (limit margins, step and velocity
  caps): what the safety layer alone changes.
And two controls on the simulator itself, which show how many outcomes it flips on its own under
differences of the size of floating-point rounding: ``batch1`` re-runs the evaluator with one worker
(the policy then sees one trial per call instead of a batch of two, which rounds differently), and
``jitter`` re-runs it with every camera point moved by Gaussian noise of 0.1 micrometre (the size of
the rounding between the twin's depth path and the simulator's points). Results are resumable
records per setting, a comparison table and a run file with provenance.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from unidex_bench.evaluation.policy import Policy
from unidex_bench.evaluation.protocol import EVAL_SEEDS, Trial
from unidex_bench.evaluation.runner import evaluate
from unidex_bench.paths import atomic_write_text, command_line
from unidex_bench.real.clock import VirtualClock
from unidex_bench.real.loop import DeploymentLoop, LoopConfig
from unidex_bench.real.observation import ObservationBuilder
from unidex_bench.real.safety import SafetyConfig
from unidex_bench.real.tactile import TactileCalibration, calibrate
from unidex_bench.real.trial_log import read_trial_log
from unidex_bench.real.twin import DigitalTwin, TwinSensors
from unidex_bench.runs.identity import evaluation_identity
from unidex_bench.runs.records import append_records, check_identity, load_records, trial_key_secret

SETTINGS = {
    "ideal": (TwinSensors.ideal, SafetyConfig.simulation_bounds),
    "sensors": (TwinSensors.realistic, SafetyConfig.simulation_bounds),
    "hardware_safety": (TwinSensors.ideal, SafetyConfig),
}
# The twin's clock is virtual, so the policy's wall-clock time is not the 20 Hz budget here; a generous
# timeout keeps a slow shared CPU from tripping it.
TWIN_POLICY_TIMEOUT_S = 120.0
JITTER_M = 1e-7


class JitteredPoints(Policy):
    """``policy`` with its camera points moved by N(0, ``std``) per coordinate, seeded per trial."""

    def __init__(self, policy: Policy, std: float = JITTER_M):
        self.policy, self.std = policy, float(std)
        self.name, self.obs_mode = policy.name, policy.obs_mode
        self.control_mode, self.action_dim = policy.control_mode, policy.action_dim
        self.checkpoint_sha256 = getattr(policy, "checkpoint_sha256", None)

    def metadata(self) -> dict:
        return dict(self.policy.metadata(), camera_point_jitter_m=self.std)

    def reset(self, num_envs: int, keys=None) -> None:
        keys = list(keys) if keys is not None else list(range(num_envs))
        self._rngs = [np.random.default_rng([int(k), 23]) for k in keys]
        self.policy.reset(num_envs, keys)

    def act(self, obs):
        obs = dict(obs)
        pcd = np.array(obs["pcd"], dtype=np.float32, copy=True)
        for i, rng in enumerate(self._rngs):
            pcd[i, :-4, :3] += rng.normal(0.0, self.std, pcd[i, :-4, :3].shape).astype(np.float32)
        obs["pcd"] = pcd
        return self.policy.act(obs)


def twin_calibration(twin: DigitalTwin, clock: VirtualClock) -> TactileCalibration:
    """Run the paper's calibration routine on the twin, the twin playing the operator with the weight."""
    twin.physics = False

    def operator(message: str):
        if message.startswith("Apply"):
            sensor = next(i for i, s in enumerate(twin.tactile.sensor_ids) if f"sensor {s} " in message)
            twin.tactile.apply_load(sensor, 1.0)
        else:
            twin.tactile.release()

    try:
        return calibrate(twin.tactile, clock, operator, rig="digital twin", progress=lambda _: None)
    finally:
        twin.tactile.release()
        twin.physics = True


def run_twin(policy, trials: list[Trial], setting: str, records_path: Path, logs: Path, identity: dict,
             progress: bool = True) -> dict[str, dict]:
    """Each trial through the twin's hardware path under ``setting``; records appended as they finish."""
    from tqdm import tqdm

    import torch

    sensors_fn, safety_fn = SETTINGS[setting]
    check_identity(records_path, dict(identity, twin_setting=setting))
    done = load_records(records_path)
    todo = [t for t in trials if t.key not in done]
    if not todo:
        return done
    # One torch thread, as the evaluator runs its policy: another thread count changes the network's
    # floating-point rounding, which alone can flip a marginal grasp.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    clock = VirtualClock()
    twin = DigitalTwin(clock, sensors_fn(), object_id=todo[0].object_id)
    try:
        rig = twin.rig()
        rig.connect()
        calibration = twin_calibration(twin, clock)
        observer = ObservationBuilder(rig.camera_calibration, calibration)
        loop = DeploymentLoop(rig, policy, observer, clock,
                              LoopConfig(safety=safety_fn(policy_timeout_s=TWIN_POLICY_TIMEOUT_S)))
        for trial in tqdm(todo, desc=f"twin ({setting})", disable=not progress):
            twin.reset(trial.object_id, trial.seed)
            log = logs / f"{setting}_{trial.object_id}_{trial.eval_seed}_{trial.index}.h5"
            if log.exists():
                log.unlink()  # an interrupted trial's partial log: its trial reruns from the start
            result = loop.run_trial(log, meta=dict(trial=trial.key, setting=setting), seed=trial.seed,
                                    policy_key=trial.policy_key)
            rec = dict(twin.outcome(), key=trial.key, object_id=trial.object_id, eval_seed=trial.eval_seed,
                       index=trial.index, seed=trial.seed, stop_reason=result.stop_reason, stop_detail=result.stop_detail,
                       rejected_ticks=result.rejected_ticks, limited_ticks=result.limited_ticks, log=log.name)
            append_records(records_path, [rec])
            done[trial.key] = rec
    finally:
        twin.close()
        torch.set_num_threads(threads)
    return done


def _first_divergence(log_a: Path, log_b: Path, tol: float = 1e-3) -> int | None:
    a, b = read_trial_log(log_a)["steps"]["action"], read_trial_log(log_b)["steps"]["action"]
    n = min(len(a), len(b))
    diff = np.abs(a[:n] - b[:n]).max(-1)
    over = np.flatnonzero(diff > tol)
    return int(over[0]) if len(over) else None


def consistency_check(policy, policy_spec: str, objects, per_object: int, out: Path,
                      settings=(*SETTINGS, "batch1", "jitter"),
                      workers: int = 2, progress: bool = True) -> dict:
    """Evaluator and twin on the first ``per_object`` trials of the first evaluation seed per object."""
    from unidex_bench.utils.provenance import provenance

    out = Path(out)
    # one trial-key secret for every path: a stochastic policy draws the same noise in each
    secret = trial_key_secret(out / "records" / "simulator.jsonl")
    trials = [Trial(o, EVAL_SEEDS[0], i, secret=secret) for o in objects for i in range(per_object)]
    identity = evaluation_identity(policy, policy_spec, objects)
    # full episodes: the twin runs all of its ticks, and its highest lift is compared with the simulator's
    t0 = time.time()
    sim = evaluate(policy, trials, out / "records" / "simulator.jsonl", workers=workers, progress=progress,
                   identity=identity, stop_when_decided=False)
    twins = {s: run_twin(policy, trials, s, out / "records" / f"twin_{s}.jsonl", out / "logs", identity, progress)
             for s in settings if s in SETTINGS}
    if "batch1" in settings:  # the evaluator again, one trial per policy call as on the twin
        twins["batch1"] = evaluate(policy, trials, out / "records" / "simulator_batch1.jsonl", workers=1,
                                   progress=progress, identity=identity, stop_when_decided=False)
    if "jitter" in settings:
        jittered = JitteredPoints(policy)
        twins["jitter"] = evaluate(jittered, trials, out / "records" / "simulator_jitter.jsonl", workers=workers,
                                   progress=progress, identity=evaluation_identity(jittered, policy_spec, objects),
                                   stop_when_decided=False)
    rows, summary = [], {}
    for s, recs in twins.items():
        differ = [t.key for t in trials if bool(recs[t.key]["success_once"]) != bool(sim[t.key]["success_once"])]
        summary[s] = dict(placements=len(trials), differ=len(differ), differing=differ,
                          twin_successes=sum(bool(recs[t.key]["success_once"]) for t in trials),
                          stops={r: sum(1 for t in trials if recs[t.key].get("stop_reason") == r)
                                 for r in sorted({recs[t.key].get("stop_reason") for t in trials} - {None})},
                          ticks_bounded=sum(recs[t.key].get("limited_ticks", 0) for t in trials),
                          ticks_rejected=sum(recs[t.key].get("rejected_ticks", 0) for t in trials))
    if "batch1" in twins:  # the like-for-like reference of the twin, which calls its policy one trial at a time
        b1 = twins["batch1"]
        for s in twins:
            if s in SETTINGS:
                differ = [t.key for t in trials if bool(twins[s][t.key]["success_once"]) != bool(b1[t.key]["success_once"])]
                summary[s].update(differ_from_batch1=len(differ), differing_from_batch1=differ)
    summary["simulator"] = dict(successes=sum(bool(sim[t.key]["success_once"]) for t in trials))
    for t in trials:
        row = dict(placement=t.key, simulator=bool(sim[t.key]["success_once"]),
                   simulator_max_lift_m=sim[t.key]["max_lift_m"])
        for s, recs in twins.items():
            r = recs[t.key]
            row[s] = bool(r["success_once"])
            row[f"{s}_max_lift_m"] = r["max_lift_m"]
            if r.get("stop_reason"):
                row[f"{s}_stop"] = r["stop_reason"]
        if "ideal" in twins:
            for s in twins:
                if s in SETTINGS and s != "ideal":
                    row[f"{s}_diverges_at_tick"] = _first_divergence(out / "logs" / twins["ideal"][t.key]["log"],
                                                                     out / "logs" / twins[s][t.key]["log"])
        rows.append(row)
    import pandas as pd

    table = pd.DataFrame(rows)
    atomic_write_text(out / "comparison.csv", table.to_csv(index=False))
    run = dict(policy=identity["policy"], objects=list(objects), per_object=per_object, eval_seed=EVAL_SEEDS[0],
               settings={s: (dict(sensors=SETTINGS[s][0]().to_dict(),
                                  safety=SETTINGS[s][1](policy_timeout_s=TWIN_POLICY_TIMEOUT_S).to_dict())
                             if s in SETTINGS else dict(simulator=True, workers=1) if s == "batch1"
                             else dict(simulator=True, camera_point_jitter_m=JITTER_M)) for s in settings},
               summary=summary, task=identity["task"], references=identity["references"], wall_s=round(time.time() - t0, 1),
               command=command_line(), **provenance())
    atomic_write_text(out / "run.json", json.dumps(run, indent=1, default=str))
    return dict(summary=summary, table=table, run=run)
