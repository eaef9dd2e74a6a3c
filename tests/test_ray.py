"""`--executor ray` on a real local cluster: a head and a second node started with `ray start
--address`, one CPU each."""

import json
import os
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from unidex_bench.evaluation.distributed import LocalCluster, ShardsFailed, evaluate_on_ray, shards  # noqa: E402
from unidex_bench.evaluation.policy import ReferenceReplayPolicy  # noqa: E402
from unidex_bench.evaluation.protocol import trials  # noqa: E402
from unidex_bench.evaluation.runner import evaluate_in_workers  # noqa: E402
from unidex_bench.evaluation.submission import prepare_policy  # noqa: E402
from unidex_bench.runs.records import load_records
from ray_policies import TEST_KEY_SECRET  # noqa: E402  (tests/ is on the path, as the cluster's workers have it)

TESTS = Path(__file__).parent


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    marker_dir = tmp_path_factory.mktemp("ray_markers")
    env = dict(PYTHONPATH=os.pathsep.join([str(TESTS), str(TESTS.parent)]), UNIDEX_RAY_TEST_NODE="1",
               UNIDEX_RAY_TEST_DIR=str(marker_dir))
    with LocalCluster(nodes=2, cpus_per_node=1, env=env):
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2 and ray.cluster_resources()["CPU"] == 2
        yield marker_dir


@pytest.fixture(scope="module")
def local_records(tmp_path_factory):
    """The local evaluator's records of the trials the tests run on the cluster."""
    path = tmp_path_factory.mktemp("local") / "local.jsonl"
    return evaluate_in_workers(dict(spec="reference_replay"), ReferenceReplayPolicy(),
                               trials(["005_tomato_soup_can"], 1, 3), path, workers=2, progress=False)


def test_shards_stay_within_one_object_and_seed():
    ts = trials(["005_tomato_soup_can", "004_sugar_box"], 2, 3)
    cut = shards(ts, 2)
    assert [len(s) for s in cut] == [2, 1] * 4 and [t for s in cut for t in s] == ts
    assert all(len({(t.object_id, t.eval_seed) for t in s}) == 1 for s in cut)


def test_cluster_records_equal_the_local_evaluators_and_resume_a_local_run(cluster, local_records, tmp_path):
    ts = trials(["005_tomato_soup_can"], 1, 3)
    path, identity = tmp_path / "r.jsonl", dict(policy="reference_replay")
    # a run started locally and stopped after one trial, resumed on the cluster (shards of 1 on both nodes)
    evaluate_in_workers(dict(spec="reference_replay"), ReferenceReplayPolicy(), ts[:1], path, workers=1,
                        progress=False, identity=identity)
    recs = evaluate_on_ray(dict(spec="reference_replay"), ReferenceReplayPolicy(), ts, path, shard_size=1,
                           progress=False, identity=identity)
    assert recs == local_records
    assert len(path.read_text().splitlines()) == 3  # nothing repeated
    assert load_records(path) == recs


def test_a_killed_worker_is_retried_and_loses_or_repeats_nothing(cluster, local_records, tmp_path):
    ts = trials(["005_tomato_soup_can"], 1, 2)
    path = tmp_path / "r.jsonl"
    recs = evaluate_on_ray(dict(spec="ray_policies:dies_once"), prepare_policy("reference_replay"), ts, path,
                           shard_size=2, progress=False, key_secret=TEST_KEY_SECRET)
    assert (cluster / "died").exists()  # the worker did die mid-trial
    assert recs == {t.key: local_records[t.key] for t in ts}
    assert len(path.read_text().splitlines()) == 2


def test_a_shard_that_keeps_failing_is_reported_not_hidden(cluster, tmp_path):
    ts = trials(["005_tomato_soup_can"], 1, 2)
    path = tmp_path / "r.jsonl"
    with pytest.raises(ShardsFailed, match="this node cannot prepare the policy") as err:
        evaluate_on_ray(dict(spec="ray_policies:unpreparable"), ReferenceReplayPolicy(), ts, path, shard_size=1,
                        progress=False)
    assert "1 shard" not in str(err.value) and "2 shard(s)" in str(err.value)
    assert load_records(path) == {}


