"""What a submission can and cannot learn about its trials: policies get random keys, never trial seeds;
a private seed set's trials cannot be looked up beforehand; `verify` re-runs published trials.

The cheaters here are entry-point policies (Python objects in the evaluator's process), the strongest
kind of submission short of reading the evaluator's memory, which no in-process policy can be kept from."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from unidex_bench.evaluation.policy import ReferenceReplayPolicy
from unidex_bench.evaluation.protocol import (
    EVAL_SEEDS, MAX_SEED, PUBLIC_SEED_BLOCKS, TRAIN_SEED_LIMIT, private_seed_set_id, private_trials, trial_key, trials,
)
from unidex_bench.evaluation.runner import evaluate
from unidex_bench.evaluation.submission import prepare_policy
from unidex_bench.runs.records import load_records, read_trial_key_secret

OBJ = "005_tomato_soup_can"
# a published specialist (the float16 copy the checkout keeps of it; its float32 weights are in git history)
TEACHER = "leaderboards/task_versions/specialists/float16/checkpoints/specialist_005_tomato_soup_can_v4"


def test_private_seed_sets_are_drawn_from_the_secret_outside_every_public_block():
    from unidex_bench.real.protocol import HARDWARE_SEED_BASE

    secret = b"an organizer's secret, 32 bytes."
    a = private_trials([OBJ, "025_mug"], secret, 200)
    assert [t.seed for t in a] == [t.seed for t in private_trials([OBJ, "025_mug"], secret, 200)]  # reproducible
    assert not {t.seed for t in a} & {t.seed for t in private_trials([OBJ, "025_mug"], secret + b"!", 200)}
    assert len({t.seed for t in a}) == 400
    assert all(TRAIN_SEED_LIMIT <= t.seed <= MAX_SEED for t in a)
    assert not any(low <= t.seed < high for t in a for low, high in PUBLIC_SEED_BLOCKS)
    assert any(low <= HARDWARE_SEED_BASE < high for low, high in PUBLIC_SEED_BLOCKS)  # the robot's seeds are public
    assert all(t.key == f"{t.object_id}/private/{t.index}" for t in a)
    assert private_seed_set_id(secret).startswith("private:") and secret.hex() not in private_seed_set_id(secret)


class FirstObservationCheater(ReferenceReplayPolicy):
    """Looks its trial up by the first observation in a table made offline by running a specialist on the
    public trials, and replays the specialist's actions there; on a trial it does not know it falls back to
    the zero residual (reference replay)."""

    name = "first_observation_cheater"

    def __init__(self, table=None):
        self.table = {} if table is None else table
        self.teacher = None  # set while the table is made
        self.received = []  # what every reset got: a seed-keyed cheater's first step

    def reset(self, num_envs, keys=None):
        super().reset(num_envs, keys)
        assert num_envs == 1
        self.received += list(keys)
        self.plan, self.t, self.recording = None, 0, None

    def act(self, obs):
        if self.t == 0:
            trial = hashlib.sha256(np.asarray(obs).tobytes()).hexdigest()
            if self.teacher is not None:
                self.recording = self.table.setdefault(trial, [])
            else:
                self.plan = self.table.get(trial)
        if self.teacher is not None:
            action = self.teacher.act(obs)
            self.recording.append(action)
        elif self.plan is not None and self.t < len(self.plan):
            action = self.plan[self.t]
        else:
            action = super().act(obs)
        self.t += 1
        return action


class _Recorder(FirstObservationCheater):
    def __init__(self, teacher, table):
        super().__init__(table)
        self.teacher = teacher

    def reset(self, num_envs, keys=None):
        super().reset(num_envs, keys)
        self.teacher.reset(num_envs, keys)


def _lifts(records, ts):
    return [(bool(records[t.key]["success_once"]), records[t.key]["max_lift_m"]) for t in ts]


def test_policies_get_keys_not_seeds_and_a_first_observation_cheater_scores_like_replay_on_a_private_set(tmp_path):
    public = trials([OBJ], 1, 2)
    refs = "synthesized-v3"
    table: dict = {}
    # the offline pass (the published seeds and the open-source task): the specialist plays, its actions are kept
    recorder = _Recorder(prepare_policy(TEACHER), table)
    teacher_recs = evaluate(recorder, public, tmp_path / "offline.jsonl", workers=1, progress=False, references=refs)
    assert len(table) == 2
    cheater = FirstObservationCheater(table)
    on_public = evaluate(cheater, public, tmp_path / "public.jsonl", workers=1, progress=False, references=refs)
    assert _lifts(on_public, public) == _lifts(teacher_recs, public)  # trial for trial: the specialist's outcomes

    # what reset received: neither these trials' seeds nor any published seed, and another run's keys are
    # others (each run's own secret, kept beside its records), so a table of keys is no use in the next run
    seeds = {t.seed for t in public}
    published = {s * 1000 + i for s in EVAL_SEEDS for i in range(1000)}
    assert len(set(recorder.received)) == 2 and not set(recorder.received) & (seeds | published)
    secret = read_trial_key_secret(tmp_path / "offline.jsonl")
    assert sorted(recorder.received) == sorted(trial_key(secret, s) for s in seeds)
    assert not set(cheater.received) & set(recorder.received)
    assert sorted(r["seed"] for r in load_records(tmp_path / "offline.jsonl").values()) == sorted(seeds)  # public
    from unidex_bench.tasks.grasp_lift import placement_from_seed

    for r in load_records(tmp_path / "offline.jsonl").values():  # with the placement each seed draws, for binning
        assert [r["placement"][k] for k in ("dx_m", "dy_m", "yaw_rad")] == pytest.approx(placement_from_seed(r["seed"]), abs=1e-5)

    secret = b"the organizer's private secret.."
    private = private_trials([OBJ], secret, 1)
    cheated = evaluate(cheater, private, tmp_path / "private.jsonl", workers=1, progress=False, references=refs)
    replay = evaluate(ReferenceReplayPolicy(), private, tmp_path / "replay.jsonl", workers=1, progress=False,
                      references=refs)
    assert _lifts(cheated, private) == _lifts(replay, private)  # its table is no use: it scores as replay does
    # a private set's records name their trials by digests: no seed is written anywhere
    text = (tmp_path / "private.jsonl").read_text()
    assert all("seed" not in r and "placement" not in r and len(r["seed_digest"]) == 32
               for r in load_records(tmp_path / "private.jsonl").values())
    assert not any(str(t.seed) in text for t in private)


def test_verify_re_runs_a_published_run_and_names_a_record_that_differs(tmp_path, capsys, monkeypatch):
    from unidex_bench.cli import main
    from unidex_bench.evaluation import verify
    from unidex_bench.evaluation.run import run_evaluation
    from unidex_bench.evaluation.verify import VerificationError, verify_run

    board = tmp_path / "board"
    run_evaluation("reference_replay", [OBJ], 1, 2, 1, board, run="replay", quiet=True)
    run_file = board / "runs" / "replay.json"
    report = verify_run(run_file, trials=2, workers=1, progress=False)
    assert report["ok"] and report["mode"].startswith("exact") and all(r["match"] for r in report["trials"])

    records = board / "records" / "replay.jsonl"
    rows = [json.loads(line) for line in records.read_text().splitlines()]
    rows[0]["success_once"] = not rows[0]["success_once"]  # a record that does not follow from the run
    records.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main(["verify", str(run_file), "--trials", "2", "--workers", "1"]) == 1
    out = capsys.readouterr().out
    assert "NOT VERIFIED" in out and f"{rows[0]['key']}" in out.split("DIFFERS")[0].splitlines()[-1]
    # on another CPU model a flip of a marginal trial is allowed, a shift of the rate is not
    monkeypatch.setattr(verify, "cpu_model", lambda: "another CPU")
    report = verify_run(run_file, trials=2, workers=1, progress=False)
    assert report["ok"] and report["mode"].startswith("flips: this CPU (another CPU)") and "1 of 2 flip" in report["mode"]
    # at K = 10: three flips pass at the measured 10% rounding rate, four do not (10/10 -> 5/10 cannot pass)
    assert verify.flips_p(3, 10) >= verify.VERIFY_ALPHA > verify.flips_p(4, 10) > verify.flips_p(5, 10)

    result = json.loads(run_file.read_text())
    result["policy"]["spec"] = "outputs/nowhere/checkpoint"
    run_file.write_text(json.dumps(result))
    with pytest.raises(VerificationError, match="not in this checkout"):
        verify_run(run_file, trials=1, workers=1, progress=False)


def _git(root, *args):
    import subprocess

    subprocess.run(["git", "-C", str(root), *args], check=True, capture_output=True)


def _mlp_checkpoint(folder, seed=0, **extra):
    import torch

    from unidex_bench.evaluation.submission import MLPPolicy, save_checkpoint

    torch.manual_seed(seed)
    ckpt = save_checkpoint(MLPPolicy(obs_dim=1, action_dim=18, hidden=(2,)), folder, obs_dim=1, action_dim=18,
                           hidden=[2], **extra)
    return ckpt, json.loads((ckpt / "config.json").read_text())["weights_sha256"]


@pytest.fixture
def repo(tmp_path):
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "config", "user.email", "t@example.com")
    _git(tmp_path, "config", "user.name", "t")
    return tmp_path


def test_the_artifact_store_finds_weights_by_sha256_in_the_checkout_history_or_a_float16_copy(repo):
    from unidex_bench.evaluation.submission import load_checkpoint
    from unidex_bench.utils.artifact_store import (HISTORY, copy_with_pruned, history_entries, locate, prune,
                                                   restorable)

    kept, kept_sha = _mlp_checkpoint(repo / "leaderboards" / "kept", seed=0)
    pruned, pruned_sha = _mlp_checkpoint(repo / "leaderboards" / "archive" / "pruned", seed=1)
    gone, only_half_sha = _mlp_checkpoint(repo / "outputs" / "gone", seed=2)
    import shutil

    shutil.rmtree(gone)
    _mlp_checkpoint(repo / "leaderboards" / "half", seed=3, float16_of=only_half_sha)
    _git(repo, "add", "leaderboards")
    _git(repo, "commit", "-qm", "checkpoints")
    [entry] = prune([pruned], "test", repo)
    assert not (pruned / "model.safetensors").exists() and (pruned / "config.json").is_file()
    assert history_entries(repo)[pruned_sha]["path"] == entry["path"] and (repo / HISTORY).is_file()

    # a row that recorded another machine's path finds its weights by sha256 where the checkout keeps them
    found = locate("/elsewhere/outputs/x", kept_sha, repo)
    assert found.exact and found.folder == repo / "leaderboards" / "kept"
    # pruned weights come back byte for byte from history, into outputs/artifacts/
    found = locate(str(pruned), pruned_sha, repo, restore=True)
    assert found.exact and "git history" in found.how and (found.folder / "model.safetensors").is_file()
    assert found.folder.is_relative_to(repo / "outputs" / "artifacts")
    # weights kept only as a float16 copy re-check a row as a rate, never as the same bytes
    found = locate("outputs/gone", only_half_sha, repo)
    assert not found.exact and found.folder == repo / "leaderboards" / "half"
    assert locate("outputs/nowhere", "0" * 64, repo) is None
    # a pipeline restoring an archived folder gets its pruned weights back
    assert restorable(pruned.parent, repo)
    copy_with_pruned(pruned.parent, repo / "outputs" / "restored", lambda a, b: shutil.copytree(a, b), repo)
    assert load_checkpoint(repo / "outputs" / "restored" / "pruned").checkpoint_sha256 == pruned_sha
    # a manifest may name the weights file itself: pruned, it is still restorable, byte for byte
    weights = pruned / "model.safetensors"
    assert not weights.exists() and restorable(weights, repo)
    copy_with_pruned(weights, repo / "outputs" / "file" / "model.safetensors", shutil.copy2, repo)
    from unidex_bench.paths import file_sha256

    assert file_sha256(repo / "outputs" / "file" / "model.safetensors") == pruned_sha
    # the restored config is the one committed beside those weights, not what the folder holds now
    committed = (pruned / "config.json").read_text()
    (pruned / "config.json").write_text(json.dumps(dict(json.loads(committed), weights_sha256="e" * 64)))
    shutil.rmtree(repo / "outputs" / "artifacts")
    found = locate(str(pruned), pruned_sha, repo, restore=True)
    assert (found.folder / "config.json").read_text() == committed
    # a clone without that commit (shallow) cannot restore: restorable says so, the loader names the fix
    book = json.loads((repo / HISTORY).read_text())
    book["pruned"][0]["commit"] = "f" * 40
    (repo / HISTORY).write_text(json.dumps(book))
    assert not restorable(pruned.parent, repo)


def test_a_pruned_checkpoint_loads_from_history_and_the_checkout_is_within_its_budget(capsys):
    from unidex_bench.cli import main
    from unidex_bench.evaluation.submission import load_checkpoint
    from unidex_bench.utils.artifact_store import REPO_ROOT, budget_mb, history_entries, in_history
    import datetime as dt

    # the reproduction's soup-can specialist, pruned to the budget: a documented command still loads it
    entry = next(e for e in history_entries().values() if e["path"].endswith("specialists/005_tomato_soup_can/model.safetensors"))
    if in_history(entry):  # a full clone; a shallow one holds only the float16 copy
        policy = load_checkpoint(REPO_ROOT / Path(entry["path"]).parent)
        assert policy.checkpoint_sha256 == entry["sha256"]
    assert budget_mb(dt.date(2026, 12, 24)) == 60 and budget_mb(dt.date(2027, 12, 12)) == 120
    assert main(["artifacts", "--check"]) == 0, capsys.readouterr().out


def test_the_artifact_inventory_says_which_rows_can_be_re_run(repo):
    from unidex_bench.leaderboards.artifacts import inventory, write_inventory

    tmp_path = repo
    runs = tmp_path / "leaderboards" / "board" / "runs"
    runs.mkdir(parents=True)
    ckpt, sha = _mlp_checkpoint(tmp_path / "ckpt")
    manifest = tmp_path / "leaderboards" / "pipe" / "manifests" / "baselines" / "job.json"
    manifest.parent.mkdir(parents=True)
    manifest.write_text(json.dumps(dict(stage="baselines", job="job", key="k", inputs=dict(dataset="d1"),
                                        outputs=dict(checkpoint_sha256="1" * 64), code=dict(code_commit="c" * 40))))
    _git(tmp_path, "add", "ckpt")
    _git(tmp_path, "commit", "-qm", "ckpt")
    rows = {"replay": dict(name="reference_replay", spec="reference_replay"),
            "stored": dict(name="mlp", spec="ckpt", checkpoint_sha256=sha),
            "changed": dict(name="mlp", spec="ckpt", checkpoint_sha256="0" * 64),
            "moved": dict(name="mlp", spec="outputs/x", checkpoint_sha256=sha),
            "trained": dict(name="mlp", spec="outputs/y", checkpoint_sha256="1" * 64)}
    for run, policy in rows.items():
        (runs / f"{run}.json").write_text(json.dumps(dict(run=run, policy=policy, config=dict(protocol=dict(version=3)))))
    found = {r["run"]: r for r in inventory(tmp_path)}
    assert {k: r["status"] for k, r in found.items()} == {
        "replay": "built-in", "stored": "in the checkout", "changed": "missing", "moved": "in the checkout",
        "trained": "regenerable"}
    assert "manifests/baselines/job.json" in found["trained"]["recipe"] and "d1" in found["trained"]["recipe"]
    text = write_inventory(tmp_path / "ARTIFACTS.md", tmp_path).read_text()
    assert "in the checkout 2" in text and "within the budget" in text


def test_the_front_page_lists_every_board_and_puts_private_runs_first(tmp_path):
    from unidex_bench.leaderboards.front_page import in_front, is_front, write_front_page
    from unidex_bench.paths import REPO_ROOT

    def run(board, name, seed_set, successes, task_version=4):
        folder = tmp_path / "leaderboards" / board
        (folder / "runs").mkdir(parents=True, exist_ok=True)
        per_object = [dict(object_id=OBJ, successes=successes, trials=10)]
        (folder / "runs" / f"{name}.json").write_text(json.dumps(dict(
            run=name, policy=dict(name="reference_replay", spec="reference_replay"), per_object=per_object,
            groups=dict(overall=successes / 10), config=dict(seeds=1, trials_per_seed=10, task=dict(version=task_version),
                                                            protocol=dict(version=3, seed_set=seed_set)))))
        return folder

    (run("zoo", "public_row", "public", 7) / "HOW.md").write_text("# The zoo's board\n")
    run("organizer", "private_row", "private:0123abcd", 4)
    run("reproduction/cpu/archive/files/evaluation", "archived_copy", "public", 1)
    run("task_versions", "replay_v3", "public", 5, task_version=3)
    (tmp_path / "leaderboards" / "bins").mkdir()
    (tmp_path / "leaderboards" / "bins" / "HOW.md").write_text("# Success by placement\n")
    text = write_front_page(tmp_path).read_text()
    assert "- `bins`: Success by placement" in text and "- `zoo`" not in text  # a measurement, not a board
    trusted, public = text.split("## Every published run")
    public, history = public.split("## History: runs on earlier task versions")
    assert "replay_v3" in history and "replay_v3" not in public and "public_row" not in history
    assert "private_row" in trusted and "public_row" not in trusted and "None yet" not in trusted
    assert "### `zoo`: The zoo's board" in public and "70" in public and "[39.7, 89.2]" in public
    assert "archived_copy" not in text  # the reproduction archive's copies are not published rows
    assert is_front(REPO_ROOT / "leaderboards") and not is_front(tmp_path / "leaderboards")
    # publishing into a board of the repository's leaderboards/ rebuilds the index and the front page
    assert in_front(REPO_ROOT / "leaderboards" / "zoo_v4") and not in_front(tmp_path / "leaderboards" / "zoo")
    assert not in_front(REPO_ROOT / "leaderboards")
    index = json.loads((tmp_path / "leaderboards" / "index.json").read_text())
    assert {r["run"] for r in index["runs"]} == {"public_row", "private_row", "replay_v3"}
