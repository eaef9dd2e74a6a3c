"""`unidex-bench reproduce`: the plan at both scales, and the stages' skipping, resuming, rerunning on
changed inputs and restoring from an archive, on a one-object pipeline of a few PPO updates."""

import json
import shutil
from dataclasses import replace

import pytest

from unidex_bench.cli import main
from unidex_bench.paths import REPO_ROOT
from unidex_bench.reproduction.jobs import Job, manifests
from unidex_bench.reproduction.pipeline import STAGES, Pipeline
from unidex_bench.reproduction.scales import CPU, RATES, get_scale, load_rates
from unidex_bench.reproduction.tables import publish

OBJ = "005_tomato_soup_can"
OBJ2 = "004_sugar_box"  # with OBJ, lifted by reference replay on the scripted references


def tiny_scale(**changes):
    specialist = dict(num_envs=1, rollout_steps=8, updates=2, hidden=[32, 32], minibatches=2, epochs=1,
                      save_every=1, snapshot_every=2, critic_warmup_updates=1)
    # one verification rollout per candidate, not the paper's five: the collection's code path is the same
    return replace(CPU, name="tiny", objects=(OBJ,), unseen_objects=(), specialist={**specialist, **changes},
                   specialist_overrides={}, selection_trials=1, early_stop_rate=None, eval_trials=2, workers=1,
                   verification_rollouts=1)


def test_the_plan_lists_every_stage_at_both_scales_with_the_papers_sizes(tmp_path, capsys):
    paper = Pipeline(get_scale("paper"), tmp_path / "paper")
    jobs = paper.plan()
    assert [s for s in STAGES if any(j.stage == s for j in jobs)] == list(STAGES)
    by = {(j.stage, j.name): j for j in jobs}
    recipe = by[("specialists", "021_bleach_cleanser")].inputs["recipe"]
    assert (recipe["updates"], recipe["num_envs"], recipe["sim_backend"]) == (1000, 8192, "physx_cuda")
    assert by[("multitask", "multitask_rl")].inputs["recipe"]["updates"] == 10000
    assert by[("demonstrations", OBJ)].inputs["per_object"] == 1000
    assert by[("evaluation", "act_pcd_contact")].inputs["seeds"] == 5
    assert by[("baselines", "act_pcd_contact")].inputs["config"]["scale"] == "paper"
    # nothing ran: downstream jobs wait for their stage, and the dry run writes nothing
    assert by[("demonstrations", OBJ)].waits_for == "specialists"
    assert main(["reproduce", "--scale", "cpu", "--dry-run", "--out", str(tmp_path / "cpu")]) == 0
    text = capsys.readouterr().out
    assert "| specialists | 021_bleach_cleanser |" in text and "**total**" in text
    # the tests are registered in the plan before anything runs, with their trials and power: at the cpu
    # scale's 2 seeds x 50 trials x 10 objects, State+Contact against State has 60% at the paper's gap
    prereg = text.split("## Pre-registered tests")[1]
    assert "| State+Contact 58.4 > State 53.4 (RQ2) | 2 | 1000 | 0.60 | 0.36 | 1588 |" in prereg
    assert not (tmp_path / "cpu").exists()
    # the cpu scale's multi-task RL takes as many transitions as its specialists together
    cpu = Pipeline(get_scale("cpu"), tmp_path / "cpu")
    mt = cpu.jobs("multitask")[0].inputs["recipe"]
    specialists = [j.inputs["recipe"] for j in cpu.jobs("specialists")]
    per_update = mt["num_envs"] * mt["rollout_steps"]
    assert mt["updates"] * per_update >= sum(r["updates"] * r["num_envs"] * r["rollout_steps"] for r in specialists)
    assert mt["updates"] * per_update - per_update < sum(r["updates"] * r["num_envs"] * r["rollout_steps"] for r in specialists)
    # both of RQ2's pairs train from 2 seeds: seed 1 is its own job, and its own evaluation
    seed1 = next(j for j in cpu.jobs("baselines") if j.name == "act_pcd_contact_seed1")
    seed0 = next(j for j in cpu.jobs("baselines") if j.name == "act_pcd_contact")
    assert (seed0.inputs["config"]["train"]["seed"], seed1.inputs["config"]["train"]["seed"]) == (0, 1)
    assert seed1.args[2] == "baselines/act_pcd_contact_seed1" and seed1.key != seed0.key
    assert {"act_pcd_only_seed1", "act_pcd_contact_seed1_unseen"} <= {j.name for j in cpu.jobs("evaluation")}
    assert {"act_state_seed1", "act_state_contact_seed1"} <= {j.name for j in cpu.jobs("baselines")}
    assert "act_token_only_seed1" not in {j.name for j in cpu.jobs("baselines")}
    # rates measured elsewhere (benchmarks/measure_rates.py) project the same plan: twice the PPO rate,
    # half the training part of a specialist's cost; a misspelt rate is named
    rates = tmp_path / "rates.json"
    rates.write_text(json.dumps(dict(ppo_transitions_per_s=2 * RATES["ppo_transitions_per_s"], machine={})))
    faster = Pipeline(get_scale("cpu"), tmp_path / "cpu", rates=load_rates(rates), rates_source="measured")
    frames = specialists[0]["updates"] * specialists[0]["num_envs"] * specialists[0]["rollout_steps"]
    saved = cpu.jobs("specialists")[0].projected_s - faster.jobs("specialists")[0].projected_s
    assert saved == pytest.approx(frames / RATES["ppo_transitions_per_s"] / 2)
    rates.write_text(json.dumps(dict(ppo_rate=1.0)))
    with pytest.raises(ValueError, match=r"unknown rates \['ppo_rate'\]"):
        load_rates(rates)
    assert main(["reproduce", "--dry-run", "--rates", str(tmp_path / "none.json")]) == 2
    with pytest.raises(ValueError, match="unknown reproduction scale"):
        get_scale("laptop")
    assert main(["reproduce", "--stages", "training", "--dry-run"]) == 2


