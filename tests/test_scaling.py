"""The data-scaling curve end to end on one object at test size: nested demonstrations, every point
trained, selected on training seeds and evaluated beside replay and the teacher on the same trials, the
report from the records, and a fresh machine that restores the results from the archive instead of
training again."""

import json
import shutil

import pytest

from unidex_bench.reproduction.scaling import ScalingCurve, ScalingScale, get_scale

OBJ = "005_tomato_soup_can"
TINY = ScalingScale("test", baselines=("act_state_contact",), per_object=(1, 2), steps=2, longer=2, snapshot_every=2,
                    selection_trials=1, eval_trials=1, eval_trials_unseen=0, objects=(OBJ,), unseen_objects=(),
                    teachers={OBJ: "reference_replay"}, task_version=4, references="scripted-v1",
                    verification_rollouts=1, workers=1, notes=("test size",))


@pytest.fixture(scope="module")
def curve(tmp_path_factory):
    root = tmp_path_factory.mktemp("scaling")
    c = ScalingCurve(TINY, root / "out", archive=root / "archive", progress=False, log=lambda _: None)
    c.run()
    return c


def test_every_point_is_trained_on_nested_demonstrations_selected_and_reported(curve):
    labels = [curve.label(p) for p in curve.points()]
    assert labels == ["act_state_contact_1per_object", "act_state_contact_2per_object",
                      "act_state_contact_2per_object_4steps"]
    kept = [e["episode_seed"] for e in json.loads((curve.out / "dataset" / OBJ / "shard_000.json").read_text())["episodes"]]
    for label, n, steps in zip(labels, (1, 2, 2), (2, 2, 4)):
        config = json.loads((curve.out / "runs" / label / "config.json").read_text())["training"]
        assert config["step"] == steps and config["dataset"]["per_object"] == n
        assert config["dataset"]["trajectories"] == n  # the first n kept (val_fraction keeps them all in train)
    first = json.loads((curve.out / "runs" / labels[0] / "config.json").read_text())["training"]["dataset"]
    assert first["trajectories"] == 1 and len(kept) == 2
    # each count's first N are hashed, so a published dataset of N per object can be checked against them
    from unidex_bench.specialists.collect import trajectories_sha256

    prefixes = curve.finished("demonstrations", OBJ)["outputs"]["prefix_sha256"]
    assert prefixes["2"] == trajectories_sha256(curve.out / "dataset" / OBJ) != prefixes["1"]
    assert prefixes["1"] == trajectories_sha256(curve.out / "dataset" / OBJ, limit=1)
    # the final snapshot is the last checkpoint: selection scores it once
    rows = json.loads((curve.out / "runs" / labels[2] / "selection" / "selection.json").read_text())["checkpoints"]
    assert [r["checkpoint"] for r in rows] == ["step_000002_not_ensembled", "step_000002_ensembled",
                                               "last_not_ensembled", "last_ensembled"]
    report = json.loads((curve.out / "report" / "scaling.json").read_text())
    assert [r["point"] for r in report["points"]] == labels
    from unidex_bench.baselines.dataset import is_validation

    for r, n in zip(report["points"], (1, 2, 2)):
        # the grasp modes ran on the point's own validation split of its first n demonstrations
        assert r["seen"]["trials"] == 1 and r["modes"]["trajectories"] == sum(is_validation(OBJ, k, 0.1) for k in kept[:n])
        assert set(r["compute_s"]) == {"training", "selection", "evaluation", "modes"}
    assert report["reference_replay"]["trials"] == 1 and report["teachers"]["trials"] == 1
    md = (curve.out / "report" / "scaling.md").read_text()
    assert "| act_state_contact_2per_object_4steps | 2 | 4 |" in md and (curve.out / "report" / "scaling.png").is_file()
    # each evaluation ran on the task version and reference set the demonstrations came from
    identity = json.loads((curve.out / "evaluation" / "records" / f"{labels[0]}_selected.identity.json").read_text())
    assert identity["task"]["version"] == 4 and identity["references"]["id"] == "scripted-v1"


