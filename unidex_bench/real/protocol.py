"""The hardware trial protocol (paper Sec. "Physical platform and policy execution", Table 1): ten trials
per object per policy on six seen and five unseen objects, placement and yaw randomized.

- A seeded placement schedule (object, xy offset, yaw) shared by the compared policies: placement i of
  an object has a seed, and the offset and yaw are what the simulated task draws for that seed
  (``placement_from_seed``), so the twin and the simulator can replay the very same placements.
- At each placement every policy runs once, in a blind, randomized order: the operator is told "run 1
  of 2", never which policy runs.
- The operator places the object as prompted, confirms the slow reset, and judges each run against the
  paper's criterion (lifted >= 20 cm and held >= 3 s), with the loop's logged lift estimate shown; a
  failed run gets a failure mode.
- Each run's record is appended (fsynced) as it finishes, with its HDF5 log beside it, so a session
  interrupted anywhere resumes at the first run not recorded; a session made for other policies,
  objects or schedule is refused.
- ``hardware_table``: the Table 1 layout (k/10 per object, seen and unseen sums, overall), Wilson
  intervals, and an exact paired test of the two policies on the shared placements.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from unidex_bench.evaluation.results import table_1
from unidex_bench.evaluation.stats import paired_exact_test, wilson_interval
from unidex_bench.objects.specs import get_spec
from unidex_bench.real.loop import DeploymentLoop, LoopConfig, StopSignal, TrialResult, reset_robot, task_space_ik
from unidex_bench.real.table1 import TABLE1_SEEN, TABLE1_UNSEEN, TRIALS_PER_OBJECT  # noqa: F401 (re-exported)
from unidex_bench.runs.identity import hardware_session_identity
from unidex_bench.runs.records import append_records, check_identity, load_records
from unidex_bench.tasks.grasp_lift import placement_from_seed

# Placement seeds: above the training range (< 10^6) and outside the evaluation seeds' blocks.
HARDWARE_SEED_BASE = 600_000_000
FAILURE_MODES = ("no_contact", "slip", "drop", "collision", "stop", "timeout")


@dataclass(frozen=True)
class Placement:
    object_id: str
    index: int
    seed: int
    dx: float
    dy: float
    yaw: float  # rad
    order: tuple  # the policies' labels in the order they run here

    @property
    def key(self) -> str:
        return f"{self.object_id}/{self.index}"

    def describe(self) -> str:
        """The operator's instruction. The marked centre is the task's nominal object position, in the
        robot base frame; yaw is about the vertical from the object's reference orientation."""
        cx, cy = nominal_position_in_base()
        return (f"{self.object_id} #{self.index}: {100 * self.dx:+.1f} cm x, {100 * self.dy:+.1f} cm y from the "
                f"marked centre ({cx:.3f} m, {cy:.3f} m in the robot base frame), yaw {math.degrees(self.yaw):+.1f} deg")


def nominal_position_in_base() -> tuple[float, float]:
    from unidex_bench.tasks.grasp_lift import NOMINAL_OBJECT_XY
    from unidex_bench.tasks.robot_table_scene import ROBOT_BASE_POSE

    return NOMINAL_OBJECT_XY[0] - float(ROBOT_BASE_POSE.p[0]), NOMINAL_OBJECT_XY[1] - float(ROBOT_BASE_POSE.p[1])


def placement_schedule(objects, trials: int, labels, schedule_seed: int = 0) -> list[Placement]:
    """Per object ``trials`` placements; every placement runs every policy, in a seeded random order."""
    if not 1 <= trials <= 100:
        raise ValueError(f"trials per object must be 1..100, got {trials}")
    if len(objects) > 100:
        raise ValueError("at most 100 objects in one schedule")
    if not 0 <= schedule_seed < 1000:
        raise ValueError(f"the schedule seed must be in 0..999, got {schedule_seed}")
    for o in objects:
        get_spec(o)  # unknown ids fail here, with the valid ones named
    out = []
    for oi, obj in enumerate(objects):
        for i in range(trials):
            seed = HARDWARE_SEED_BASE + schedule_seed * 10_000 + oi * 100 + i
            dx, dy, yaw = placement_from_seed(seed)
            order = tuple(np.random.default_rng([seed, 17]).permutation(sorted(labels)).tolist())
            out.append(Placement(obj, i, seed, dx, dy, yaw, order))
    return out