def test_stages_skip_when_unchanged_rerun_when_changed_and_restore_from_an_archive(tmp_path):
    logs = []
    pipe = Pipeline(tiny_scale(), tmp_path / "run", archive=tmp_path / "archive", progress=False, log=logs.append)
    with pytest.raises(ValueError, match="needs the references stage"):
        pipe.run_job(pipe.jobs("specialists")[0])
    pipe.run(["references", "specialists"])
    spec = pipe.finished("specialists", OBJ)
    assert spec["outputs"]["updates"] == 2 and spec["outputs"]["checkpoint"].startswith(f"specialists/{OBJ}")
    assert (pipe.out / spec["outputs"]["checkpoint"] / "model.safetensors").is_file()
    assert spec["inputs"]["references"] == pipe.finished("references", "set")["outputs"]["sha256"]
    assert spec["code"]["code_commit"] and "wall_s" in spec and (pipe.out / "plan.md").is_file()
    # unchanged inputs: nothing runs again
    stamp = (pipe.out / "specialists" / OBJ / "model.safetensors").stat().st_mtime_ns
    pipe.run(["references", "specialists"])
    assert (pipe.out / "specialists" / OBJ / "model.safetensors").stat().st_mtime_ns == stamp
    assert "[specialists] 1 of 1 jobs done" in logs
    # the costs: each finished job against its projection, and from them the paper scale's cost
    costs = (pipe.out / "costs.md").read_text()
    assert f"| specialists | {OBJ} |" in costs and "## The paper scale from these costs" in costs
    assert "no GPU run has replaced" in costs
    # a fresh machine: the archive restores the finished jobs (their chosen checkpoints), nothing trains
    fresh = Pipeline(tiny_scale(), tmp_path / "fresh", archive=tmp_path / "archive", progress=False, log=logs.append)
    assert fresh.restore() == 2
    assert all(fresh.is_done(j) for j in fresh.jobs("specialists"))
    assert not (fresh.out / "specialists" / OBJ / "trainer_state.safetensors").exists()
    # the evaluation and the tables read the restored checkpoint
    fresh.run_job(next(j for j in fresh.jobs("evaluation") if j.name == f"specialist_{OBJ}"))
    records = fresh.out / "evaluation" / "records" / f"specialist_{OBJ}.jsonl"
    assert len(records.read_text().splitlines()) == 2
    pipe.run_job(next(j for j in pipe.jobs("evaluation") if j.name == f"specialist_{OBJ}"))
    # changed inputs (another learning rate): the old run is moved aside and the job runs again
    changed = Pipeline(tiny_scale(lr=1e-4), tmp_path / "run", archive=tmp_path / "archive", progress=False,
                       log=logs.append)
    new_key = next(j for j in changed.jobs("specialists") if j.name == OBJ).key
    # stopped part way under the new inputs: the archive's old run is not restored over that work, and
    # once moved aside it leaves the archive too, so no later run restores it
    changed.manifest_path(changed.jobs("specialists")[0], started=True).write_text(json.dumps(dict(key=new_key)))
    stamp = (pipe.out / "specialists" / OBJ / "model.safetensors").stat().st_mtime_ns
    (pipe.out / "manifests" / "specialists" / f"{OBJ}.json").rename(tmp_path / "finished.json")
    assert changed.restore() == 0
    assert (pipe.out / "specialists" / OBJ / "model.safetensors").stat().st_mtime_ns == stamp
    (tmp_path / "finished.json").rename(pipe.out / "manifests" / "specialists" / f"{OBJ}.json")
    changed.begin_job(changed.jobs("specialists")[0])  # what a (re)start does first
    assert not (tmp_path / "archive" / "manifests" / "specialists" / f"{OBJ}.json").exists()
    changed.run(["specialists"])
    assert changed.finished("specialists", OBJ)["key"] == new_key != spec["key"]
    assert json.loads((tmp_path / "archive" / "manifests" / "specialists" / f"{OBJ}.json").read_text())["key"] == new_key
    assert list((tmp_path / "run" / "stale" / "specialists").glob(f"{OBJ}.stale-*"))
    assert [p.name for p in (tmp_path / "run" / "specialists").iterdir()] == [OBJ]
    # downstream of it, the evaluation job's inputs name the new checkpoint
    job = next(j for j in changed.jobs("evaluation") if j.name == f"specialist_{OBJ}")
    assert job.inputs["policy_sha256"] == changed.finished("specialists", OBJ)["outputs"]["checkpoint_sha256"]
    # and it runs again: the old checkpoint's records, identity and run file are moved aside with it
    changed.run_job(job)
    aside = tmp_path / "run" / "stale" / "evaluation"
    assert {p.name.split(".stale-")[0] for p in aside.rglob("*.stale-*")} == {
        f"specialist_{OBJ}.jsonl", f"specialist_{OBJ}.identity.json", f"specialist_{OBJ}.json"}
    assert changed.is_done(job)


