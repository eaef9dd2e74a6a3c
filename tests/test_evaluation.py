import json
import os
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from unidex_bench.evaluation import results as res
from unidex_bench.evaluation.policy import Policy, RandomPolicy, ReferenceReplayPolicy
from unidex_bench.evaluation.protocol import EVAL_SEEDS, TRAIN_SEED_LIMIT, trial_key, trials
from unidex_bench.evaluation.remote import RemotePolicy, serve
from unidex_bench.evaluation.results import write_result
from unidex_bench.evaluation.runner import check_action, evaluate
from unidex_bench.evaluation.submission import CheckpointError, MLPPolicy, load_checkpoint, load_policy, save_checkpoint
from unidex_bench.leaderboards.board import rebuild
from unidex_bench.runs.records import load_records

GOLDEN = Path(__file__).parent / "golden"
SEEN = ["002_master_chef_can", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle", "008_pudding_box",
        "010_potted_meat_can", "021_bleach_cleanser", "025_mug", "035_power_drill", "036_wood_block"]
PAPER_SPECIALIST = [98.2, 89.8, 98.0, 99.8, 76.0, 95.8, 97.6, 94.8, 99.4, 93.2]
PAPER_GENERALIST = [68.0, 56.0, 65.8, 88.0, 48.0, 55.0, 94.0, 48.0, 94.0, 66.0]
PAPER_TABLE_1 = {  # object: (PCD Only, PCD+Contact) successes out of 10
    "bleach_cleanser": (10, 9), "mustard_bottle": (7, 7), "power_drill": (7, 8), "potted_meat_can": (4, 7),
    "tomato_soup_can": (3, 5), "pudding_box": (2, 6), "maxwell_coffee_can": (9, 9), "brown_salt_box": (2, 4),
    "plastic_wine_cup": (7, 6), "blue_mug": (0, 2), "pringles_bottle": (9, 10),
}


def test_protocol_seeds_are_published_and_disjoint_from_training():
    t = trials(SEEN)
    assert len(t) == 10 * 5 * 100 and len({x.seed for x in t if x.object_id == SEEN[0]}) == 500
    assert min(x.seed for x in t) >= TRAIN_SEED_LIMIT and len(EVAL_SEEDS) == 5


def test_tables_reproduce_the_papers_table_4_1_and_table_1():
    t41 = res.table_4_1({o: v / 100 for o, v in zip(SEEN, PAPER_SPECIALIST)}, {o: v / 100 for o, v in zip(SEEN, PAPER_GENERALIST)})
    assert t41.iloc[-1].tolist() == ["Macro-average", 94.3, 68.3, 26.0]
    a = {o: (v[0], 10) for o, v in PAPER_TABLE_1.items()}
    b = {o: (v[1], 10) for o, v in PAPER_TABLE_1.items()}
    t1 = res.table_1(a, b, seen=set(list(PAPER_TABLE_1)[:6]))
    assert t1[t1["Object"] == "Average"].iloc[:, 2:].values.tolist() == [["55.0%", "70.0%"], ["54.0%", "62.0%"], ["54.5%", "66.4%"]]
    for name, table in (("table_4_1", t41), ("table_1", t1)):
        assert table.to_markdown(index=False, floatfmt=".1f") + "\n" == (GOLDEN / f"{name}.md").read_text()
    out = res.write_tables(t41, Path("/tmp") / "unidex_table_4_1")
    assert [p.suffix for p in out] == [".md", ".csv", ".tex"] and "\\toprule" in out[2].read_text()


def test_check_action_reports_shape_and_nan():
    action, errors = check_action(np.zeros((2, 5)), 2, 18)
    assert action.shape == (2, 18) and "shape (2, 5)" in errors[0]
    bad = np.zeros((2, 18))
    bad[1, 3] = np.nan
    action, errors = check_action(bad, 2, 18)
    assert errors == [None, "action contains NaN or inf"] and np.isfinite(action).all()


class HalfBrokenPolicy(ReferenceReplayPolicy):
    """Replays the reference on env 1 but sends NaN on env 0."""

    name = "half_broken"

    def act(self, obs):
        a = super().act(obs)
        a[0, 0] = np.nan
        return a


