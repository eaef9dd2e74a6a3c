"""Results integrity: every published trial seed is valid, a simulation error fails only its own trial,
records are keyed by what made them, run files carry their provenance, residuals are clipped, user
mistakes get one-line errors, and malformed inputs raise the format's own error."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from unidex_bench.agents.residual_controller import RESIDUAL_DIM, ResidualController
from unidex_bench.cli import main
from unidex_bench.evaluation.policy import ReferenceReplayPolicy
from unidex_bench.evaluation.protocol import EVAL_SEEDS, MAX_SEED, PROTOCOL_VERSION, TRAIN_SEED_LIMIT, Trial, trials
from unidex_bench.evaluation.results import write_result
from unidex_bench.evaluation.run import run_evaluation
from unidex_bench.evaluation.runner import EpisodeOutcome, evaluate
from unidex_bench.evaluation.submission import CheckpointError, MLPPolicy, load_checkpoint, save_checkpoint
from unidex_bench.leaderboards.board import publish
from unidex_bench.objects.specs import OBJECTS
from unidex_bench.references.pool import load_reference_pool
from unidex_bench.references.reference import HOIReference, ReferenceFormatError
from unidex_bench.references.synthesize import synthesize_reference
from unidex_bench.runs.records import RecordsMismatch, check_identity
from unidex_bench.tasks.grasp_lift import TASK_VERSION

OBJ = "005_tomato_soup_can"


def test_every_trial_seed_of_the_full_protocol_is_valid_and_resets():
    import gymnasium as gym

    seeds = [t.seed for t in trials(list(OBJECTS))]
    per_object = [t.seed for t in trials([OBJ])]
    assert len(set(per_object)) == 500 and min(per_object) >= TRAIN_SEED_LIMIT and max(per_object) <= MAX_SEED
    for s in sorted(set(seeds)):
        np.random.RandomState(s)  # what ManiSkill seeds each episode with; raises above 2**32 - 1
    env = gym.make("UniDexGraspLift-v1", object_ids=[OBJ], obs_mode="state", reward_mode="none")
    try:
        for s in (min(per_object), max(per_object)):
            env.reset(seed=s)
    finally:
        env.close()
    assert EVAL_SEEDS[4] * 1000 + 99 <= MAX_SEED


def test_a_failing_simulation_fails_only_its_own_trial(tmp_path):
    good, bad = Trial(OBJ, EVAL_SEEDS[0], 0), Trial(OBJ, 5_000_011, 0)  # the old fifth seed: > 2**32 - 1
    # scripted-v1, whose replay lifts the soup can on the good seed
    recs = evaluate(ReferenceReplayPolicy(), [good, bad], tmp_path / "r.jsonl", workers=2, progress=False,
                    references="scripted-v1")
    assert recs[bad.key]["failure"] == "error" and "simulation failed" in recs[bad.key]["error"]
    assert recs[good.key]["error"] is None and recs[good.key]["success_once"]
    assert recs[good.key]["out_of_range_actions"] == 0


def test_records_are_keyed_by_identity(tmp_path):
    path = tmp_path / "records" / "run.jsonl"
    ident = dict(policy=dict(name="mlp", checkpoint_sha256="a" * 64), protocol=dict(version=2))
    check_identity(path, ident)
    path.write_text('{"key": "x"}\n')
    check_identity(path, ident)  # the same identity resumes
    other = dict(policy=dict(name="mlp", checkpoint_sha256="b" * 64), protocol=dict(version=2))
    with pytest.raises(RecordsMismatch, match="policy.checkpoint_sha256"):
        check_identity(path, other)
    (tmp_path / "records" / "old.jsonl").write_text('{"key": "x"}\n')
    with pytest.raises(RecordsMismatch, match="without an identity file"):
        check_identity(tmp_path / "records" / "old.jsonl", ident)


def test_two_checkpoints_of_one_name_make_two_results_with_provenance(tmp_path):
    runs = []
    for i in range(2):
        torch.manual_seed(i)
        ckpt = save_checkpoint(MLPPolicy(obs_dim=1, action_dim=RESIDUAL_DIM, hidden=(4,)), tmp_path / f"c{i}",
                               obs_dim=1, action_dim=RESIDUAL_DIM, hidden=[4], name="same_name")
        runs.append(ckpt)
    # the state observation is wider than 1: both fail by error, which is enough to write their results
    for ckpt in runs:
        run_evaluation(str(ckpt), [OBJ], 1, 1, 1, tmp_path / "lb", quiet=True, device="cpu")
    files = sorted((tmp_path / "lb" / "runs").glob("same_name_1x1_*.json"))
    assert len(files) == 2
    results = [json.loads(f.read_text()) for f in files]
    assert results[0]["policy"]["checkpoint_sha256"] != results[1]["policy"]["checkpoint_sha256"]
    r = results[0]
    assert r["config"]["protocol"]["version"] == PROTOCOL_VERSION == 3 and r["config"]["task"]["version"] == TASK_VERSION
    assert r["config"]["references"]["id"] == "synthesized-v3" and len(r["config"]["references"]["sha256"]) == 64
    assert r["config"]["task"]["residual"]["wrist_pos_bound"] == 0.10 and r["config"]["device"].startswith("cpu")
    assert {"mani-skill", "sapien", "torch", "torchrl"} <= set(r["versions"]) and "code_diff_sha256" in r
    assert r["cpu"]  # the CPU model: PhysX's CPU results differ between models
    assert len(list((tmp_path / "lb" / "records").glob("*.identity.json"))) == 2
    assert len(list((tmp_path / "lb" / "records").glob("*.trial_keys"))) == 2  # each run's own secret


def test_publish_refuses_a_dirty_run_and_copies_a_clean_one(tmp_path):
    src = tmp_path / "out"
    recs = {f"{OBJ}/1/{i}": dict(key=f"{OBJ}/1/{i}", object_id=OBJ, eval_seed=1, index=i, seed=i, success_once=i < 3,
                                 success_at_end=i < 3, error=None) for i in range(4)}
    run_file = write_result(recs, src, "r", dict(name="p"), dict(seeds=1, trials_per_seed=4))
    (src / "records").mkdir()
    (src / "records" / "r.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs.values()))
    result = json.loads(run_file.read_text())
    run_file.write_text(json.dumps(dict(result, code_dirty=True, code_commit="abc")))
    with pytest.raises(ValueError, match="differed from commit abc"):
        publish(src, "r", tmp_path / "pub")
    run_file.write_text(json.dumps(dict(result, code_dirty=False)))
    readme, _ = publish(src, "r", tmp_path / "pub")
    assert (tmp_path / "pub" / "records" / "r.jsonl").is_file()
    assert "Smaller runs" in readme.read_text() and "1x4 v1" in readme.read_text()
    with pytest.raises(FileNotFoundError, match="runs under"):
        publish(src, "missing", tmp_path / "pub")
    # a policy recorded by a machine's absolute path is refused; one inside the checkout is recorded relative
    run_file.write_text(json.dumps(dict(result, code_dirty=False, policy=dict(name="p", spec="/home/someone/ckpt"))))
    with pytest.raises(ValueError, match="absolute path"):
        publish(src, "r", tmp_path / "pub2")
    from unidex_bench.paths import REPO_ROOT, command_line, repository_relative

    assert repository_relative(str(REPO_ROOT / "assets" / "checkpoints")) == "assets/checkpoints"
    assert repository_relative("reference_replay") == "reference_replay"
    # the command a run file records names the program and the checkout's paths, not this machine's
    argv = [str(REPO_ROOT / ".venv/bin/unidex-bench"), "reproduce", "--out", str(REPO_ROOT / "outputs/r"),
            f"--archive={REPO_ROOT / 'leaderboards/a'}", "/elsewhere/x"]
    assert command_line(argv) == "unidex-bench reproduce --out outputs/r --archive=leaderboards/a /elsewhere/x"
    assert command_line([str(REPO_ROOT / "unidex_bench/cli/__main__.py"), "evaluate"]) == "python -m unidex_bench.cli evaluate"


def test_a_run_is_dirty_for_edited_code_but_not_for_edited_results(tmp_path, monkeypatch):
    import subprocess

    from unidex_bench.utils import provenance

    def git(*args):
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True,
                       capture_output=True)

    for rel in ("unidex_bench/tasks.py", "setup.cfg", "leaderboards/reproduction/archive/plan.md"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("v1\n")
    git("init", "-q")
    git("add", "-A")
    git("commit", "-qm", "v1")
    monkeypatch.setattr(provenance, "_PACKAGE_DIR", tmp_path / "unidex_bench")  # git runs from the package
    assert provenance.code_dirty() is False and provenance.diff_sha256() is None
    # a reproduction's archive (under leaderboards/) rewritten while it runs: still the commit's code
    (tmp_path / "leaderboards/reproduction/archive/plan.md").write_text("v2\n")
    assert provenance.code_dirty() is False and provenance.diff_sha256() is None
    for rel in ("setup.cfg", "unidex_bench/tasks.py"):  # outside the package's folder too
        (tmp_path / rel).write_text("v2\n")
        assert provenance.code_dirty() is True
        assert provenance.diff_sha256() is not None
        (tmp_path / rel).write_text("v1\n")
    assert provenance.code_dirty() is False


def test_residuals_beyond_the_action_space_are_clipped_and_counted():
    a, b = ResidualController(1), ResidualController(1)
    for _ in range(3):
        a.update(torch.full((1, RESIDUAL_DIM), 50.0))
        b.update(torch.ones(1, RESIDUAL_DIM))
    assert torch.equal(a.accumulated, b.accumulated)
    out = EpisodeOutcome(2)
    low, high = -np.ones(RESIDUAL_DIM, np.float32), np.ones(RESIDUAL_DIM, np.float32)
    act = np.zeros((2, RESIDUAL_DIM), np.float32)
    act[1, 4] = 1.5
    out.count_out_of_range(act, low, high)
    out.count_out_of_range(act, low, high)
    assert out.out_of_range.tolist() == [0, 2]


@pytest.mark.parametrize("argv, message", [
    (["evaluate", "--trials", "-3"], "--trials: must be a positive integer, got -3"),
    (["evaluate", "--seeds", "0"], "--seeds: must be a positive integer, got 0"),
    (["evaluate", "--objects", "999_nothing", "--trials", "1"], "unknown object id '999_nothing'"),
    (["evaluate", "--policy", "no/such/dir", "--trials", "1"], "unknown policy 'no/such/dir'"),
    (["evaluate", "--policy", "ws://127.0.0.1:9", "--trials", "1", "--timeout", "1"], "cannot reach the policy server"),
    (["references", "dexycb", "/no/dexycb/root", "--out", "/tmp/unused_refs"], "/no/dexycb/root"),
])
def test_command_line_mistakes_end_in_one_error_line(argv, message, capsys):
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own errors exit 2 with the usage line
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(("unidex-bench: error:", "unidex-bench evaluate: error:"))


def test_malformed_references_and_checkpoints_raise_their_format_errors(tmp_path):
    ref = synthesize_reference(OBJ, 0, 0)
    ref.save(tmp_path / "refs" / "a")
    (tmp_path / "refs" / "notes.json").write_text("{}")  # not a reference: no .npz beside it
    assert len(load_reference_pool(tmp_path / "refs", OBJ)) == 1
    (tmp_path / "refs" / "a.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ReferenceFormatError, match="not a readable .npz"):
        HOIReference.load(tmp_path / "refs" / "a")
    save_checkpoint(MLPPolicy(obs_dim=2, action_dim=3, hidden=(4,)), tmp_path / "ck", obs_dim=2, action_dim=3, hidden=[4])
    cfg = tmp_path / "ck" / "config.json"
    cfg.write_text("[1, 2]")
    with pytest.raises(CheckpointError, match="expected a JSON object"):
        load_checkpoint(tmp_path / "ck")
    cfg.write_text(json.dumps(dict(architecture="mlp", obs_dim="two", action_dim=3, hidden=[4])))
    with pytest.raises(CheckpointError, match="does not fit architecture 'mlp'"):
        load_checkpoint(tmp_path / "ck")


def test_command_line_starts_without_torch_and_lazy_specs_match_maniskills():
    import subprocess
    import sys

    probe = "import sys, unidex_bench.cli; print('torch' in sys.modules, 'mani_skill' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
    compare = (
        "import gymnasium as gym, unidex_bench\n"
        "from unidex_bench.registration import load\n"
        "from unidex_bench.tasks.ids import task_ids\n"
        "def specs():\n"
        "    return {i: (gym.spec(i).max_episode_steps, gym.spec(i).kwargs, gym.spec(i).disable_env_checker,\n"
        "                [(w.name, w.entry_point, w.kwargs) for w in gym.spec(i).additional_wrappers]) for i in task_ids()}\n"
        "lazy = specs(); load(); real = specs()\n"
        "from mani_skill.utils.registration import REGISTERED_ENVS\n"
        "from unidex_bench.tasks.grasp_lift import EPISODE_STEPS\n"
        "from unidex_bench.tasks.ids import GRASP_LIFT_STEPS\n"
        "print(lazy == real, set(task_ids()) <= set(REGISTERED_ENVS), EPISODE_STEPS == GRASP_LIFT_STEPS)\n"
    )
    out = subprocess.run([sys.executable, "-c", compare], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True", "True"], out.stderr[-2000:]
    assert "Overriding environment" not in out.stderr


def test_select_scores_every_checkpoint_on_training_seeds_and_keeps_the_records(tmp_path):
    from unidex_bench.evaluation.select import select_checkpoint
    from unidex_bench.tasks.grasp_lift import state_layout

    obs_dim = sum(n for _, n in state_layout("pd_wrist_fingertip_residual"))

    def save(folder, zero: bool):
        torch.manual_seed(3)
        policy = MLPPolicy(obs_dim=obs_dim, action_dim=RESIDUAL_DIM, hidden=(8,))
        if zero:  # tanh(0) = 0: the zero residual, i.e. reference replay
            for p in policy.net.parameters():
                torch.nn.init.zeros_(p)
        else:  # saturated residuals
            for p in policy.net.parameters():
                torch.nn.init.constant_(p, 1.0)
        save_checkpoint(policy, folder, obs_dim=obs_dim, action_dim=RESIDUAL_DIM, hidden=[8])

    run = tmp_path / "run"
    save(run / "snapshots" / "update_0010", zero=True)
    save(run / "snapshots" / "update_0020", zero=False)
    save(run, zero=True)
    # scripted-v1, whose zero residual lifts the soup can (the checkpoints record no set of their own)
    summary = select_checkpoint(run, [OBJ], trials=2, workers=1, progress=False, references="scripted-v1")
    by = {r["checkpoint"]: r for r in summary["checkpoints"]}
    assert list(by) == ["update_0010", "update_0020", "last"]
    assert by["update_0010"]["successes"] == by["last"]["successes"] > by["update_0020"]["successes"]
    assert summary["chosen"] == "last" and summary["last"] == "last"  # a tie goes to the later checkpoint
    recs = [json.loads(l) for l in (run / "selection" / "records" / "update_0010.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in recs) == [700000, 700001]  # training seeds, never evaluation seeds
    assert json.loads((run / "selection" / "selection.json").read_text())["chosen"] == "last"
    assert summary["references"]["id"] == "scripted-v1"
    # reference replay on the same trials and set, beside the checkpoints (not a candidate)
    replay = summary["reference_replay"]
    assert replay["successes"] == by["last"]["successes"] and replay["references"]["id"] == "scripted-v1"
    assert (run / "selection" / "records" / "reference_replay.jsonl").is_file()
    # and per reference of the set: which references each checkpoint lifts
    refs = by["last"]["per_reference"][OBJ]
    assert sum(n for _, n in refs.values()) == 2 and sum(k for k, _ in refs.values()) == by["last"]["successes"]


def test_the_fall_check_scores_the_best_snapshot_and_the_last_again_on_fresh_training_seeds(tmp_path, capsys):
    """A run whose last checkpoint is worse than an earlier snapshot: selection chooses the snapshot, and
    the fall check scores it and the last on other training seeds, paired, and says the run fell."""
    from unidex_bench.cli import main
    from unidex_bench.evaluation.fall_check import fall_check
    from unidex_bench.evaluation.select import select_checkpoint
    from unidex_bench.tasks.grasp_lift import state_layout

    obs_dim = sum(n for _, n in state_layout("pd_wrist_fingertip_residual"))

    def save(folder, zero: bool):  # the zero residual (reference replay) or saturated residuals
        policy = MLPPolicy(obs_dim=obs_dim, action_dim=RESIDUAL_DIM, hidden=(8,))
        for p in policy.net.parameters():
            torch.nn.init.zeros_(p) if zero else torch.nn.init.constant_(p, 1.0)
        save_checkpoint(policy, folder, obs_dim=obs_dim, action_dim=RESIDUAL_DIM, hidden=[8])

    run = tmp_path / "run"
    with pytest.raises(FileNotFoundError, match="unidex-bench select"):
        fall_check(run, trials=2)
    save(run / "snapshots" / "update_0010", zero=True)
    save(run, zero=False)
    select_checkpoint(run, [OBJ], trials=1, workers=1, progress=False, references="scripted-v1")
    with pytest.raises(ValueError, match="selected on the reference set 'scripted-v1'"):
        fall_check(run, trials=2, workers=1, progress=False)  # the checkpoints name no set: the default is another
    assert main(["fall-check", str(run), "--trials", "2", "--workers", "1", "--references", "scripted-v1"]) == 0
    printed = capsys.readouterr().out
    assert "best earlier snapshot update_0010" in printed and "FELL" in printed
    result = json.loads((run / "fall_check" / "fall_check.json").read_text())
    assert result["best"]["checkpoint"] == "update_0010" and result["last"]["checkpoint"] == "last"
    assert result["seeds"] == [710000, 710001] and result["references"]["id"] == "scripted-v1"
    v = result["per_object"][OBJ]
    assert (v["last"], v["best"], v["only_best"], v["difference"]) == (0, 2, 2, -1.0) and not v["within_tolerance"]
    assert result["pooled"]["trials"] == 2 and v["interval"][0] <= v["difference"] <= v["interval"][1]
    recs = [json.loads(l) for l in (run / "fall_check" / "records" / "best_update_0010.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in recs) == [710000, 710001]  # fresh to selection's 700000 + i
    # resumable: a second check reads the records instead of running the trials again
    stamp = (run / "fall_check" / "records" / "last_last.jsonl").stat().st_mtime_ns
    assert fall_check(run, trials=2, workers=1, progress=False, references="scripted-v1")["pooled"] == result["pooled"]
    assert (run / "fall_check" / "records" / "last_last.jsonl").stat().st_mtime_ns == stamp


def test_a_resume_is_refused_under_any_other_configuration_and_the_difference_named(tmp_path):
    from unidex_bench.runs.run_dir import check_resumable

    check_resumable(tmp_path, {"lr": 1e-3, "model": {"hidden": [32]}}, {"lr": 1e-3, "model": {"hidden": [32]}})
    for saved, config, named in (({"a": 1}, {"a": 1, "init_actor_sha256": None}, "init_actor_sha256: (absent) -> None"),
                                 ({"weights": {}}, {"weights": None}, "weights: {} -> None"),
                                 ({"model": {"x": None}}, {"model": None}, "model.x: None -> (absent)"),
                                 ({"train": {"steps": 3}}, {"train": {"steps": 4}}, "train.steps: 3 -> 4")):
        with pytest.raises(ValueError, match="another configuration") as refused:
            check_resumable(tmp_path, saved, config)
        assert named in str(refused.value)


def test_published_files_name_no_machines_absolute_paths():
    """Every published JSON file (and every one of the tuning runs in experiments/) records paths relative
    to the repository (run files, identities, manifests, selections, dataset cards): an absolute path names
    one machine's checkout, which no one else can follow. Device paths (/dev/...) name hardware."""
    import subprocess

    from unidex_bench.paths import REPO_ROOT

    tracked = subprocess.run(["git", "ls-files", "leaderboards", "experiments"], cwd=REPO_ROOT, check=True,
                             capture_output=True, text=True).stdout.split()
    found = []

    def walk(value, where):
        if isinstance(value, dict):
            for k, v in value.items():
                walk(v, f"{where}.{k}")
        elif isinstance(value, list):
            for v in value:
                walk(v, where)
        elif isinstance(value, str) and "/" in value:
            for token in value.split():
                token = token.rpartition("=")[2]
                if token.startswith("/") and token.count("/") >= 2 and not token.startswith("/dev/"):
                    found.append(f"{where}: {token}")

    names = [n for n in tracked if n.endswith(".json")]
    assert len(names) > 300  # the published tree is there to check
    for name in names:
        walk(json.loads((REPO_ROOT / name).read_text()), name)
    assert not found, found[:5]