def test_tables_read_the_records_and_publish_refuses_an_unclean_tree(tmp_path):
    pipe = Pipeline(tiny_scale(), tmp_path / "run", progress=False, log=lambda _: None)
    pipe.run(["references"])
    pipe.run_job(next(j for j in pipe.jobs("evaluation") if j.name == "reference_replay"))
    from unidex_bench.reproduction.tables import write_tables

    out = write_tables(pipe.out, pipe.scale.to_dict())
    text = (pipe.out / "tables" / "table_4_1.md").read_text()
    replay = json.loads((pipe.out / "tables" / "table_4_1.json").read_text())["cells"]["reference_replay"][OBJ]
    assert replay[1] == 2 and "| Reference replay (not in the paper) |" in text and "| 98.0 |" in text
    assert out["macros"]["specialists"] is None  # no specialist evaluated: no number, not a zero
    assert (pipe.out / "tables" / "figure_3.png").stat().st_size > 0
    # two training seeds of a generalist (here both seeds' records are replay's): their spread is reported
    # beside the intervals, and the paper's orderings are tested for each seed
    records = pipe.out / "evaluation" / "records"
    for label in ("act_pcd_contact", "act_pcd_contact_seed1", "act_pcd_only", "act_pcd_only_seed1"):
        for suffix in (".jsonl", ".identity.json"):
            shutil.copy(records / f"reference_replay{suffix}", records / f"{label}{suffix}")
    assert pipe.scale.baseline_seeds == {"act_pcd_contact": 2, "act_pcd_only": 2, "act_state_contact": 2, "act_state": 2}
    write_tables(pipe.out, pipe.scale.to_dict())
    data = json.loads((pipe.out / "tables" / "table_4_1.json").read_text())
    assert data["training_seeds"]["act_pcd_contact"]["spread"] == 0.0
    text = (pipe.out / "tables" / "table_4_1.md").read_text()
    assert "## Training seeds" in text
    # seeds scored on different processors are named as such: their trials are not the same simulated ones
    runs = pipe.out / "evaluation" / "runs"
    replay_run = json.loads((runs / "reference_replay.json").read_text())
    for label, cpu in (("act_pcd_contact", "cpu: AMD EPYC, 2 cores"), ("act_pcd_contact_seed1", "cpu: Intel Xeon, 2 cores")):
        (runs / f"{label}.json").write_text(json.dumps(dict(replay_run, config=dict(replay_run["config"], device=cpu))))
    write_tables(pipe.out, pipe.scale.to_dict())
    data = json.loads((pipe.out / "tables" / "table_4_1.json").read_text())
    assert data["training_seeds"]["act_pcd_contact"]["devices"] == ["cpu: AMD EPYC, 2 cores", "cpu: Intel Xeon, 2 cores"]
    text = (pipe.out / "tables" / "table_4_1.md").read_text()
    section = text.split("## Training seeds")[1].split("\n## ")[0]
    assert "| PCD+Contact | " in section and "not the same simulated ones" in section
    row = next(line for line in section.splitlines() if line.startswith("| PCD+Contact | "))
    assert row.endswith("| 0.0 | seed 0: cpu: AMD EPYC, 2 cores; seed 1: cpu: Intel Xeon, 2 cores |")
    row = next(line for line in section.splitlines() if line.startswith("| PCD Only | "))
    assert row.endswith("| 0.0 | - |")  # no run file beside its records: no processor to name
    assert "| PCD+Contact (training seed 1) | [act_pcd_contact_seed1](../evaluation/records/act_pcd_contact_seed1.jsonl) |" in text
    assert "[reference_replay](../evaluation/runs/reference_replay.json)" in text
    verdicts = {(c["a"], c["b"]) for c in data["comparisons"]}
    assert {("act_pcd_contact", "act_pcd_only"), ("act_pcd_contact_seed1", "act_pcd_only_seed1"),
            ("act_pcd_contact (seeds 0-1)", "act_pcd_only (seeds 0-1)")} <= verdicts
    pooled = next(c for c in data["comparisons"] if c["a"] == "act_pcd_contact (seeds 0-1)")
    one_seed = next(c for c in data["comparisons"] if c["a"] == "act_pcd_contact")
    assert pooled["trials"] == 2 * one_seed["trials"] and len(pooled["per_seed"]) == 2
    # the pooled row is the ordering's headline test: Holm-corrected over the family, with the trials 80%
    # power needs at the paper's gap; a single seed's row is not in the family
    assert pooled["p_holm"] >= pooled["p_value"] and pooled["pairs_for_power"] == 241 and "p_holm" not in one_seed
    assert "PCD+Contact 68.3 > PCD Only 55.5 (RQ2), training seeds 0-1 pooled" in text
    # the plan was written before the first job; the jobs the new seeds add are appended as a revision
    before = (pipe.out / "plan.md").read_text()
    seeded = Pipeline(replace(pipe.scale, baseline_seeds={"act_pcd_contact": 3}), pipe.out, progress=False,
                      log=lambda _: None)
    seeded.run(["references"])
    after = (pipe.out / "plan.md").read_text()
    assert after.startswith(before.rstrip("\n")) and "jobs added after the plan was written" in after
    assert "| baselines | act_pcd_contact_seed2 |" in after and "| baselines | act_state |" not in after.split("Revision")[1]
    run_file = next((pipe.out / "evaluation" / "runs").glob("*.json"))
    run_file.write_text(json.dumps(dict(json.loads(run_file.read_text()), code_dirty=True)))
    with pytest.raises(ValueError, match="differed from its commit"):
        publish(pipe.out, tmp_path / "published")