@pytest.fixture(scope="module")
def replay_runs(tmp_path_factory):
    """An uninterrupted run, and a run killed after two trials (torn last line) then resumed."""
    root = tmp_path_factory.mktemp("eval")
    wanted = trials(["021_bleach_cleanser"], 1, 4)
    full = evaluate(ReferenceReplayPolicy(), wanted, root / "full.jsonl", workers=2, progress=False)
    evaluate(ReferenceReplayPolicy(), wanted[:2], root / "resumed.jsonl", workers=2, progress=False)
    with open(root / "resumed.jsonl", "a") as f:
        f.write('{"key": "021_bleach_cleanser/1000003/2", "succ')  # killed while writing
    resumed = evaluate(ReferenceReplayPolicy(), wanted, root / "resumed.jsonl", workers=2, progress=False)
    return full, resumed, root


def test_same_seeds_same_records_and_resume_loses_nothing(replay_runs):
    full, resumed, root = replay_runs
    assert set(full) == set(resumed) and len(full) == 4
    for key in full:
        assert full[key]["success_once"] == resumed[key]["success_once"]
        assert full[key]["success_at_end"] == resumed[key]["success_at_end"]
    assert len(load_records(root / "resumed.jsonl")) == 4
    assert res.per_object(full).equals(res.per_object(resumed))
    # each record names the reference its trial drew: the one a fresh env draws for that seed
    env = gym.make("UniDexGraspLift-021_bleach_cleanser-v1", obs_mode="state")
    for key, rec in full.items():
        env.reset(seed=rec["seed"])
        assert rec["reference_index"] == int(env.unwrapped.ref_index[0]) == resumed[key]["reference_index"]
    env.close()
    by_ref = res.per_reference(full)["021_bleach_cleanser"]
    assert sum(n for _, n in by_ref.values()) == 4
    assert sum(k for k, _ in by_ref.values()) == sum(r["success_once"] for r in full.values())


@dataclass
class ReplayOrRandom(RandomPolicy):
    """Replays the reference on the trials whose keys are ``replay_keys`` and acts at random on the others."""

    name = "replay_or_random"
    replay_keys: tuple = ()

    def reset(self, num_envs: int, keys=None) -> None:
        super().reset(num_envs, keys)
        self._replay = np.array([k in self.replay_keys for k in keys])

    def act(self, obs):
        return np.where(self._replay[:, None], 0.0, super().act(obs)).astype(np.float32)


def test_trials_that_end_once_decided_keep_their_success_and_do_not_depend_on_their_batch(tmp_path):
    """Ending a trial at its decision leaves success_once as the full episode has it; its record stops at
    the decision, so in a batch of 2 whose trials end at different steps each records what it does alone."""
    from unidex_bench.runs.identity import END_WHEN_DECIDED
    from unidex_bench.runs.records import identity_path
    from unidex_bench.tasks.grasp_lift import EPISODE_STEPS, HOLD_STEPS

    ts = trials(["005_tomato_soup_can"], 1, 2)
    secret = b"one trial-key secret for the three runs"  # so that the random trial draws alike in each
    policy = ReplayOrRandom(replay_keys=(trial_key(secret, ts[0].seed),))
    refs = "scripted-v1"  # whose replay lifts the soup can: one trial succeeds, the other does not
    full = evaluate(policy, ts, tmp_path / "full.jsonl", workers=1, progress=False, stop_when_decided=False,
                    identity=dict(policy=policy.name), references=refs, key_secret=secret)
    batch2 = evaluate(policy, ts, tmp_path / "b2.jsonl", workers=2, progress=False, identity=dict(policy=policy.name),
                      references=refs, key_secret=secret)
    alone = evaluate(policy, ts, tmp_path / "b1.jsonl", workers=1, progress=False, references=refs, key_secret=secret)
    assert [full[t.key]["success_once"] for t in ts] == [True, False]  # both ends of the decision are covered
    for t in ts:
        assert batch2[t.key]["success_once"] == full[t.key]["success_once"]
        assert batch2[t.key] == alone[t.key]
        assert full[t.key]["steps"] == EPISODE_STEPS and full[t.key]["success_at_end"] is not None
        assert batch2[t.key]["success_at_end"] is None
    assert HOLD_STEPS <= batch2[ts[0].key]["steps"] < EPISODE_STEPS  # its first success
    assert batch2[ts[1].key]["steps"] == EPISODE_STEPS - HOLD_STEPS + 1  # a 3 s hold no longer fits
    assert json.loads(identity_path(tmp_path / "b2.jsonl").read_text())["episodes"] == END_WHEN_DECIDED
    assert "episodes" not in json.loads(identity_path(tmp_path / "full.jsonl").read_text())
    assert np.isnan(res.per_object(batch2)["success_at_end"][0])


