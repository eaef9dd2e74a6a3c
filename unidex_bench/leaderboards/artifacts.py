"""Which published rows can be re-run from what the repository holds: the artifact inventory.

For every published run file (``leaderboards/**/runs/*.json``) the policy behind it is one of:
- ``built-in``: reference replay or random, nothing to store;
- ``in the repository``: its checkpoint is at the recorded path with the recorded sha256, so
  ``unidex-bench verify`` can re-run it;
- ``changed``: a checkpoint is at that path, but not the one that made the records;
- ``missing``: no checkpoint at that path; the row can only be regenerated from its recipe (the
  training command and data the run's provenance names), or restored from an outside store.
Also listed: whether the run's trial-key secret is published (protocol >= 3; older runs keyed their
policies by the seeds) and the bytes each checkpoint takes in git, against the size budget.
"""

from __future__ import annotations

import json
from pathlib import Path

from unidex_bench.evaluation.policy import BUILTIN
from unidex_bench.evaluation.runner import trial_key_secret_path
from unidex_bench.paths import REPO_ROOT, atomic_write_text, file_sha256

SIZE_BUDGET_MB_PER_YEAR = 60
FLOAT16_MEASUREMENT = Path("leaderboards/task_versions/specialists/float16/float16_artifacts.md")  # what git may take for checkpoints per year; beyond it, rows name a recipe instead


def _tracked(path: Path, root: Path) -> bool:
    """In git (a checkpoint under outputs/ exists only on the machine that made it); True outside a checkout."""
    import subprocess

    if not (root / ".git").exists():
        return True
    done = subprocess.run(["git", "-C", str(root), "ls-files", "--error-unmatch", str(path.resolve().relative_to(root.resolve()))],
                          capture_output=True)
    return done.returncode == 0


def _checkpoint_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.is_dir() else path.stat().st_size


def artifact_status(run_file: Path, root: Path = REPO_ROOT) -> dict:
    """The inventory row of one published run file."""
    result = json.loads(Path(run_file).read_text())
    meta = result.get("policy", {})
    spec = str(meta.get("spec", meta.get("name", "")))
    row = dict(run=result.get("run", Path(run_file).stem), file=str(Path(run_file).relative_to(root)),
               policy=meta.get("name", "?"), spec=spec, protocol=result.get("config", {}).get("protocol", {}).get("version", 1),
               mb=0.0)
    records = Path(run_file).parent.parent / "records" / f"{row['run']}.jsonl"
    row["trial_keys"] = "published" if trial_key_secret_path(records).is_file() else ("seeds (protocol <= 2)" if row["protocol"] <= 2 else "missing")
    if spec in BUILTIN or (meta.get("name") in BUILTIN and not meta.get("checkpoint_sha256")):
        return dict(row, status="built-in")
    if spec.startswith(("ws://", "wss://")):
        return dict(row, status="remote (the submitter's server)")
    path = Path(spec) if Path(spec).is_absolute() else root / spec
    weights = path / "model.safetensors" if path.is_dir() else path
    if not weights.is_file() or not _tracked(weights, root):
        return dict(row, status="missing")
    row["mb"] = round(_checkpoint_bytes(path) / 2**20, 2)
    recorded = meta.get("checkpoint_sha256")
    if recorded and file_sha256(weights) != recorded:
        return dict(row, status="changed")
    return dict(row, status="in the repository")


def inventory(root: Path = REPO_ROOT) -> list[dict]:
    return [artifact_status(f, root) for f in sorted((root / "leaderboards").rglob("runs/*.json"))]


def write_inventory(out: Path = REPO_ROOT / "leaderboards" / "ARTIFACTS.md", root: Path = REPO_ROOT) -> Path:
    import pandas as pd

    rows = inventory(root)
    table = pd.DataFrame(rows)
    counts = table.status.value_counts().to_dict() if len(table) else {}
    stored = table[table.status == "in the repository"]
    unique_mb = stored.drop_duplicates("spec").mb.sum() if len(stored) else 0.0
    lines = ["# Published rows and the artifacts behind them", "",
             "Written by `unidex-bench artifacts` from every published run file; `unidex-bench verify` can re-run "
             "a row whose policy is built-in or in the repository. Rows whose checkpoint is missing can only be "
             "regenerated from their recipe (the command and data in their provenance).", "",
             "Counts: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + ".", "",
             f"Checkpoints in the repository behind these rows: {len(stored.drop_duplicates('spec'))}, "
             f"{unique_mb:.1f} MB (the size budget for checkpoints in git: {SIZE_BUDGET_MB_PER_YEAR} MB a year; "
             "beyond it a row names its recipe instead of storing its weights).", "",
             table.drop(columns=["file"]).to_markdown(index=False) if len(table) else "No published runs.", ""]
    measured = root / FLOAT16_MEASUREMENT
    if measured.is_file():
        lines += ["## Float16 weights", "",
                  f"Whether float16 weight matrices keep a row inside its published interval, measured trial by trial "
                  f"(`{FLOAT16_MEASUREMENT.parent}`, `scripts/float16_artifacts.py`):", "", measured.read_text(), ""]
    atomic_write_text(out, "\n".join(lines))
    return out