def test_the_seeds_pooled_comparison_sums_each_seeds_pair_and_tests_the_sum():
    from unidex_bench.reproduction import tables

    seed0 = dict(a="x", b="y", trials=10, a_successes=6, b_successes=3, only_a=4, only_b=1, p_value=0.4,
                 verdict="not decided by these trials")
    seed1 = dict(a="x_seed1", b="y_seed1", trials=10, a_successes=7, b_successes=1, only_a=6, only_b=0, p_value=0.03,
                 verdict="reproduced")
    pooled = tables.pooled_over_seeds([seed0, seed1], "x", "y")
    assert (pooled["trials"], pooled["a_successes"], pooled["b_successes"], pooled["only_a"], pooled["only_b"]) == (20, 13, 4, 10, 1)
    assert pooled["p_value"] == pytest.approx(tables.paired_exact_test(10, 1)) and pooled["verdict"] == "reproduced"
    assert pooled["a"] == "x (seeds 0-1)" and len(pooled["per_seed"]) == 2
    assert tables.pooled_over_seeds([seed0, seed1, None], "x", "y") is None  # seed 2 not evaluated: no reading yet


def test_every_stage_runs_end_to_end_on_a_tiny_scale(tmp_path, monkeypatch):
    """references -> 2 specialists -> demonstrations (2 workers) -> two state baselines (one from 2 seeds) ->
    multi-task RL over both objects -> every evaluation -> tables -> publish, at sizes that run in minutes:
    the stages after the specialists, which the cpu run reaches only after hours, are exercised here first."""
    import unidex_bench.paths as paths
    from unidex_bench.baselines.common import BaselineConfig

    configs = tmp_path / "configs"
    configs.mkdir()
    for name in ("act_state", "act_state_contact"):
        cfg = BaselineConfig.load(paths.baseline_config_path(name, "cpu"))
        cfg = replace(cfg, train=replace(cfg.train, steps=3, batch_size=4, warmup_steps=1, val_every=3, val_batches=1,
                                         save_every=3, snapshot_every=0))
        (configs / f"{name}_cpu.json").write_text(json.dumps(cfg.to_dict()))
    shipped = paths.baseline_config_path  # the paper-scale projection in costs.md reads the shipped files
    monkeypatch.setattr(paths, "baseline_config_path", lambda name, scale: configs / f"{name}_{scale}.json"
                        if (configs / f"{name}_{scale}.json").is_file() else shipped(name, scale))
    scale = replace(tiny_scale(), references="scripted-v1", objects=(OBJ, OBJ2), unseen_objects=("maxwell_coffee_can",),
                    workers=2,
                    demonstrations_per_object=2, min_candidates=2, candidate_margin=1.0, max_candidates_per_kept=3,
                    baselines=("act_state", "act_state_contact"), baseline_seeds={"act_state": 2},
                    multitask=dict(num_envs=1, rollout_steps=8, hidden=[32, 32], minibatches=2, epochs=1, save_every=1,
                                   snapshot_every=4),
                    multitask_selection_trials=1, eval_trials=1, eval_trials_generalist=1, eval_trials_unseen=1)
    archive = tmp_path / "archive"
    pipe = Pipeline(scale, tmp_path / "run", archive=archive, progress=False, log=lambda _: None)
    pipe.run([s for s in STAGES if s != "publish"])
    done = {m["job"] for _, m in manifests(pipe.out, STAGES)}
    assert {OBJ, "act_state", "act_state_seed1", "act_state_contact", "multitask_rl", "act_state_seed1_unseen",
            "specialist_" + OBJ, "table_4_1"} <= done
    assert [pipe.finished("demonstrations", o)["outputs"]["kept"] for o in (OBJ, OBJ2)] == [2, 2]
    # the two objects collected side by side, each job timed in its own worker
    walls = [pipe.finished("demonstrations", o)["wall_s"] for o in (OBJ, OBJ2)]
    assert 0 < max(walls) < 2 * min(walls) + 30
    assert (pipe.out / "dataset" / "dataset_card.json").is_file()
    # the baselines trained on that dataset: their jobs name it, and seed 1 is another training run
    b0, b1 = pipe.finished("baselines", "act_state"), pipe.finished("baselines", "act_state_seed1")
    assert b0["inputs"]["dataset"] == b1["inputs"]["dataset"] == pipe._dataset_key()
    assert b0["outputs"]["checkpoint_sha256"] != b1["outputs"]["checkpoint_sha256"]
    # multi-task RL took the specialist's transitions; every row's evaluation is in the tables
    assert pipe.finished("multitask", "multitask_rl")["outputs"]["frames"] >= pipe.finished("specialists", OBJ)["outputs"]["frames"]
    data = json.loads((pipe.out / "tables" / "table_4_1.json").read_text())
    for label in ("specialists", "act_state", "act_state_contact", "multitask_rl", "reference_replay"):
        assert data["cells"][label][OBJ][1] == data["cells"][label][OBJ2][1] == 1, label
    # multi-task RL is one policy over both objects, chosen on both
    multitask = pipe.finished("multitask", "multitask_rl")
    assert multitask["inputs"]["recipe"]["object_ids"] == [OBJ, OBJ2]
    assert json.loads((pipe.out / "multitask" / "selection" / "selection.json").read_text())["objects"] == [OBJ, OBJ2]
    assert data["unseen"]["act_state"]["maxwell_coffee_can"][1] == 1
    assert data["training_seeds"]["act_state"]["spread"] is not None
    assert any((c["a"], c["b"]) == ("act_state_contact", "act_state") for c in data["comparisons"])
    costs = (pipe.out / "costs.md").read_text()
    assert "| baselines | act_state_seed1 |" in costs and "| multitask | multitask_rl |" in costs
    # each baseline is evaluated as soon as it is trained, before the next one trains
    manifest = lambda stage, job: (pipe.out / "manifests" / stage / f"{job}.json").stat().st_mtime_ns
    assert manifest("evaluation", "act_state_unseen") < manifest("baselines", "act_state_seed1")
    # a fresh machine with the archive: the baselines' evaluations are restored, so neither the dataset
    # nor any baseline is made again, and the tables are written from the restored records
    logs = []
    shutil.rmtree(archive / "manifests" / "tables")  # so the tables are written again, from restored records
    fresh = Pipeline(scale, tmp_path / "fresh", archive=archive, progress=False, log=logs.append)
    fresh.run([s for s in STAGES if s != "publish"])
    assert "[tables] 0 of 1 jobs done, running the rest" in logs
    assert "[demonstrations] not needed: every baseline's evaluations are done" in logs
    assert "[baselines] not needed: every baseline's evaluations are done" in logs
    assert not (fresh.out / "baselines").exists() and not (fresh.out / "dataset" / OBJ).exists()
    assert (fresh.out / "dataset" / "dataset_card.json").is_file()  # restored, for publishing
    assert json.loads((fresh.out / "tables" / "table_4_1.json").read_text())["cells"] == data["cells"]
    assert "| baselines | act_state_seed1 |" in (fresh.out / "costs.md").read_text()  # the archive's manifests
    # a baseline one of whose evaluations is missing trains again, and both its rows then score the new
    # checkpoint: the restored one is moved aside and rerun
    for root in (fresh.out, archive):  # (not in the archive either, which would restore it)
        (root / "manifests" / "evaluation" / "act_state_unseen.json").unlink()
    fresh.run(["demonstrations", "baselines", "evaluation"])  # the dataset is needed again, and made again
    # rebuilt from the archived collections' kept seeds (one rollout each, no candidates or verification
    # rollouts again), checked against their recorded hashes; the collections' manifests stand as recorded
    for o in (OBJ, OBJ2):
        first, rebuilt = pipe.finished("demonstrations", o), fresh.finished("demonstrations", o)
        assert rebuilt["outputs"]["regenerated"]["same_as_recorded"] and rebuilt["outputs"]["regenerated"]["kept"] == 2
        assert rebuilt["outputs"]["kept_seeds"] == first["outputs"]["kept_seeds"] and rebuilt["wall_s"] == first["wall_s"]
        assert rebuilt["outputs"]["prefix_sha256"] == first["outputs"]["prefix_sha256"] != {}
    # made again from the same specialists on this processor: the same trajectories bit for bit, and the
    # card says so (on another processor model it would name the objects that differ)
    card = json.loads((fresh.out / "dataset" / "dataset_card.json").read_text())
    assert card["regenerated"]["same"] == [OBJ, OBJ2] and not card["regenerated"]["different"]
    assert [r["content_sha256"] for r in card["objects"]] == [
        r["content_sha256"] for r in json.loads((pipe.out / "dataset" / "dataset_card.json").read_text())["objects"]]
    assert fresh.is_done(fresh.jobs("baselines")[0]) and (fresh.out / "stale" / "evaluation").is_dir()
    scored = [json.loads((fresh.out / "evaluation" / "records" / f"{label}.identity.json").read_text())["policy"]["checkpoint_sha256"]
              for label in ("act_state", "act_state_unseen")]
    assert scored == [fresh.finished("baselines", "act_state")["outputs"]["checkpoint_sha256"]] * 2
    # stopped during its evaluations: the trained baseline is not trained again, and the baselines stage
    # (not the evaluation stage, hours later) evaluates it while its checkpoint is on this machine
    logs.clear()
    trained = fresh.finished("baselines", "act_state")
    aside = sorted((fresh.out / "stale").rglob("*"))
    for root in (fresh.out, archive):
        (root / "manifests" / "evaluation" / "act_state_unseen.json").unlink()
    fresh.run(["baselines", "evaluation"])
    assert "[baselines] act_state: trained already; its evaluations run now" in logs
    assert fresh.is_done(next(j for j in fresh.jobs("evaluation") if j.name == "act_state_unseen"))
    assert fresh.finished("baselines", "act_state") == trained
    assert sorted((fresh.out / "stale").rglob("*")) == aside  # its seen-object rows kept, not redone
    # the same with every baseline trained (the original machine), where records made by another
    # checkpoint of the same job (say, a pulled archive's) are moved aside and made again on this one
    logs.clear()
    pipe.log = logs.append
    for root in (pipe.out, archive):
        (root / "manifests" / "evaluation" / "act_state_contact_unseen.json").unlink()
    identity = pipe.out / "evaluation" / "records" / "act_state_contact.identity.json"
    identity.write_text(json.dumps(dict(json.loads(identity.read_text()), policy=dict(
        json.loads(identity.read_text())["policy"], checkpoint_sha256="0" * 64))))
    pipe.run(["baselines", "evaluation"])
    assert "[baselines] act_state_contact: trained already; its evaluations run now" in logs
    assert any("made by another checkpoint of act_state_contact" in line for line in logs)
    assert all(pipe.is_done(j) for j in pipe.jobs("evaluation") if j.name.startswith("act_state_contact"))
    assert json.loads(identity.read_text())["policy"]["checkpoint_sha256"] == pipe.finished(
        "baselines", "act_state_contact")["outputs"]["checkpoint_sha256"]
    # publish copies what a reader needs (here the run files are marked clean, as a clean commit's are)
    for run_file in (pipe.out / "evaluation" / "runs").glob("*.json"):
        run_file.write_text(json.dumps(dict(json.loads(run_file.read_text()), code_dirty=False)))
    out = publish(pipe.out, tmp_path / "published")
    assert {"tables", "plan.md", "costs.md", "evaluation/records", "evaluation/runs"} <= set(out["copied"])
    assert (tmp_path / "published" / "evaluation" / "records" / "act_state_seed1.jsonl").is_file()