def test_bad_actions_fail_their_trial_with_the_reason(tmp_path):
    # scripted-v1: its replays lift the soup can, so the trial without bad actions succeeds
    recs = evaluate(HalfBrokenPolicy(), trials(["005_tomato_soup_can"], 1, 2), tmp_path / "r.jsonl", workers=2, progress=False,
                    references="scripted-v1")
    by_index = {r["index"]: r for r in recs.values()}
    assert by_index[0]["error"] == "action contains NaN or inf" and not by_index[0]["success_once"]
    assert by_index[1]["error"] is None and by_index[1]["success_once"]


def _serve_in_thread(policy):
    box = {}
    ready = threading.Event()

    def run():
        serve(policy, "127.0.0.1", 0, ready=lambda s: (box.update(server=s), ready.set()))

    threading.Thread(target=run, daemon=True).start()
    assert ready.wait(10)
    port = box["server"].socket.getsockname()[1]
    return f"ws://127.0.0.1:{port}", box["server"]


class RaisingPolicy(ReferenceReplayPolicy):
    name = "raising"

    def act(self, obs):
        raise ValueError("no GPU here")


class SlowPolicy(ReferenceReplayPolicy):
    name = "slow"

    def act(self, obs):
        time.sleep(2.0)
        return super().act(obs)


def test_remote_policy_round_trip_and_failures():
    uri, server = _serve_in_thread(RandomPolicy(seed=3))
    remote = load_policy(uri, timeout=5)
    assert (remote.name, remote.obs_mode, remote.action_dim) == ("random", "state", 18)
    remote.reset(2, [7, 8])
    local = RandomPolicy(seed=3)
    local.reset(2, [7, 8])
    obs = {"x": np.ones((2, 3), np.float32)}
    assert np.array_equal(remote.act(obs), local.act(obs))
    remote.close()
    server.shutdown()
    uri, server = _serve_in_thread(RaisingPolicy())
    remote = RemotePolicy(uri, timeout=5)
    remote.reset(1)
    with pytest.raises(RuntimeError, match="reported: ValueError: no GPU here"):
        remote.act(np.zeros((1, 3)))
    server.shutdown()
    uri, server = _serve_in_thread(SlowPolicy())
    remote = RemotePolicy(uri, timeout=0.5)
    remote.reset(1)
    with pytest.raises(TimeoutError, match="did not answer within 0.5 s"):
        remote.act(np.zeros((1, 3)))
    server.shutdown()
    with pytest.raises(ConnectionError, match="cannot reach the policy server"):
        RemotePolicy("ws://127.0.0.1:9", timeout=1)


def test_checkpoints_load_without_pickle_and_malformed_ones_say_why(tmp_path):
    policy = MLPPolicy(obs_dim=6, action_dim=18, hidden=(8,))
    save_checkpoint(policy, tmp_path / "ok", obs_dim=6, action_dim=18, hidden=[8])
    loaded = load_policy(str(tmp_path / "ok"))
    x = np.random.default_rng(0).normal(size=(2, 6)).astype(np.float32)
    assert np.allclose(loaded.act(x), policy.act(x)) and len(loaded.checkpoint_sha256) == 64
    shutil.copytree(tmp_path / "ok", tmp_path / "bad")
    (tmp_path / "bad" / "config.json").write_text(json.dumps(dict(architecture="mlp", obs_dim=7, action_dim=18, hidden=[8])))
    with pytest.raises(CheckpointError, match="weights do not fit config.json"):
        load_checkpoint(tmp_path / "bad")
    (tmp_path / "bad" / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="model.safetensors: missing"):
        load_checkpoint(tmp_path / "bad")
    with pytest.raises(ValueError, match="unknown policy 'nope'"):
        load_policy("nope")


