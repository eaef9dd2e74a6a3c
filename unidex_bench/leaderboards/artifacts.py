"""Which published rows can be re-run from what the repository holds: the artifact inventory and the
size budget (the store itself is ``unidex_bench.utils.artifact_store``).

For every published run file (``leaderboards/**/runs/*.json``), and every run file of the tuning runs kept
in ``experiments/``, the policy behind it is one of:
- ``built-in``: reference replay or random, nothing to store; ``remote``: the submitter's server;
- ``in the checkout``: its weights (found by sha256, at the recorded path or elsewhere), re-checked
  trial for trial by ``unidex-bench verify``;
- ``in git history``: pruned from the checkout to the budget; a full clone restores them exactly;
- ``float16 copy``: only a float16 copy is kept; ``verify`` re-checks the row by how many trials flip
  (float16 flips 5.2% of trials, measured on the rows it serves);
- ``regenerable``: no weights, but a published pipeline manifest names the recipe (configuration,
  dataset key, code commit) that trained them;
- ``missing``: none of these; only the evaluation command in the run's provenance remains.
Also listed: whether the run's trial-key secret is published (protocol >= 3; older runs keyed their
policies by the seeds).
"""

from __future__ import annotations

import json
from pathlib import Path

from unidex_bench.evaluation.policy import BUILTIN
from unidex_bench.paths import REPO_ROOT, atomic_write_text
from unidex_bench.runs.records import trial_key_secret_path
from unidex_bench.utils.artifact_store import (SIZE_BUDGET_MB_PER_YEAR, budget_mb, checkout_checkpoint_mb, locate,
                                               recipes)

FLOAT16_MEASUREMENT = Path("leaderboards/task_versions/specialists/float16/float16_artifacts.md")
# where run files are kept: the boards, and the tuning runs the documentation cites (never on the boards)
PUBLISHED_FOLDERS = ("leaderboards", "experiments")


def artifact_status(run_file: Path, root: Path = REPO_ROOT, known_recipes: dict | None = None) -> dict:
    """The inventory row of one published run file."""
    result = json.loads(Path(run_file).read_text())
    meta = result.get("policy", {})
    spec = str(meta.get("spec", meta.get("name", "")))
    row = dict(run=result.get("run", Path(run_file).stem), file=str(Path(run_file).relative_to(root)),
               policy=meta.get("name", "?"), protocol=result.get("config", {}).get("protocol", {}).get("version", 1),
               where="", recipe="")
    records = Path(run_file).parent.parent / "records" / f"{row['run']}.jsonl"
    row["trial_keys"] = "published" if trial_key_secret_path(records).is_file() else ("seeds (protocol <= 2)" if row["protocol"] <= 2 else "missing")
    if spec in BUILTIN or (meta.get("name") in BUILTIN and not meta.get("checkpoint_sha256")):
        return dict(row, status="built-in")
    if spec.startswith(("ws://", "wss://")):
        return dict(row, status="remote (the submitter's server)")
    sha = meta.get("checkpoint_sha256")
    found = locate(spec, sha, root, tracked_only=True)
    recipe = (known_recipes if known_recipes is not None else recipes(root)).get(sha) if sha else None
    if recipe:
        row["recipe"] = f"{recipe['manifest']} (dataset {recipe['dataset']}, code {str(recipe['code_commit'])[:10]})"
    if found is None:
        return dict(row, status="regenerable" if recipe else "missing", where=f"recorded at {spec}")
    status = {"history": "in git history", "float16": "float16 copy"}.get(found.kind, "in the checkout")
    return dict(row, status=status, where=found.how)


def inventory(root: Path = REPO_ROOT) -> list[dict]:
    known = recipes(root)
    return [artifact_status(f, root, known) for folder in PUBLISHED_FOLDERS
            for f in sorted((root / folder).rglob("runs/*.json"))]


def budget_report(root: Path = REPO_ROOT) -> dict:
    """The checkout's checkpoint files against the budget: ``ok``, ``mb``, ``budget_mb``, ``files``."""
    files = checkout_checkpoint_mb(root)
    total = round(sum(files.values()), 2)
    return dict(ok=total <= budget_mb(), mb=total, budget_mb=budget_mb(), files=files)


def write_inventory(out: Path = REPO_ROOT / "leaderboards" / "ARTIFACTS.md", root: Path = REPO_ROOT) -> Path:
    import pandas as pd

    rows = inventory(root)
    table = pd.DataFrame(rows)
    counts = table.status.value_counts().to_dict() if len(table) else {}
    budget = budget_report(root)
    lines = ["# Published rows and the artifacts behind them", "",
             "Written by `unidex-bench artifacts` from every published run file. Weights are found by the sha256 "
             "their run recorded (`unidex_bench/utils/artifact_store.py`): in the checkout, in git history (pruned "
             "to the size budget; `unidex-bench artifacts --restore` or `verify` brings them back in a full clone), "
             "or as a float16 copy (re-checked by how many trials flip). A `regenerable` row names the pipeline manifest whose "
             "configuration, dataset key and code commit trained its weights; a `missing` row keeps only its "
             "evaluation command.", "",
             "Counts: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + ".", "",
             "## Size budget", "",
             f"The checkout may hold {SIZE_BUDGET_MB_PER_YEAR} MB of checkpoints for every year of the project begun "
             f"(now {budget['budget_mb']:.0f} MB); `unidex-bench artifacts --check` fails beyond it. It holds "
             f"**{budget['mb']:.1f} MB** ({'within' if budget['ok'] else 'OVER'} the budget). Git history also keeps "
             "everything pruned (see `leaderboards/artifacts/history.json`), so a full clone is larger than the checkout.", "",
             "| checkpoint in the checkout | MB |", "|---|---|",
             *[f"| {p} | {mb} |" for p, mb in sorted(budget["files"].items())], "",
             "## Rows", "",
             table.drop(columns=["file"]).to_markdown(index=False) if len(table) else "No published runs.", ""]
    measured = root / FLOAT16_MEASUREMENT
    if measured.is_file():
        lines += ["## Float16 weights", "",
                  f"Whether float16 weight matrices keep a row inside its published interval, measured trial by trial "
                  f"(`{FLOAT16_MEASUREMENT.parent}`, `scripts/float16_artifacts.py`):", "", measured.read_text(), ""]
    atomic_write_text(out, "\n".join(lines))
    return out