def test_every_published_run_files_numbers_follow_from_its_records():
    """Each published run file's per-object successes and trials, and its macro-averages, are what its
    per-trial records give (the records beside it, ``records/<run>.jsonl``): no number on a board is
    typed in or left stale."""
    import math
    import subprocess

    from unidex_bench.evaluation import results as res
    from unidex_bench.paths import REPO_ROOT
    from unidex_bench.runs.records import load_records

    tracked = subprocess.run(["git", "ls-files", "leaderboards", "experiments"], cwd=REPO_ROOT, check=True,
                             capture_output=True, text=True).stdout.split()
    # (a run file sits in a folder named runs; a training run's own folder under runs/ holds its config)
    runs = [REPO_ROOT / n for n in tracked if Path(n).parent.name == "runs" and n.endswith(".json")]
    assert len(runs) > 100
    for run in runs:
        records = run.parent.parent / "records" / f"{run.stem}.jsonl"
        assert records.is_file(), f"{run}: no records beside it"
        result = json.loads(run.read_text())
        table = res.per_object(load_records(records))
        made = {r["object_id"]: (int(r["successes"]), int(r["trials"])) for _, r in table.iterrows()}
        assert made == {r["object_id"]: (int(r["successes"]), int(r["trials"])) for r in result["per_object"]}, run
        macros = res.groups(table)
        assert all(math.isclose(macros[k], v) for k, v in result["groups"].items()), run