def test_parallel_jobs_each_leave_their_manifest(tmp_path):
    """The demonstrations stage runs its objects in worker processes (spawned): every job's outputs come
    back and each gets its manifest, in order."""
    pipe = Pipeline(replace(tiny_scale(), workers=2), tmp_path / "run", progress=False, log=lambda _: None)
    jobs = [Job("demonstrations", f"object_{i}", dict(i=i), json.loads, (json.dumps(dict(kept=i)),)) for i in range(3)]
    pipe.run_parallel(jobs, pipe.scale.workers)
    assert [pipe.finished("demonstrations", f"object_{i}")["outputs"]["kept"] for i in range(3)] == [0, 1, 2]
    assert all(pipe.is_done(j) for j in jobs)


def test_costs_show_a_training_clock_above_the_recorded_wall_as_a_lower_bound(tmp_path):
    """A job whose earlier part was killed without recording its time: costs.md shows the training's own
    clock (kept across resumes), marked as a lower bound, not the smaller recorded wall."""
    from unidex_bench.reproduction.costs import format_costs

    pipe = Pipeline(tiny_scale(), tmp_path / "run", progress=False, log=lambda _: None)
    folder = pipe.out / "manifests" / "specialists"
    folder.mkdir(parents=True)
    for job, wall, train in ((OBJ, 600.0, 1800.0), (OBJ2, 900.0, 600.0)):
        (folder / f"{job}.json").write_text(json.dumps(dict(stage="specialists", job=job, wall_s=wall, projected_s=1800.0,
                                                            outputs=dict(train_wall_s=train))))
    costs = format_costs(pipe)
    assert f"| specialists | {OBJ} | 30 min | >= 30 min | >= 1.00 |" in costs
    assert f"| specialists | {OBJ2} | 30 min | 15 min | 0.50 |" in costs
    assert "a lower bound" in costs