def test_a_second_run_does_nothing_and_a_fresh_machine_restores_the_results_without_training(curve, tmp_path):
    before = {p: p.stat().st_mtime_ns for p in (curve.out / "manifests").rglob("*.json")}
    curve.run()
    assert {p: p.stat().st_mtime_ns for p in (curve.out / "manifests").rglob("*.json")} == before
    fresh = ScalingCurve(TINY, tmp_path / "fresh", archive=curve.archive, progress=False, log=lambda _: None)
    fresh.run()
    # the budget written before the first job travels with the archive, unchanged
    assert (tmp_path / "fresh" / "plan.md").read_bytes() == (curve.out / "plan.md").read_bytes() == \
        (curve.archive / "plan.md").read_bytes()
    assert not (tmp_path / "fresh" / "runs").exists() or not any((tmp_path / "fresh" / "runs").rglob("model.safetensors"))
    assert not (tmp_path / "fresh" / "dataset").exists()  # nothing to collect: every point's records are archived
    a = json.loads((curve.out / "report" / "scaling.json").read_text())["points"]
    b = json.loads((tmp_path / "fresh" / "report" / "scaling.json").read_text())["points"]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "compute_s"} for r in rows]
    assert strip(a) == strip(b)


def test_the_cpu_scale_plans_the_issue_points_and_unknown_points_are_refused(tmp_path):
    cpu = ScalingCurve(get_scale("cpu"), tmp_path / "cpu", progress=False)
    labels = [cpu.label(p) for p in cpu.points()]
    assert len(labels) == 12 and "act_pcd_contact_200per_object_15000steps" in labels
    assert all(json.loads(json.dumps(cpu.config(p)))["train"]["steps"] in (5000, 15000) for p in cpu.points())
    with pytest.raises(ValueError, match="no point named act_pcd_contact_7per_object"):
        cpu.run(only_points=["act_pcd_contact_7per_object"])
    with pytest.raises(ValueError, match="unknown scaling scale"):
        get_scale("gpu")


def test_a_point_trained_again_on_a_fresh_machine_is_selected_afresh_and_scores_the_same(curve, tmp_path):
    """One evaluation missing from the archive: the fresh machine collects, trains that point again, scores
    its checkpoints afresh instead of resuming the other machine's selection records, and evaluates."""

    label = curve.label(curve.points()[0])
    archive = tmp_path / "archive"
    shutil.copytree(curve.archive, archive)
    gone = f"{label}_selected"
    (archive / "manifests" / "evaluation" / f"{gone}.json").unlink()
    for f in (archive / "files" / "evaluation").rglob(f"{gone}.*"):
        f.unlink()
    demos = (archive / "manifests" / "demonstrations" / f"{OBJ}.json").read_text()
    fresh = ScalingCurve(TINY, tmp_path / "fresh", archive=archive, progress=False, log=lambda _: None)
    fresh.run(only_points=[label])
    assert (fresh.out / "runs" / label / "model.safetensors").is_file()
    # the demonstrations the point trains on (its first 1 per object) were rebuilt from the archived kept
    # seeds, the same bits, and the archive's manifest (the collection's commit and counts) stands as it was
    from unidex_bench.specialists.collect import kept_seeds, trajectories_sha256

    rebuilt = fresh.finished("demonstrations", OBJ)["outputs"]
    assert rebuilt["regenerated"]["same_as_recorded"] and rebuilt["regenerated"]["kept"] == 1
    assert kept_seeds(fresh.out / "dataset" / OBJ) == kept_seeds(curve.out / "dataset" / OBJ)[:1]
    assert trajectories_sha256(fresh.out / "dataset" / OBJ) == trajectories_sha256(curve.out / "dataset" / OBJ, 1)
    assert (archive / "manifests" / "demonstrations" / f"{OBJ}.json").read_text() == demos
    # a point on more of them rebuilds the rest, resuming
    assert not all(fresh.is_done(j) for j in fresh._demonstrations_jobs(2))
    fresh.run_job(fresh._demonstrations_jobs(2)[0])
    assert fresh.kept_here(OBJ) == 2
    assert trajectories_sha256(fresh.out / "dataset" / OBJ) == trajectories_sha256(curve.out / "dataset" / OBJ)
    # the other machine's selection records went aside, and the checkpoints trained here were scored
    assert list((fresh.out / "stale" / "runs" / label).glob("selection.stale-*"))
    assert (fresh.out / "runs" / label / "selected" / "model.safetensors").is_file()
    assert fresh.current(next(j for j in fresh.point_jobs(fresh.points()[0]) if j.stage == "selection"))
    from unidex_bench.runs.records import load_records

    records = lambda c: {k: r["success_once"] for k, r in load_records(
        c.out / "evaluation" / "records" / f"{gone}.jsonl").items()}
    assert records(fresh) == records(curve)  # one processor model: the same weights, the same trials
    other = curve.points()[1]  # a point whose results were restored is not trained
    assert not (fresh.out / "runs" / curve.label(other) / "model.safetensors").exists()