class TerminalOperator:
    """The person at the robot, through the terminal."""

    def __init__(self, input_fn=input, print_fn=print):
        self.input, self.print = input_fn, print_fn

    def info(self, message: str) -> None:
        self.print(message)

    def confirm(self, question: str) -> bool:
        return self.input(question).strip().lower() in ("y", "yes")

    def place(self, placement: Placement, run: int, runs: int) -> None:
        self.input(f"[run {run} of {runs} at this placement] Place {placement.describe()}; press Enter when done ")

    def judge(self, placement: Placement, result: TrialResult) -> dict:
        # the stop's reason only, never its detail: a policy's error text could tell which policy ran
        self.print(f"the loop ran {result.steps} ticks" + (f", stopped: {result.stop_reason}" if result.stop_reason else "")
                   + f"; lift estimate {100 * result.max_lift_estimate_m:.1f} cm")
        late = result.extras.get("watchdog_late_polls", 0)
        if late:
            self.print(f"warning: the velocity watchdog polled late {late} times (longest gap "
                       f"{result.extras.get('watchdog_max_gap_ms')} ms): see the drivers' checklist")
        success = self.confirm("Lifted >= 20 cm and held >= 3 s? [y/N] ")
        failure = None
        if not success:
            options = ", ".join(f"{i + 1}={m}" for i, m in enumerate(FAILURE_MODES))
            while failure is None:
                answer = self.input(f"Failure mode ({options}): ").strip()
                if answer.isdigit() and 1 <= int(answer) <= len(FAILURE_MODES):
                    failure = FAILURE_MODES[int(answer) - 1]
                elif answer in FAILURE_MODES:
                    failure = answer
        note = self.input("Note (optional): ").strip()
        return dict(success=success, failure=failure, note=note)


class TwinOperator:
    """The operator of the digital twin: places the object by resetting the twin at the placement's seed
    and judges a run by the evaluator's success rule on the object's pose."""

    def __init__(self, twin, confirm_resets: bool = True):
        self.twin, self.confirm_resets = twin, confirm_resets
        self.messages: list[str] = []

    def info(self, message: str) -> None:
        self.messages.append(message)

    def confirm(self, question: str) -> bool:
        self.messages.append(question)
        return self.confirm_resets

    def place(self, placement: Placement, run: int, runs: int) -> None:
        self.twin.reset(placement.object_id, placement.seed)

    def judge(self, placement: Placement, result: TrialResult) -> dict:
        outcome = self.twin.outcome()
        failure = None
        if not outcome["success_once"]:
            failure = twin_failure_mode(outcome["failure"], result.stop_reason)
        return dict(success=bool(outcome["success_once"]), failure=failure, note="", twin=outcome)


def twin_failure_mode(sim_failure: str | None, stop_reason: str | None) -> str:
    """The hardware failure mode of a failed twin run, from the evaluator's failure mode."""
    if stop_reason is not None:
        return "stop"
    return {"never_touched": "no_contact", "touched_not_lifted": "slip", "lifted_below_0.20m": "slip",
            "dropped_before_3s": "drop"}.get(sim_failure, "timeout")


def _log_path(folder: Path, placement: Placement, run: int) -> Path:
    # named by the run's place in the order, not the policy: the operator sees these files
    stem = f"{placement.object_id}_{placement.index:02d}_run{run}"
    path, attempt = folder / f"{stem}.h5", 1
    while path.exists():  # an interrupted attempt keeps its log; the rerun gets a new one
        attempt += 1
        path = folder / f"{stem}.attempt{attempt}.h5"
    return path