class _NamedJobsPipeline(Pipeline):
    """Jobs that only record that they ran: which ones a run with ``only`` starts, stage by stage."""

    NAMES = {"references": ["set"], "specialists": ["a", "b"], "evaluation": ["a", "c"], "tables": ["table_4_1"]}

    def jobs(self, stage):
        return [Job(stage, n, dict(stage=stage, name=n), json.loads, (json.dumps(dict(ran=n)),))
                for n in self.NAMES.get(stage, [])]


def test_only_named_jobs_run_from_their_first_stage_on_and_the_stages_before_it_as_usual(tmp_path, monkeypatch):
    from unidex_bench.reproduction import pipeline

    # the plan's and the costs' tables describe real jobs' configurations; these jobs have none
    monkeypatch.setattr(pipeline, "format_plan", lambda *_: "")
    monkeypatch.setattr(pipeline, "format_costs", lambda *_: "")
    monkeypatch.setattr(pipeline, "format_revision", lambda *_: "")
    logs = []
    pipe = _NamedJobsPipeline(replace(tiny_scale(), baselines=()), tmp_path / "run", progress=False, log=logs.append)
    pipe.run(only=["b"])
    ran = {(m["stage"], m["job"]) for _, m in manifests(pipe.out, STAGES)}
    # the references run (upstream of b); of the specialists only b; nothing after them
    assert ran == {("references", "set"), ("specialists", "b")}
    assert "[specialists] only b (as asked); not now: a" in logs
    assert "[evaluation] only nothing (as asked); not now: a, c" in logs
    # a name held by two stages runs from the first of them; later stages run only that name
    pipe.run(["specialists", "evaluation", "tables"], only=["a"])
    ran = {(m["stage"], m["job"]) for _, m in manifests(pipe.out, STAGES)}
    assert {("specialists", "a"), ("evaluation", "a")} <= ran and ("evaluation", "c") not in ran
    assert ("tables", "table_4_1") not in ran
    with pytest.raises(ValueError, match="no job named nope in the stages run"):
        pipe.run(["evaluation"], only=["nope", "c"])
    assert main(["reproduce", "--scale", "cpu", "--out", str(tmp_path / "cli"), "--stages", "references",
                 "--jobs", "act_state"]) == 2  # not a job of the references stage: a clear error, nothing runs
    assert not (tmp_path / "cli" / "manifests").exists()