def test_a_teacher_is_found_by_its_sha256_exactly_or_refused(monkeypatch, tmp_path):
    """A published teacher's folder comes from the artifact store by sha256, named relative to the
    repository as demonstrations record it; a float16 copy would collect other demonstrations."""
    from unidex_bench.paths import REPO_ROOT
    from unidex_bench.reproduction import scaling
    from unidex_bench.utils import artifact_store

    folder = REPO_ROOT / "outputs" / "artifacts" / "0123456789abcdef"
    calls = []

    def fake(kind):
        def locate(spec, sha256, restore=False, **_):
            calls.append((spec, sha256, restore))
            return artifact_store.Located(folder, "in git history", kind)
        return locate

    monkeypatch.setattr(artifact_store, "locate", fake("history"))
    assert scaling._teacher_dir(dict(spec="x/specialist", sha256="ab" * 32)) == "outputs/artifacts/0123456789abcdef"
    assert calls == [("x/specialist", "ab" * 32, True)]
    monkeypatch.setattr(artifact_store, "locate", fake("float16"))
    with pytest.raises(FileNotFoundError, match="only a float16 copy"):
        scaling._teacher_dir(dict(spec="x/specialist", sha256="ab" * 32))
    monkeypatch.setattr(artifact_store, "locate", lambda *a, **k: None)
    with pytest.raises(FileNotFoundError, match="fetch the full history"):
        scaling._teacher_dir(dict(spec="x/specialist", sha256="ab" * 32))
    assert scaling._teacher_dir(dict(spec="reference_replay", sha256=None)) == "reference_replay"
    # the cpu scale's teachers are the published reproduction's specialists, by sha256
    teachers = ScalingCurve(get_scale("cpu"), tmp_path, progress=False).teachers()
    assert len(teachers) == 10 and all(len(t["sha256"]) == 64 for t in teachers.values())


def test_a_rebuild_that_differs_from_the_recorded_hashes_goes_aside_and_the_object_is_collected_afresh(curve, tmp_path):
    """Another processor's bits: the rebuilt trajectories do not match the archived prefix hashes, so they
    are not taken for the recorded collection; the object is collected (and verified) again."""

    archive = tmp_path / "archive"
    shutil.copytree(curve.archive, archive)
    path = archive / "manifests" / "demonstrations" / f"{OBJ}.json"
    m = json.loads(path.read_text())
    m["outputs"]["prefix_sha256"]["1"] = "0" * 64  # as another processor's collection would have recorded
    path.write_text(json.dumps(m))
    fresh = ScalingCurve(TINY, tmp_path / "fresh", archive=archive, progress=False, log=lambda _: None)
    job = fresh.jobs("demonstrations")[0]
    fresh.run_job(job)
    assert (fresh.out / "stale" / "dataset" / f"{OBJ}.regenerated-different").is_dir()
    collected = fresh.finished("demonstrations", OBJ)["outputs"]
    assert "regenerated" not in collected and collected["candidates"] >= 2
    assert collected["prefix_sha256"] == curve.finished("demonstrations", OBJ)["outputs"]["prefix_sha256"]
    assert json.loads(path.read_text())["outputs"]["prefix_sha256"]["1"] != "0" * 64  # the archive has the new one