class HardwareSession:
    """One session of the protocol in ``out``: ``records.jsonl`` (+ its identity, ``hardware_session_identity``)
    and ``logs/*.h5``."""

    def __init__(self, out: Path, policies: dict, rig, clock, observer, operator, schedule: list[Placement],
                 start_q: tuple, loop_config: LoopConfig = LoopConfig(), identity: dict | None = None, stop=None):
        self.out, self.policies, self.rig, self.clock = Path(out), dict(policies), rig, clock
        self.observer, self.operator, self.schedule = observer, operator, schedule
        self.start_arm_q, self.start_hand_q = (np.asarray(q, dtype=float) for q in start_q)
        self.loop_config = loop_config
        self.records_path = self.out / "records.jsonl"
        # the command builds it with what it knows of the rig; a bare session names its policies, schedule, loop
        self.identity = identity or hardware_session_identity(self.policies, schedule, loop_config.to_dict())
        # one stop signal and one IK for the session: the operator's stop reaches whichever policy is running
        stop = stop or StopSignal()
        ik = task_space_ik(observer.kinematics)
        self.loops = {k: DeploymentLoop(rig, p, observer, clock, loop_config, stop=stop, ik=ik)
                      for k, p in self.policies.items()}

    def run(self, progress: bool = True) -> dict[str, dict]:
        from tqdm import tqdm

        self.out.mkdir(parents=True, exist_ok=True)
        check_identity(self.records_path, self.identity)
        done = load_records(self.records_path)
        runs = [(p, i, label) for p in self.schedule for i, label in enumerate(p.order)]
        bar = tqdm(total=len(runs), initial=sum(f"{p.key}/{lab}" in done for p, _, lab in runs), desc="hardware trials",
                   disable=not progress)
        try:
            for placement, i, label in runs:
                key = f"{placement.key}/{label}"
                if key in done:
                    continue
                if not reset_robot(self.rig, self.start_arm_q, self.start_hand_q, self.operator.confirm):
                    self.operator.info("reset declined: the session stops here and resumes at this run")
                    break
                self.operator.place(placement, i + 1, len(placement.order))
                log = _log_path(self.out / "logs", placement, i + 1)
                started = time.time()
                result = self.loops[label].run_trial(log, meta=dict(placement=placement.__dict__, key=key), seed=placement.seed)
                judged = self.operator.judge(placement, result)
                record = dict(
                    key=key, object_id=placement.object_id, index=placement.index, seed=placement.seed,
                    dx_m=round(placement.dx, 4), dy_m=round(placement.dy, 4), yaw_deg=round(math.degrees(placement.yaw), 2),
                    policy=label, run_in_placement=i + 1, success=bool(judged["success"]), failure=judged["failure"],
                    note=judged.get("note", ""), lift_estimate_m=round(result.max_lift_estimate_m, 4),
                    stop_reason=result.stop_reason, stop_detail=result.stop_detail, steps=result.steps,
                    rejected_ticks=result.rejected_ticks, limited_ticks=result.limited_ticks,
                    watchdog_late_polls=result.extras.get("watchdog_late_polls"),
                    watchdog_max_gap_ms=result.extras.get("watchdog_max_gap_ms"),
                    log=str(log.relative_to(self.out)), started=started)
                if "twin" in judged:
                    record["twin"] = judged["twin"]
                append_records(self.records_path, [record])
                done[key] = record
                bar.update()
        finally:
            bar.close()
        return done