def test_the_archive_keeps_no_second_copy_of_the_published_plan_and_a_fresh_machine_reads_it_there(tmp_path):
    archive, published = tmp_path / "pub" / "archive", tmp_path / "pub"
    pipe = Pipeline(tiny_scale(), tmp_path / "run", archive=archive, progress=False, log=lambda _: None)
    pipe.run([])  # no stage: the plan is written and archived
    assert (archive / "plan.md").read_text() == (pipe.out / "plan.md").read_text()
    shutil.copy2(pipe.out / "plan.md", published / "plan.md")
    (archive / "published.json").write_text(json.dumps(dict(published="..")))
    pipe.run([])
    assert not (archive / "plan.md").exists()
    fresh = Pipeline(tiny_scale(), tmp_path / "fresh", archive=archive, progress=False, log=lambda _: None)
    fresh.run([])
    assert (fresh.out / "plan.md").read_text() == (published / "plan.md").read_text()


def test_the_archive_keeps_no_second_copy_of_what_is_published_and_restores_it_from_there(tmp_path):
    """A job's files and manifest that the published folder holds byte for byte leave the archive, which
    names the folder; a fresh machine restores them from it, and what differs stays archived. On the
    committed cpu reproduction, a fresh restore still brings back every job."""
    from unidex_bench.reproduction.jobs import JobRunner

    class Runner(JobRunner):
        stage_order = ("evaluation",)

        def __init__(self, out, archive):
            self.out, self.archive, self.log = out, archive, lambda _: None

    archive, published = tmp_path / "pub" / "archive", tmp_path / "pub"
    made = Runner(tmp_path / "made", archive)
    for name, text in (("same", "published as made\n"), ("redrawn", "as made\n")):
        (made.out / "evaluation").mkdir(parents=True, exist_ok=True)
        (made.out / "evaluation" / f"{name}.jsonl").write_text(text)
        job = Job("evaluation", name, dict(n=name), None)
        made.finish_job(job, dict(portable=[f"evaluation/{name}.jsonl"]), 1.0)
        shutil.copytree(made.out / "manifests", published / "manifests", dirs_exist_ok=True)
    shutil.copytree(made.out / "evaluation", published / "evaluation")
    (published / "evaluation" / "redrawn.jsonl").write_text("redrawn after the run\n")
    assert made.drop_archived_duplicates(published) == 3  # same's file and both manifests
    assert not (archive / "files" / "evaluation" / "same.jsonl").exists()
    # a file made identical later (published again) goes too, though its job's manifest left the archive before
    shutil.copy2(archive / "files" / "evaluation" / "redrawn.jsonl", archive / "files" / "evaluation" / "same.jsonl")
    (published / "evaluation" / "same.jsonl").write_text("as made\n")
    assert made.drop_archived_duplicates(published) == 1
    assert not (archive / "files" / "evaluation" / "same.jsonl").exists()
    (published / "evaluation" / "same.jsonl").write_text("published as made\n")
    assert (archive / "files" / "evaluation" / "redrawn.jsonl").read_text() == "as made\n"
    fresh = Runner(tmp_path / "fresh", archive)
    assert fresh.restore_jobs() == 2
    assert (fresh.out / "evaluation" / "same.jsonl").read_text() == "published as made\n"
    assert (fresh.out / "evaluation" / "redrawn.jsonl").read_text() == "as made\n"  # the archive's, as the job made it
    assert {m["job"] for _, m in manifests(fresh.out, ("evaluation",))} == {"same", "redrawn"}

    cpu = Pipeline(get_scale("cpu"), tmp_path / "cpu", archive=REPO_ROOT / "leaderboards/reproduction/cpu/archive",
                   progress=False, log=lambda _: None)
    assert cpu.published is not None and cpu.restore() == len(cpu.finished_manifests()) == 49