def _archived(curve, tmp_path, edit):
    """A copy of the curve's archive whose demonstrations manifest ``edit`` changes, and a fresh machine on it."""

    archive = tmp_path / "archive"
    shutil.copytree(curve.archive, archive)
    path = archive / "manifests" / "demonstrations" / f"{OBJ}.json"
    m = json.loads(path.read_text())
    edit(m["outputs"])
    path.write_text(json.dumps(m))
    return ScalingCurve(TINY, tmp_path / "fresh", archive=archive, progress=False, log=lambda _: None), path


def test_a_record_of_fewer_kept_seeds_is_rebuilt_and_collected_on_from_its_counts(curve, tmp_path):
    """A collection archived at 1 per object, asked for 2 on a fresh machine: the first is rebuilt from its
    kept seed and checked against its hash, then collection goes on from the recorded candidate counts,
    and the result is the same collection as one made at 2 from the start."""
    from unidex_bench.specialists.collect import COLLECT_SEED_BASE, kept_seeds, trajectories_sha256

    full = curve.finished("demonstrations", OBJ)["outputs"]

    def one(o):
        o.update(kept=1, kept_seeds=o["kept_seeds"][:1], prefix_sha256={"1": o["prefix_sha256"]["1"]})
        o["next_candidate"] = o["candidates"] = o["kept_seeds"][0] - COLLECT_SEED_BASE + 1

    fresh, _ = _archived(curve, tmp_path, one)
    # (the 2-per-object point's demonstrations and nothing else, although its results are archived)
    fresh.run(only_points=["act_state_contact_2per_object"], demonstrations_only=True)
    assert not any(fresh.out.rglob("model.safetensors")) and not (fresh.out / "report").exists()
    out = fresh.finished("demonstrations", OBJ)["outputs"]
    assert out["rebuilt_from_kept_seeds"]["kept"] == 1 and "regenerated" not in out
    assert out["kept_seeds"] == full["kept_seeds"] == kept_seeds(fresh.out / "dataset" / OBJ)
    assert out["prefix_sha256"] == full["prefix_sha256"]
    assert (out["next_candidate"], out["candidates"]) == (full["next_candidate"], full["candidates"])
    assert trajectories_sha256(fresh.out / "dataset" / OBJ) == trajectories_sha256(curve.out / "dataset" / OBJ)


def test_a_collection_recorded_without_kept_seeds_is_collected_again_compared_and_kept_beside(curve, tmp_path):
    """An archived collection from before kept seeds were recorded: a fresh machine collects the object
    again, and the new manifest (which the archive now holds) keeps the earlier one's record and says
    which of its prefix hashes came out the same."""
    fresh, path = _archived(curve, tmp_path, lambda o: o.pop("kept_seeds"))
    fresh.run_job(fresh._demonstrations_jobs(1)[0])
    out = fresh.finished("demonstrations", OBJ)["outputs"]
    earlier = out["earlier_collection"]
    assert out["kept"] == 1 and earlier["kept"] == 2 and earlier["same_prefixes"] == ["1"]
    assert earlier["different_prefixes"] == [] and earlier["prefix_sha256"]["2"] == \
        curve.finished("demonstrations", OBJ)["outputs"]["prefix_sha256"]["2"]
    archived = json.loads(path.read_text())["outputs"]
    assert archived["kept_seeds"] == out["kept_seeds"] and archived["earlier_collection"] == earlier
    # asked for more later, the record of the earlier collection is carried on, and compared again
    fresh.run_job(fresh._demonstrations_jobs(2)[0])
    again = fresh.finished("demonstrations", OBJ)["outputs"]["earlier_collection"]
    assert again["same_prefixes"] == ["1", "2"] and again["kept"] == 2