def test_evaluate_command_on_the_cluster_records_its_executor_and_resumes_locally(cluster, local_records, tmp_path):
    from unidex_bench.evaluation.run import run_evaluation

    args = ("reference_replay", ["005_tomato_soup_can"], 1, 2, 2, tmp_path)
    run_evaluation(*args, run="replay", quiet=True, executor="ray")
    records = load_records(tmp_path / "records" / "replay.jsonl")
    assert records == {k: v for k, v in local_records.items() if k in records} and len(records) == 2
    run_file = json.loads(next((tmp_path / "runs").glob("replay*.json")).read_text())
    assert run_file["config"]["executor"]["name"] == "ray" and run_file["config"]["executor"]["nodes"] == 2
    # the same identity as a local run: the local executor finds every trial done
    run_evaluation(*args, run="replay", quiet=True, executor="local")
    assert load_records(tmp_path / "records" / "replay.jsonl") == records
    run_evaluation(*args, run="replay", quiet=True, executor="ray")  # nothing left to run: the run file is rewritten
    assert load_records(tmp_path / "records" / "replay.jsonl") == records
    with pytest.raises(ValueError, match="remote policy"):
        run_evaluation("ws://127.0.0.1:9", ["005_tomato_soup_can"], 1, 2, 2, tmp_path, quiet=True, executor="ray",
                       timeout=1)


def test_collection_on_the_cluster_keeps_what_a_local_one_keeps(cluster, tmp_path):
    from unidex_bench.cli import main as cli_main
    from unidex_bench.specialists.collect import kept_seeds

    objects = ["005_tomato_soup_can", "004_sugar_box"]
    common = ["collect", "--policy", *[f"{o}=reference_replay" for o in objects], "--per-object", "1",
              "--verification-rollouts", "1", "--references", "scripted-v1"]  # replays that lift: quick
    assert cli_main([*common, "--out", str(tmp_path / "local"), "--workers", "1"]) in (0, None)
    assert cli_main([*common, "--out", str(tmp_path / "ray"), "--executor", "ray"]) in (0, None)
    cards = [json.loads((tmp_path / d / "dataset_card.json").read_text()) for d in ("local", "ray")]
    for o in objects:
        assert kept_seeds(tmp_path / "ray" / o) == kept_seeds(tmp_path / "local" / o) != []
    drop = ("wall_s", "bytes", "seconds_per_kept")
    assert [{k: v for k, v in r.items() if k not in drop} for r in cards[0]["objects"]] == \
        [{k: v for k, v in r.items() if k not in drop} for r in cards[1]["objects"]]


def test_a_specialist_sweep_runs_one_resumable_job_per_object_on_the_cluster(cluster, tmp_path):
    from unidex_bench.cli import main as cli_main

    objects = ["005_tomato_soup_can", "025_mug"]
    args = ["train-specialist", "--object", *objects, "--num-envs", "1", "--updates", "1", "--rollout-steps", "8",
            "--no-domain-randomization", "--out", str(tmp_path), "--executor", "ray"]
    assert cli_main(args) in (0, None)
    for o in objects:
        run = tmp_path / f"specialist_{o}"
        assert (run / "model.safetensors").is_file() and json.loads((run / "config.json").read_text())
    before = {o: (tmp_path / f"specialist_{o}" / "model.safetensors").stat().st_mtime_ns for o in objects}
    assert cli_main(args) in (0, None)  # both finished: the rerun resumes each at its end and trains nothing
    assert before == {o: (tmp_path / f"specialist_{o}" / "model.safetensors").stat().st_mtime_ns for o in objects}


def test_a_trial_that_always_kills_its_worker_fails_alone(cluster, local_records, tmp_path):
    ts = trials(["005_tomato_soup_can"], 1, 2)  # the first is KILL_SEED's trial
    recs = evaluate_on_ray(dict(spec="ray_policies:dies_always"), prepare_policy("reference_replay"), ts,
                           tmp_path / "r.jsonl", shard_size=2, max_retries=1, progress=False, key_secret=TEST_KEY_SECRET)
    assert recs[ts[0].key]["error"].startswith("worker process died running this trial alone")
    assert not recs[ts[0].key]["success_once"]
    assert recs[ts[1].key] == local_records[ts[1].key]  # its shard-mate ran alone and is unaffected
    assert len((tmp_path / "r.jsonl").read_text().splitlines()) == 2


def test_a_trial_that_hangs_fails_alone_after_the_time_limit(cluster, local_records, tmp_path):
    ts = trials(["005_tomato_soup_can"], 1, 2)  # the first is KILL_SEED's trial
    # shards of one, side by side on the two nodes (a longer shard is split as for a worker that dies);
    # the limit counts from submission, so the healthy trial's also holds its worker's start (imports, the
    # policy, the scene: 12 s was too little under coverage on 2 cores)
    recs = evaluate_on_ray(dict(spec="ray_policies:hangs"), prepare_policy("reference_replay"), ts,
                           tmp_path / "r.jsonl", shard_size=1, progress=False, key_secret=TEST_KEY_SECRET,
                           trial_timeout_s=30.0)
    assert recs[ts[0].key]["error"].startswith("the trial did not finish within 30 s")
    assert recs[ts[1].key] == local_records[ts[1].key]  # the trial beside it is unaffected
    assert len((tmp_path / "r.jsonl").read_text().splitlines()) == 2