def test_an_entry_point_in_the_working_directory_loads_as_module_factory(tmp_path, monkeypatch):
    (tmp_path / "my_zero_policy.py").write_text(
        "from unidex_bench.evaluation.policy import ReferenceReplayPolicy\n"
        "def make_policy():\n    return ReferenceReplayPolicy()\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    assert load_policy("my_zero_policy:make_policy").name == "reference_replay"
    with pytest.raises(ValueError, match="cannot load the entry point 'my_zero_policy:nothing'"):
        load_policy("my_zero_policy:nothing")


def test_a_checkpoint_submission_that_acts_badly_fails_its_trials_and_one_that_cannot_load_records_nothing(tmp_path, capsys):
    """Checkpoints through the evaluator: weights that answer NaN, or a network built for another
    observation size, fail every trial with the reason; a torn, unreadable or mis-configured checkpoint is
    refused by ``unidex-bench evaluate`` before any trial runs, with the reason and no records."""
    import torch

    from unidex_bench.agents.residual_controller import RESIDUAL_DIM
    from unidex_bench.cli import main
    from unidex_bench.tasks.grasp_lift import state_layout

    obs_dim = sum(n for _, n in state_layout("pd_wrist_fingertip_residual"))
    ts = trials(["005_tomato_soup_can"], 1, 1)
    nan = MLPPolicy(obs_dim=obs_dim, action_dim=RESIDUAL_DIM, hidden=(4,))
    with torch.no_grad():
        for p in nan.net.parameters():
            p.fill_(float("nan"))
    wrong = MLPPolicy(obs_dim=obs_dim + 3, action_dim=RESIDUAL_DIM, hidden=(4,))
    specs = {"nan": save_checkpoint(nan, tmp_path / "nan", obs_dim=obs_dim, action_dim=RESIDUAL_DIM, hidden=[4]),
             "wrong_obs": save_checkpoint(wrong, tmp_path / "wrong_obs", obs_dim=obs_dim + 3, action_dim=RESIDUAL_DIM, hidden=[4])}
    errors = {}
    for name, ckpt in specs.items():
        recs = evaluate(load_policy(str(ckpt)), ts, tmp_path / f"{name}.jsonl", workers=1, progress=False)
        errors[name] = recs[ts[0].key]["error"] or ""
        assert not recs[ts[0].key]["success_once"]
    assert "NaN or inf" in errors["nan"] and "shape" in errors["wrong_obs"]

    torn = tmp_path / "torn"
    shutil.copytree(specs["nan"], torn)
    (torn / "model.safetensors").write_bytes((torn / "model.safetensors").read_bytes()[:-7])
    unreadable = tmp_path / "unreadable"
    shutil.copytree(specs["nan"], unreadable)
    (unreadable / "model.safetensors").write_bytes(b"not safetensors")
    config = json.loads((unreadable / "config.json").read_text())
    (unreadable / "config.json").write_text(json.dumps({k: v for k, v in config.items() if k != "weights_sha256"}))
    misconfigured = tmp_path / "misconfigured"
    shutil.copytree(specs["nan"], misconfigured)
    (misconfigured / "config.json").write_text(json.dumps(dict(config, architecture="transformer9000")))
    for ckpt, reason in ((torn, "the pair is torn"), (unreadable, "not a readable safetensors file"),
                         (misconfigured, "key 'architecture' is 'transformer9000'")):
        out = tmp_path / "runs" / ckpt.name
        assert main(["evaluate", "--policy", str(ckpt), "--objects", "005_tomato_soup_can", "--seeds", "1", "--trials",
                     "1", "--out", str(out), "--run", ckpt.name]) != 0
        assert reason in capsys.readouterr().err
        assert not list(out.rglob("*.jsonl"))


def test_a_policy_that_hangs_in_the_evaluators_own_process_fails_its_batch_after_the_call_limit(tmp_path, monkeypatch):
    """The batched paths (CPU batches, the GPU) run the policy in the evaluator's process: a call past the
    limit fails the batch's trials with the reason, and the next batch runs."""
    import time

    from unidex_bench.evaluation import runner

    class HangsOnce(ReferenceReplayPolicy):
        calls = 0

        def act(self, obs):
            HangsOnce.calls += 1
            if HangsOnce.calls == 3:
                time.sleep(3600)
            return super().act(obs)

    monkeypatch.setattr(runner, "POLICY_CALL_TIMEOUT_S", 1.0)
    ts = trials(["005_tomato_soup_can"], 1, 2)
    started = time.monotonic()
    recs = evaluate(HangsOnce(), ts, tmp_path / "hang.jsonl", workers=1, progress=False)
    assert time.monotonic() - started < 120
    assert recs[ts[0].key]["error"].startswith("policy act failed: PolicyTimeout: the policy's act did not return within 1 s")
    assert recs[ts[1].key]["error"] is None and recs[ts[1].key]["steps"] > 3


def _chromium_dom(chromium: str, page: Path, profile: Path, width: int = 1280) -> str:
    return subprocess.run(
        [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars",
         f"--window-size={width},800", "--virtual-time-budget=5000", f"--user-data-dir={profile}", "--dump-dom",
         page.as_uri()],
        capture_output=True, text=True, timeout=90,
    ).stdout


def test_leaderboard_page_in_headless_chromium(tmp_path):
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.fail("Debian's chromium is required for this test: `make setup` installs it")
    from unidex_bench.objects.specs import OBJECTS

    # a full board: every object, seen and unseen, and six runs with long names
    names = ["alpha", "beta"] + [f"act_pcd_contact_cpu_step5000_1x50_no_te_{i}" for i in range(4)]
    for j, name in enumerate(names):
        recs = {}
        for n, o in enumerate(OBJECTS):
            k = (7 + 3 * j + n) % 11 if j else 10 - n % 2
            for i in range(10):
                recs[f"{o}/1/{i}"] = dict(key=f"{o}/1/{i}", object_id=o, eval_seed=1, index=i, seed=i,
                                          success_once=i < k, success_at_end=i < k, error=None)
        write_result(recs, tmp_path, name, dict(name=name), dict(seeds=1, trials_per_seed=10))
    readme, page = rebuild(tmp_path)
    assert "| alpha" in readme.read_text() and (tmp_path / "success.png").stat().st_size > 1000
    dom = _chromium_dom(chromium, page, tmp_path / "profile")
    assert "<table id=\"board\">" in dom and "alpha" in dom and "beta" in dom
    assert dom.index("alpha") < dom.index("beta")  # sorted by macro
    assert 'href="runs/alpha.json"' in dom and "seen objects" in dom and "unseen objects" in dom
    assert "sugar box" in dom and "004_sugar_box" not in dom  # short names
    # measured in the page at 1280 px: nothing scrolls sideways and the plot (its legend inside) fits
    probe = page.with_name("probe.html")
    probe.write_text(page.read_text().replace("</body>", """<script>
window.addEventListener('load', () => {
  const r = document.getElementById('plot').getBoundingClientRect();
  document.body.setAttribute('data-fit', JSON.stringify({sw: document.documentElement.scrollWidth,
    iw: window.innerWidth, right: r.right, width: r.width, natural: document.getElementById('plot').naturalWidth}));
});
</script></body>"""))
    dom = _chromium_dom(chromium, probe, tmp_path / "profile2")
    fit = json.loads(html_unescape(dom.split("data-fit=\"", 1)[1].split("\"", 1)[0]))
    assert fit["iw"] == 1280 and fit["sw"] <= fit["iw"], fit
    assert fit["natural"] > 0 and 0 < fit["right"] <= fit["iw"], fit


def html_unescape(text: str) -> str:
    import html

    return html.unescape(text)


def test_the_simulation_backend_is_an_explicit_choice(tmp_path):
    """No silent GPU: 'auto' is refused, and the default is the published CPU protocol."""
    import inspect

    from unidex_bench.cli import main
    from unidex_bench.evaluation.run import run_evaluation

    with pytest.raises(ValueError, match="choose 'cpu'.*'cuda'"):
        run_evaluation("reference_replay", ["005_tomato_soup_can"], 1, 1, 1, tmp_path, quiet=True, device="auto")
    assert inspect.signature(run_evaluation).parameters["device"].default == "cpu"
    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", "--policy", "reference_replay", "--objects", "005_tomato_soup_can", "--device", "auto"])
    assert exit_.value.code == 2


CRASHING_POLICY = '''
import os
import numpy as np

class CrashOnSeed:
    """Reference replay that misbehaves on the trials named in FAULT_KEYS (key=fault, comma-separated): kills
    its own process, hangs, answers NaN or the wrong shape, or raises."""
    name, obs_mode, control_mode, action_dim = "crash_on_seed", "state", "pd_wrist_fingertip_residual", 18

    def __init__(self):
        import multiprocessing
        import time
        if multiprocessing.parent_process() is not None:  # a slow start, in the workers only
            time.sleep(float(os.environ.get("START_DELAY_S", "0")))

    def reset(self, num_envs, keys=None):
        faults = dict(item.split("=") for item in os.environ["FAULT_KEYS"].split(","))
        self.fault = faults.get(str(list(keys or [None])[0]))
        if self.fault == "crash":
            os._exit(3)
        self.n = num_envs

    def act(self, obs):
        if self.fault == "hang":
            import time
            time.sleep(3600)
        if self.fault == "nan":
            return np.full((self.n, 18), np.nan, np.float32)
        if self.fault == "shape":
            return np.zeros((self.n, 5), np.float32)
        if self.fault == "raise":
            raise RuntimeError("no GPU here")
        return np.zeros((self.n, 18), np.float32)

    def metadata(self):
        return dict(name=self.name)
'''


def test_the_policy_inside_each_worker_gives_a_single_process_records_trial_for_trial(tmp_path, monkeypatch):
    """Batch 1 in every worker: a neural checkpoint's records equal one process's, whatever the worker
    count; a worker that dies is replaced, and only the trial that kills it is recorded as failed."""
    import torch

    from unidex_bench.agents.residual_controller import RESIDUAL_DIM
    from unidex_bench.evaluation.runner import evaluate_in_workers
    from unidex_bench.evaluation.submission import prepare_policy
    from unidex_bench.tasks.grasp_lift import state_layout

    obs_dim = sum(n for _, n in state_layout("pd_wrist_fingertip_residual"))
    torch.manual_seed(5)
    net = MLPPolicy(obs_dim=obs_dim, action_dim=RESIDUAL_DIM, hidden=(8,))
    for p in net.net.parameters():  # small residuals that still move the hand: outcomes differ by trial
        torch.nn.init.normal_(p, std=0.3)
    ckpt = save_checkpoint(net, tmp_path / "ckpt", obs_dim=obs_dim, action_dim=RESIDUAL_DIM, hidden=[8])
    ts = trials(["005_tomato_soup_can"], 1, 3)
    one = evaluate(prepare_policy(str(ckpt)), ts, tmp_path / "one.jsonl", workers=1, progress=False)
    inside = evaluate_in_workers(dict(spec=str(ckpt)), prepare_policy(str(ckpt)), ts, tmp_path / "in.jsonl",
                                 workers=2, progress=False)
    assert inside == one

    (tmp_path / "crashing_policy.py").write_text(CRASHING_POLICY)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    # an entry point's faults, one per trial, each failing its own trial with the reason (the remote ones
    # are in test_remote_faults.py): a death, a hang, NaN, the wrong shape, an exception
    ts = trials(["005_tomato_soup_can"], 1, 6)
    secret = b"this test's trial-key secret"  # fixed, so that the policy can tell the trial by its key
    faults = dict(zip(("crash", "hang", "nan", "shape", "raise"), ts[1:]))
    monkeypatch.setenv("FAULT_KEYS", ",".join(f"{trial_key(secret, t.seed)}={f}" for f, t in faults.items()))
    spec = "crashing_policy:CrashOnSeed"
    recs = evaluate_in_workers(dict(spec=spec), prepare_policy(spec), ts, tmp_path / "crash.jsonl", workers=2,
                               progress=False, key_secret=secret, trial_timeout_s=8.0)
    assert set(recs) == {t.key for t in ts}
    errors = {f: recs[t.key]["error"] or "" for f, t in faults.items()}
    assert errors["crash"] == "worker process died running this trial alone"
    assert errors["hang"].startswith("the trial did not finish within 8 s")
    assert "NaN" in errors["nan"] and "shape" in errors["shape"] and "no GPU here" in errors["raise"]
    assert not any(recs[t.key]["success_once"] for t in faults.values())
    assert recs[ts[0].key]["error"] is None
    assert len(load_records(tmp_path / "crash.jsonl")) == 6 == len((tmp_path / "crash.jsonl").read_text().splitlines())
    # a worker's start (imports, the policy, its scene) is not its first trial's time: a policy slower to
    # load than the trial limit still has its trial run (one that fails at its first step, by NaN)
    monkeypatch.setenv("START_DELAY_S", "2.5")
    nan = faults["nan"]
    recs = evaluate_in_workers(dict(spec=spec), prepare_policy(spec), [nan], tmp_path / "slow_start.jsonl", workers=1,
                               progress=False, key_secret=secret, trial_timeout_s=2.0)
    assert "NaN" in recs[nan.key]["error"]


def test_every_row_of_a_chart_gets_its_own_colour():
    for n in (1, 10, 11, 12, 20, 21, 30):  # Fig. 3 of the cpu reproduction has 12 rows
        colours = [tuple(round(c, 6) for c in colour[:3]) for colour in res.row_colours(n)]
        assert len(colours) == n and len(set(colours)) == n


def test_the_published_index_lists_every_run_file_and_the_front_page_is_rendered_from_it():
    """leaderboards/index.json regenerates from the published run files, records and pages, names every
    published run with its records (and its identity, for runs made since identities were recorded), and
    leaderboards/README.md is rendered from the index alone."""
    from unidex_bench.leaderboards.front_page import INDEX, build_index, render_front_page
    from unidex_bench.paths import REPO_ROOT

    published = json.loads((REPO_ROOT / INDEX).read_text())
    assert published == build_index(REPO_ROOT), "the index is stale: run `unidex-bench leaderboard`"
    assert render_front_page(published) == (REPO_ROOT / "leaderboards" / "README.md").read_text()
    run_files = {str(p.relative_to(REPO_ROOT)) for p in (REPO_ROOT / "leaderboards").rglob("runs/*.json")
                 if "archive" not in p.parts}
    assert {r["file"] for r in published["runs"]} == run_files and len(run_files) > 100
    for row in published["runs"]:
        assert row["records"] and (REPO_ROOT / row["records"]).is_file(), row["file"]
        if row["identity"] is None:  # only runs of protocol 1, made before identities were recorded
            assert row["protocol"].endswith(" v1"), row["file"]
        else:
            assert (REPO_ROOT / row["identity"]).is_file()


def test_the_front_page_in_html_is_the_published_markdown_and_fits_1280_px(tmp_path):
    """leaderboards/index.html, what a visitor opens, is the front page (leaderboards/README.md) in HTML,
    regenerated byte for byte from it; in Chromium at 1280 px it shows Table 4.1 and the boards with their
    run-file links, and the page itself never scrolls sideways (wide tables scroll in their own box)."""
    from unidex_bench.leaderboards.front_page import front_page_html
    from unidex_bench.paths import REPO_ROOT

    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.fail("Debian's chromium is required for this test: `make setup` installs it")
    front = REPO_ROOT / "leaderboards"
    assert front_page_html((front / "README.md").read_text()) == (front / "index.html").read_text()
    probe = tmp_path / "index.html"
    probe.write_text((front / "index.html").read_text().replace("</body>", """<script>
window.addEventListener('load', () => document.body.setAttribute('data-fit', JSON.stringify(
  {sw: document.documentElement.scrollWidth, iw: window.innerWidth})));
</script></body>"""))
    dom = _chromium_dom(chromium, probe, tmp_path / "profile")
    assert "Table 4.1 at the cpu scale" in dom and "History: runs on earlier task versions" in dom
    assert 'href="zoo_v4/runs/' in dom and 'href="zoo_v4/records/' in dom and "Experiments" in dom
    import re  # every row's run file and records are there to follow

    links = re.findall(r"\]\(([^)]+\.jsonl?)\)", (front / "README.md").read_text())
    assert len(links) > 200 and all((front / link).is_file() for link in links)
    fit = json.loads(html_unescape(dom.split("data-fit=\"", 1)[1].split("\"", 1)[0]))
    assert fit["iw"] == 1280 and fit["sw"] <= fit["iw"], fit