def test_the_tables_and_publish_jobs_are_keyed_by_the_code_that_renders_them(tmp_path, monkeypatch):
    """A change to the code that writes the tables, the published folder or the scaling report makes
    those jobs again although the records they read are the same."""
    from unidex_bench.reproduction import pipeline, scaling
    from unidex_bench.reproduction.scaling import ScalingCurve
    from unidex_bench.reproduction.scaling import get_scale as scaling_scale
    from unidex_bench.utils.provenance import source_sha256

    assert source_sha256("unidex_bench.evaluation.stats") == source_sha256("unidex_bench.evaluation.stats")
    assert source_sha256("unidex_bench.evaluation.stats") != source_sha256("unidex_bench.evaluation.results")
    with pytest.raises(ValueError, match="no source"):
        source_sha256("unidex_bench.no_such_module")

    def keys():
        pipe = Pipeline(get_scale("cpu"), tmp_path / "cpu")
        curve = ScalingCurve(scaling_scale("cpu"), tmp_path / "curve", progress=False)
        return (pipe.jobs("tables")[0].key, pipe.jobs("publish")[0].key, pipe.jobs("evaluation")[0].key,
                curve._report_job().key, curve._publish_job().key)

    before = keys()
    assert Pipeline(get_scale("cpu"), tmp_path / "cpu").jobs("tables")[0].inputs["code"] == source_sha256(*pipeline.TABLES_CODE)
    monkeypatch.setattr(pipeline, "source_sha256", lambda *modules: "edited")
    monkeypatch.setattr(scaling, "source_sha256", lambda *modules: "edited")
    after = keys()
    assert [a != b for a, b in zip(before, after)] == [True, True, False, True, True]  # an evaluation's stays


def test_a_regenerated_dataset_card_goes_beside_the_first_never_over_it(tmp_path, monkeypatch):
    """The archive keeps the first dataset card; a regeneration with other trajectories writes its card in
    dataset/regenerated/<n>/ once per content, a regeneration the same bit for bit writes none; publishing
    puts the first card at dataset/ and the later ones beside it, even when the archive's first card is the
    published copy (dropped from the archive as a duplicate)."""
    from unidex_bench.reproduction import pipeline

    pipe = Pipeline(tiny_scale(), tmp_path / "run", archive=tmp_path / "archive", progress=False)

    def card_here(content: str, cpu: str) -> None:
        atomic = pipe.out / "dataset"
        atomic.mkdir(parents=True, exist_ok=True)
        (atomic / "dataset_card.json").write_text(json.dumps(dict(cpu=cpu, objects=[dict(object_id=OBJ, content_sha256=content)])))
        (atomic / "README.md").write_text(f"collected on {cpu}")

    first_card = tmp_path / "archive" / "files" / "dataset" / "dataset_card.json"
    card_here("aaa", "EPYC")
    assert pipe.archive_dataset_card(False, {}) == first_card
    card_here("aaa", "Xeon")  # the same trajectories on another processor
    assert pipe.archive_dataset_card(True, dict(different=[])) is None
    card_here("bbb", "Xeon")
    beside = pipe.archive_dataset_card(True, dict(different=[OBJ]))
    assert beside == tmp_path / "archive" / "files" / "dataset" / "regenerated" / "1" / "dataset_card.json"
    assert pipe.archive_dataset_card(True, dict(different=[OBJ])) == beside  # the same content once
    card_here("ccc", "Xeon")
    assert pipe.archive_dataset_card(True, dict(different=[OBJ])).parent.name == "2"
    assert json.loads(first_card.read_text())["cpu"] == "EPYC"

    dest = tmp_path / "published"
    (pipe.archive / "manifests").mkdir()  # (an archive of jobs: publishing drops its duplicates)
    def publish(out, d, archived):  # as tables.publish does with the card: this machine's, over the published one
        (d / "dataset").mkdir(parents=True, exist_ok=True)
        (d / "dataset" / "dataset_card.json").write_text((out / "dataset" / "dataset_card.json").read_text())
        return {}

    monkeypatch.setattr(pipeline, "publish", publish)
    for _ in range(2):  # the second time the archive holds no copy of the first card: it is the published one
        pipe._publish(dest, [])
        assert json.loads((dest / "dataset" / "dataset_card.json").read_text())["cpu"] == "EPYC"
        assert (dest / "dataset" / "README.md").read_text() == "collected on EPYC"
        assert [json.loads((dest / "dataset" / "regenerated" / n / "dataset_card.json").read_text())["objects"][0]["content_sha256"]
                for n in ("1", "2")] == ["bbb", "ccc"]
        assert not (pipe.archive / "files" / "dataset" / "dataset_card.json").exists()  # dropped as a duplicate