def test_the_report_shows_the_curve_so_far_while_points_are_still_to_run(curve, tmp_path):
    """A point whose evaluation is not in: the report of the others is written (no training), names the
    point still to run, and a goal point not yet run is 'not measured', never met or missed."""

    from unidex_bench.reproduction.scaling_report import format_markdown, goals

    archive = tmp_path / "archive"
    shutil.copytree(curve.archive, archive)
    last = curve.label(curve.points()[-1])
    (archive / "manifests" / "evaluation" / f"{last}_selected.json").unlink()
    fresh = ScalingCurve(TINY, tmp_path / "fresh", archive=archive, progress=False, log=lambda _: None)
    fresh.restore_jobs()
    report = fresh._report_job()
    assert report.waits_for is None
    fresh.run_job(report)
    result = json.loads((fresh.out / "report" / "scaling.json").read_text())
    assert [r["point"] for r in result["points"]] == [curve.label(p) for p in curve.points()[:-1]]
    assert result["points_to_run"] == [last] and not any(fresh.out.rglob("model.safetensors"))
    assert f"The curve so far: 2 of 3 points.** Still to run: `{last}`" in (fresh.out / "report" / "scaling.md").read_text()
    # the goal belongs to PCD+Contact at the largest count: in the plan, not run, so not measured
    with_goal = ScalingCurve(ScalingScale("goal", baselines=("act_pcd_contact",), per_object=(1, 2), steps=2, longer=None,
                                          objects=(OBJ,), unseen_objects=(), teachers={OBJ: "reference_replay"}),
                             tmp_path / "goal", progress=False)
    found = goals(with_goal, [])
    assert found == [dict(point="act_pcd_contact_2per_object", measured=False)]
    assert "**not measured yet**" in format_markdown(with_goal, dict(result, points=[], goals=found))


def test_publishing_copies_the_records_and_writes_the_folder_page_from_the_report(curve, tmp_path):
    # (on a copy of the archive: publishing drops from it what the board holds, and other tests read it)
    archive = tmp_path / "archive"
    shutil.copytree(curve.archive, archive)
    before = sorted(str(p.relative_to(archive)) for p in archive.rglob("*") if p.is_file())
    curve = ScalingCurve(TINY, curve.out, archive=archive, progress=False, log=lambda _: None)
    out = curve.publish(tmp_path / "board")
    board = tmp_path / "board"
    page = (board / "README.md").read_text()
    assert page.startswith("# Data-scaling curve, scale test") and "## How this was made" in page
    assert page.startswith((curve.out / "report" / "scaling.md").read_text())
    label = curve.label(curve.points()[0])
    assert (board / "evaluation" / "records" / f"{label}_selected.jsonl").read_bytes() == \
        (curve.out / "evaluation" / "records" / f"{label}_selected.jsonl").read_bytes()
    assert (board / "selections" / f"{label}.json").is_file() and "README.md" in out["copied"]
    assert not list((board / "manifests").rglob("*.started.json"))  # only finished jobs' manifests
    # the archive keeps no byte-identical copy of what the board holds, and names the board instead
    assert out["archive_duplicates_dropped"] > 0
    assert json.loads((archive / "published.json").read_text()) == {"published": "../board"}
    kept = [p for p in archive.rglob("*") if p.is_file() and p.name != "published.json"]
    for p in kept:
        twin = board / p.relative_to(archive / "files") if p.is_relative_to(archive / "files") else board / p.relative_to(archive)
        assert not (twin.is_file() and twin.read_bytes() == p.read_bytes()), f"{p} is kept twice"
    assert len(kept) < len(before)
    # a fresh machine restores the same results from the archive and the board together, training nothing
    fresh = ScalingCurve(TINY, tmp_path / "fresh", archive=archive, progress=False, log=lambda _: None)
    fresh.run()
    assert not (tmp_path / "fresh" / "dataset").exists()
    a = json.loads((curve.out / "report" / "scaling.json").read_text())["points"]
    b = json.loads((tmp_path / "fresh" / "report" / "scaling.json").read_text())["points"]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "compute_s"} for r in rows]
    assert strip(a) == strip(b)
    assert (tmp_path / "fresh" / "plan.md").read_bytes() == (curve.out / "plan.md").read_bytes()
