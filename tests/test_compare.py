"""`unidex-bench compare`: records of two policies paired trial by trial."""

import json

import pytest

from unidex_bench.cli import main
from unidex_bench.evaluation.compare import compare_records


def write(folder, name, outcomes, references="synthesized-v3", task_version=3, obj="021_bleach_cleanser", refs=None):
    records = folder / f"{name}.jsonl"
    extra = lambda i: {} if refs is None else dict(reference_index=refs[i])
    records.write_text("".join(json.dumps(dict(key=f"{obj}/1000003/{i}", object_id=obj, success_once=ok, **extra(i))) + "\n"
                               for i, ok in enumerate(outcomes)))
    identity = dict(policy=dict(name=name), task=dict(version=task_version), protocol=dict(version=2),
                    references=dict(id=references))
    (folder / f"{name}.identity.json").write_text(json.dumps(identity))
    return records


def test_pairs_trials_by_key_and_counts_the_discordant_ones(tmp_path, capsys):
    a = write(tmp_path, "replay", [True, True, False, False, True])
    b = write(tmp_path, "specialist", [True, False, True, True, True, True])  # one more trial than A
    result = compare_records(a, b)
    s = result["all"]
    assert (s["trials"], s["a"], s["b"], s["only_a"], s["only_b"]) == (5, 3, 4, 1, 2)
    assert s["p_value"] == pytest.approx(1.0)  # 1 against 2 is no evidence
    assert result["unshared"] == dict(a=0, b=1)
    # the command prints the table and writes the same result as JSON
    main(["compare", str(a), str(b), "--json", str(tmp_path / "cmp.json")])
    assert "021_bleach_cleanser" in capsys.readouterr().out
    assert json.loads((tmp_path / "cmp.json").read_text())["all"]["only_b"] == 2


def test_refuses_records_that_are_not_the_same_trials(tmp_path):
    a = write(tmp_path, "a", [True])
    with pytest.raises(ValueError, match="task version"):
        compare_records(a, write(tmp_path, "b", [True], task_version=2))
    other_set = write(tmp_path, "c", [False], references="scripted-v1")
    with pytest.raises(ValueError, match="allow-other-references"):
        compare_records(a, other_set)
    assert compare_records(a, other_set, allow_other_references=True)["all"]["only_a"] == 1
    with pytest.raises(ValueError, match="share no trial"):
        compare_records(a, write(tmp_path, "d", [True], obj="025_mug"))


def test_splits_the_pairs_by_reference_where_the_records_name_it(tmp_path, capsys):
    refs = [0, 4, 4, 1, 4]
    a = write(tmp_path, "replay", [True, False, False, True, False], refs=refs)
    b = write(tmp_path, "specialist", [True, True, False, True, True], refs=refs)
    by_ref = compare_records(a, b)["references_by_index"]["021_bleach_cleanser"]
    assert sorted(by_ref) == ["0", "1", "4"]
    four = by_ref["4"]
    assert (four["trials"], four["a"], four["b"], four["only_a"], four["only_b"]) == (3, 0, 2, 0, 2)
    main(["compare", str(a), str(b)])
    assert "  reference 4" in capsys.readouterr().out
    # older records without the field: no split
    old = write(tmp_path, "old", [True] * 5)
    assert compare_records(a, old)["references_by_index"] == {}


def test_warns_when_the_records_were_made_on_different_cpus(tmp_path, capsys):
    for name, device in (("intel", "cpu: Intel(R) Xeon(R) Processor, 2 cores"), ("amd", "cpu: AMD EPYC, 2 cores")):
        (tmp_path / "records").mkdir(exist_ok=True)
        write(tmp_path / "records", name, [True, False])
        (tmp_path / "runs").mkdir(exist_ok=True)
        (tmp_path / "runs" / f"{name}.json").write_text(json.dumps(dict(config=dict(device=device))))
    result = compare_records(tmp_path / "records" / "intel.jsonl", tmp_path / "records" / "amd.jsonl")
    assert "different devices" in result["warning"] and result["devices"][1].startswith("cpu: AMD")
    main(["compare", str(tmp_path / "records" / "intel.jsonl"), str(tmp_path / "records" / "amd.jsonl")])
    assert "warning: made on different devices" in capsys.readouterr().out
    # one device, or a run file missing: no warning
    assert compare_records(tmp_path / "records" / "intel.jsonl", tmp_path / "records" / "intel.jsonl")["warning"] is None
    assert compare_records(write(tmp_path, "bare", [True, True]), tmp_path / "records" / "amd.jsonl")["warning"] is None
