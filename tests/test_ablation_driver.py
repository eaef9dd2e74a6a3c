"""scripts/ppo_ablations.py: it runs the plan's arms, refuses changed training code, and compares kept runs
as the plan says (no simulation: kept runs are written here in the trainer's and select's formats)."""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def driver():
    spec = importlib.util.spec_from_file_location("ppo_ablations", ROOT / "scripts" / "ppo_ablations.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_driver_runs_the_plans_arms_with_the_plans_flags(driver):
    plan = (ROOT / driver.KEPT / "PLAN.md").read_text()
    base = re.search(r'base="(.*?)"', plan, re.S).group(1).replace("\\\n", " ")
    assert shlex.split(base) == list(driver.BASE)
    loop = re.search(r"for arm in (.*?); do", plan, re.S).group(1).replace("\\\n", " ")
    arms = {}
    for word in shlex.split(loop):
        name, _, flags = word.partition(":")
        arms[name] = tuple(shlex.split(flags))
    assert arms.keys() == driver.ARMS.keys()
    assert all(arms[a] == driver.ARMS[a] for a in arms if driver.ARMS[a] is not None)
    assert driver.ARMS["adaptive_kl"] is None and driver.ARMS["control"] == ()
    assert re.search(r"for object in (.*?); do", plan).group(1).split() == list(driver.OBJECTS)
    assert [int(s) for s in re.search(r"for seed in (.*?); do", plan).group(1).split()] == list(driver.SEEDS)
    assert driver.plan()[0] == (driver.OBJECTS[0], 0, "control")  # the adaptive arm's target comes first


def test_the_training_source_hash_follows_training_code_only(driver):
    from unidex_bench.utils.provenance import source_sha256

    modules = driver.training_modules()
    assert {"unidex_bench.specialists.ppo", "unidex_bench.specialists.rollouts", "unidex_bench.tasks.grasp_lift",
            "unidex_bench.evaluation.select", "unidex_bench.evaluation.runner", "unidex_bench.registration"} <= set(modules)
    assert not [m for m in modules if m in ("unidex_bench.evaluation.stats", "unidex_bench.evaluation.compare")
                or m.startswith(("unidex_bench.leaderboards", "unidex_bench.baselines", "unidex_bench.cli"))]
    assert driver.training_source_sha256() == source_sha256(*modules)


def _kept_run(root: Path, arm: str, successes: list[bool], last: int, best: int, rates: list[float], episodes: int):
    run = root / "021_bleach_cleanser" / f"{arm}_seed0"
    records = run / "selection" / "records"
    records.mkdir(parents=True)
    records.joinpath("last.jsonl").write_text("".join(
        json.dumps(dict(key=f"021_bleach_cleanser/700/{i}", success_once=ok)) + "\n" for i, ok in enumerate(successes)))
    selection = dict(chosen="update_0025", trials_per_object=len(successes), reference_replay=dict(successes=5),
                     checkpoints=[dict(checkpoint="update_0025", successes=best), dict(checkpoint="last", successes=last)])
    (run / "selection" / "selection.json").write_text(json.dumps(selection))
    scalars = run / "logs" / "scalars"
    scalars.mkdir(parents=True)
    for name, values in (("success_rate", rates), ("episodes", [episodes] * len(rates)),
                         ("frames", [200 * episodes * (u + 1) for u in range(len(rates))]),
                         ("wall_s", [60.0 * (u + 1) for u in range(len(rates))])):
        scalars.joinpath(f"{name}.csv").write_text("".join(f"{u + 1},{v}\n" for u, v in enumerate(values)))


def test_the_report_compares_each_arm_with_the_control_on_the_same_trials(driver, tmp_path, monkeypatch):
    monkeypatch.setattr(driver, "REPO", tmp_path)
    kept = tmp_path / driver.KEPT
    control = [True] * 6 + [False] * 4
    arm = [True] * 4 + [False] * 2 + [True] * 3 + [False]  # loses trials 4-5, wins trials 6-8
    _kept_run(kept, "control", control, last=6, best=7, rates=[0.5] * 60, episodes=8)
    _kept_run(kept, "gamma_0.95", arm, last=7, best=7, rates=[0.25] * 30 + [0.75] * 30, episodes=8)
    table = driver.report_table()
    row = next(line for line in table.splitlines() if line.startswith("| gamma_0.95 "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "0 (1 of 2)" and cells[2] == "7/10" and cells[3] == "+0"
    assert cells[5] == "0.25 -> 0.75"  # the first and last 48,000 transitions: 30 updates of 1,600
    assert cells[6].startswith("+0.100 [") and "(10 pairs, seeds 0)" in cells[6]
    assert float(cells[7]) == pytest.approx(1.0)  # 3 trials won against 2 lost: the exact test's p is 1
    control_row = next(line for line in table.splitlines() if line.startswith("| control "))
    assert "6/10" in control_row and "+1" in control_row
    assert "| rollout_2400 | 0 of 2 | to run |" in table
    # each training source with its runs; a later one with the reason the ledger gives for it
    driver.write_ledger(dict(runs={
        "o/control_seed0": dict(training_source="aaaa", commit="1" * 40, finished="2026-01-01T00:00:00", flags=[]),
        "o/gamma_0.95_seed0": dict(training_source="bbbb", commit="2" * 40, finished="2026-01-02T00:00:00", flags=[],
                                   code_change="the workers fork"),
        "o/adam_eps_1e-5_seed0": dict(training_source="bbbb", commit="3" * 40, finished="2026-01-03T00:00:00", flags=[],
                                      code_change="the workers fork; the same source as gamma_0.95_seed0")}))
    sources = driver.report_table().split("## Training source")[1]
    assert "| aaaa | o/control_seed0 (1111111) | - |" in sources
    assert ("| bbbb | o/gamma_0.95_seed0 (2222222), o/adam_eps_1e-5_seed0 (3333333) | the workers fork "
            "(1 later run(s) of this source restate it in other words) |") in sources