def hardware_table(records, labels=None, seen=TABLE1_SEEN) -> dict:
    """Table 1 from records: the layout table, per-row Wilson intervals and the paired test."""
    records = list(records.values()) if isinstance(records, dict) else list(records)
    if not records:
        raise ValueError("no hardware records yet: run `unidex-bench hardware trial` first")
    labels = list(labels) if labels else sorted({r["policy"] for r in records})
    objects = list(dict.fromkeys(r["object_id"] for r in records))
    counts = {lab: {o: (0, 0) for o in objects} for lab in labels}
    for r in records:
        if r["policy"] in counts:
            k, n = counts[r["policy"]][r["object_id"]]
            counts[r["policy"]][r["object_id"]] = (k + bool(r["success"]), n + 1)
    layout = None
    if len(labels) == 2:
        layout = table_1(counts[labels[0]], counts[labels[1]], names=tuple(labels), seen=set(seen))
    rows = []
    groups = [("Seen", [o for o in objects if o in seen]), ("Unseen", [o for o in objects if o not in seen]),
              ("Overall", objects)]
    for name, members in [(o, [o]) for o in objects] + groups:
        if not members:
            continue
        row = {"Row": name}
        for lab in labels:
            k = sum(counts[lab][o][0] for o in members)
            n = sum(counts[lab][o][1] for o in members)
            lo, hi = wilson_interval(k, n)
            row[lab] = f"{k}/{n}"
            row[f"{lab} %"] = round(100 * k / n, 1) if n else float("nan")
            row[f"{lab} 95% CI"] = f"[{100 * lo:.1f}, {100 * hi:.1f}]"
        rows.append(row)
    paired = None
    if len(labels) == 2:
        by_placement: dict[str, dict] = {}
        for r in records:
            by_placement.setdefault(f"{r['object_id']}/{r['index']}", {})[r["policy"]] = bool(r["success"])
        pairs = [v for v in by_placement.values() if all(lab in v for lab in labels)]
        only_a = sum(v[labels[0]] and not v[labels[1]] for v in pairs)
        only_b = sum(v[labels[1]] and not v[labels[0]] for v in pairs)
        paired = dict(pairs=len(pairs), both=sum(v[labels[0]] and v[labels[1]] for v in pairs),
                      neither=sum(not v[labels[0]] and not v[labels[1]] for v in pairs),
                      only={labels[0]: only_a, labels[1]: only_b}, p_value=paired_exact_test(only_a, only_b),
                      test="two-sided exact McNemar (binomial on the discordant placements)")
    failures = {lab: {m: sum(1 for r in records if r["policy"] == lab and r.get("failure") == m) for m in FAILURE_MODES}
                for lab in labels}
    return dict(layout=layout, intervals=pd.DataFrame(rows), paired=paired, failures=failures, labels=labels)


def write_hardware_table(table: dict, stem: Path) -> list[Path]:
    """``stem``.md (layout, intervals, paired test, failure modes), .csv (intervals) and .json (the lot)."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    parts = ["# Hardware trials (Table 1 layout)\n"]
    if table["layout"] is not None:
        parts.append(table["layout"].to_markdown(index=False) + "\n")
    parts.append("## Success with Wilson 95% intervals\n\n" + table["intervals"].to_markdown(index=False) + "\n")
    if table["paired"]:
        p = table["paired"]
        a, b = table["labels"]
        parts.append(f"## Paired comparison on {p['pairs']} shared placements\n\nboth succeeded {p['both']}, neither "
                     f"{p['neither']}, only {a} {p['only'][a]}, only {b} {p['only'][b]}; {p['test']}: "
                     f"p = {p['p_value']:.4f}\n")
    parts.append("## Failure modes\n\n" + pd.DataFrame(table["failures"]).to_markdown() + "\n")
    md, csv, js = stem.with_suffix(".md"), stem.with_suffix(".csv"), stem.with_suffix(".json")
    from unidex_bench.paths import atomic_write_text

    atomic_write_text(md, "\n".join(parts))
    atomic_write_text(csv, table["intervals"].to_csv(index=False))
    atomic_write_text(js, json.dumps(dict(intervals=table["intervals"].to_dict(orient="records"), paired=table["paired"],
                                          failures=table["failures"], labels=table["labels"]), indent=1))
    return [md, csv, js]
