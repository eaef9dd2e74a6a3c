"""The artifact store: the weights behind published rows, found by their sha256 wherever the repository
keeps them, and the size budget for what the checkout holds.

A run file records its checkpoint by a path (often one under ``outputs/`` on the machine that made it, or
that machine's absolute path) and by the sha256 of its ``model.safetensors``. The path may be gone; the
sha256 names the weights. They are found, best first:

- **in the checkout**: any tracked checkpoint folder whose ``model.safetensors`` has that sha256;
- **in git history**: weights taken out of the checkout to keep it within the size budget are listed in
  ``leaderboards/artifacts/history.json`` with the last commit that holds them. A full clone restores
  them byte for byte (``unidex-bench artifacts --restore``, or ``verify`` does it itself) into
  ``outputs/artifacts/``; a shallow clone has no such commit and cannot;
- **as a float16 copy**: a tracked checkpoint whose ``config.json`` says ``float16_of: <sha256>``; it
  re-checks a row by how many trials flip, not trial for trial (float16 flips 5.2% of trials, measured
  in ``leaderboards/task_versions/specialists/float16/``).

Git is the store because nothing may be downloaded at run time beyond the package registries. The budget
(``SIZE_BUDGET_MB_PER_YEAR`` for every year since ``PROJECT_START``) bounds the checkpoints a checkout
holds; history keeps what was pruned, so a full clone still carries it.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import subprocess
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from unidex_bench.paths import REPO_ROOT, atomic_write_bytes, atomic_write_text, file_sha256

SIZE_BUDGET_MB_PER_YEAR = 60
PROJECT_START = dt.date(2026, 12, 12)  # the repository's first commit
HISTORY = Path("leaderboards/artifacts/history.json")
RESTORED = Path("outputs/artifacts")  # where weights restored from history are written (not tracked)
CHECKPOINT_SUFFIXES = (".safetensors", ".pt", ".pth", ".ckpt")
WEIGHTS = "model.safetensors"


def _git(root: Path, *args: str, text: bool = True, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=text, check=check)


def in_checkout(root: Path) -> bool:
    return (Path(root) / ".git").exists()


def tracked_checkpoint_files(root: Path = REPO_ROOT) -> list[Path]:
    """Every checkpoint file git tracks in the checkout (relative paths), present or not."""
    if not in_checkout(root):
        return []
    names = _git(root, "ls-files", "-z").stdout.split("\0")
    return sorted(Path(n) for n in names if n.endswith(CHECKPOINT_SUFFIXES))


@lru_cache(maxsize=None)
def _sha_of(path: str, size: int, mtime_ns: int) -> str:
    return file_sha256(Path(path))


def weights_sha256(path: Path) -> str:
    """sha256 of a weights file, cached by path, size and modification time."""
    st = Path(path).stat()
    return _sha_of(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


def tracked_weights(root: Path = REPO_ROOT) -> dict[str, Path]:
    """sha256 -> the tracked checkpoint folder (relative) holding those weights in the checkout."""
    found = {}
    for rel in tracked_checkpoint_files(root):
        if rel.name == WEIGHTS and (root / rel).is_file():
            found.setdefault(weights_sha256(root / rel), rel.parent)
    return found


def float16_copies(root: Path = REPO_ROOT) -> dict[str, Path]:
    """sha256 of float32 weights -> the tracked folder of their float16 copy."""
    copies = {}
    for folder in tracked_weights(root).values():
        config = root / folder / "config.json"
        if config.is_file():
            of = json.loads(config.read_text()).get("float16_of")
            if of:
                copies.setdefault(of, folder)
    return copies


def history_entries(root: Path = REPO_ROOT) -> dict[str, dict]:
    """sha256 -> {path, commit, mb, rows} of weights pruned from the checkout."""
    path = root / HISTORY
    return {e["sha256"]: e for e in json.loads(path.read_text())["pruned"]} if path.is_file() else {}


def in_history(entry: dict, root: Path = REPO_ROOT) -> bool:
    """Whether this clone holds the commit that has the pruned file (a shallow clone may not)."""
    return in_checkout(root) and _git(root, "cat-file", "-e", f"{entry['commit']}:{entry['path']}",
                                      check=False).returncode == 0


def _is_tracked(path: Path, root: Path) -> bool:
    try:
        rel = Path(path).resolve().relative_to(Path(root).resolve())
    except ValueError:
        return False
    return rel in set(tracked_checkpoint_files(root))


@dataclass(frozen=True)
class Located:
    """Where a row's weights are: ``folder`` to load, ``how`` in words, and ``kind``: "path" (at the recorded
    path), "checkout" (elsewhere in it), "history" (in git history) or "float16" (a float16 copy)."""

    folder: Path
    how: str
    kind: str

    @property
    def exact(self) -> bool:
        """The very bytes the run recorded (all but a float16 copy)."""
        return self.kind != "float16"


def locate(spec: str, sha256: str | None, root: Path = REPO_ROOT, restore: bool = False,
           tracked_only: bool = False) -> Located | None:
    """The checkpoint folder holding the weights a run recorded (``spec``, ``sha256``), or None. With
    ``restore``, weights found only in git history are restored into ``outputs/artifacts/``; with
    ``tracked_only``, weights at the recorded path count only if git tracks them (what every clone has)."""
    path = Path(spec) if Path(spec).is_absolute() else root / spec
    weights = path / WEIGHTS if path.is_dir() or not path.suffix else path
    usable = weights.is_file() and (not tracked_only or _is_tracked(weights, root))
    if usable and (sha256 is None or weights_sha256(weights) == sha256):
        return Located(weights.parent, "at its recorded path", "path")
    if sha256 is None:
        return None
    if sha256 in (stored := tracked_weights(root)):
        return Located(root / stored[sha256], f"in the checkout at {stored[sha256]}", "checkout")
    entry = history_entries(root).get(sha256)
    if entry is not None and in_history(entry, root):
        target = root / RESTORED / sha256[:16]
        where = f"in git history ({entry['commit'][:10]}:{entry['path']})"
        if restore:
            return Located(restore_from_history(entry, target, root), where + ", restored to outputs/artifacts", "history")
        # (the same words whether or not this machine restored it already: the inventory is published)
        return Located(target if (target / WEIGHTS).is_file() else root / Path(entry["path"]).parent, where, "history")
    if sha256 in (copies := float16_copies(root)):
        return Located(root / copies[sha256], f"float16 copy at {copies[sha256]}", "float16")
    return None


def restore_from_history(entry: dict, target: Path, root: Path = REPO_ROOT) -> Path:
    """Write the pruned weights ``entry`` (and their folder's config.json) into ``target``, checked by
    sha256; returns ``target``."""
    target = Path(target)
    if (target / WEIGHTS).is_file() and weights_sha256(target / WEIGHTS) == entry["sha256"]:
        return target
    if not in_history(entry, root):
        raise FileNotFoundError(f"{entry['path']} was pruned from the checkout at {entry['commit'][:10]} and this clone "
                                "does not hold that commit (a shallow clone?): fetch the full history "
                                "(git fetch --unshallow) or regenerate it from its recipe")
    blob = _git(root, "show", f"{entry['commit']}:{entry['path']}", text=False).stdout
    config = (Path(entry["path"]).parent / "config.json").as_posix()
    shown = _git(root, "show", f"{entry['commit']}:{config}", check=False)  # the config that named these weights
    if shown.returncode == 0:
        atomic_write_text(target / "config.json", shown.stdout)
    atomic_write_bytes(target / WEIGHTS, blob)
    if weights_sha256(target / WEIGHTS) != entry["sha256"]:
        raise ValueError(f"the weights restored from {entry['commit'][:10]}:{entry['path']} do not have the recorded "
                         f"sha256 {entry['sha256'][:12]}...: the history entry is wrong")
    return target


def prune(folders: list[Path], why: str, root: Path = REPO_ROOT) -> list[dict]:
    """Take the weights of checkpoint ``folders`` out of the checkout (their config.json stays), listing them
    in the history file with HEAD, which must hold them byte for byte; the caller commits the result."""
    head = _git(root, "rev-parse", "HEAD").stdout.strip()
    path = root / HISTORY
    book = json.loads(path.read_text()) if path.is_file() else dict(
        about="Weights taken out of the checkout to keep it within the artifact size budget; each is held by the "
              "commit named. Restore with `unidex-bench artifacts --restore`.", pruned=[])
    entries = []
    for folder in folders:
        rel = (Path(folder).resolve() / WEIGHTS).relative_to(Path(root).resolve())
        committed = _git(root, "rev-parse", "--verify", "--quiet", f"HEAD:{rel.as_posix()}", check=False).stdout.strip()
        if not committed or committed != _git(root, "hash-object", str(rel)).stdout.strip():
            raise ValueError(f"{rel} is not in HEAD as it is here: commit it before pruning, so the commit named "
                             "holds these bytes")
        sha = weights_sha256(root / rel)
        entry = dict(sha256=sha, path=str(rel), commit=head, mb=round((root / rel).stat().st_size / 2**20, 2), why=why)
        book["pruned"] = [e for e in book["pruned"] if e["sha256"] != sha] + [entry]
        (root / rel).unlink()
        entries.append(entry)
    atomic_write_text(path, json.dumps(book, indent=1) + "\n")
    return entries


def budget_mb(today: dt.date | None = None) -> float:
    """The checkout's checkpoint budget: SIZE_BUDGET_MB_PER_YEAR for every year begun since PROJECT_START."""
    days = ((today or dt.date.today()) - PROJECT_START).days
    return SIZE_BUDGET_MB_PER_YEAR * max(1, math.ceil((days + 1) / 365))


def checkout_checkpoint_mb(root: Path = REPO_ROOT) -> dict[str, float]:
    """Tracked checkpoint file (relative) -> MB, for those present in the checkout."""
    return {str(p): round((root / p).stat().st_size / 2**20, 2) for p in tracked_checkpoint_files(root) if (root / p).is_file()}


def recipes(root: Path = REPO_ROOT) -> dict[str, dict]:
    """sha256 of trained weights -> the recipe that made them: the job manifest (config, dataset key, code
    commit) of a published pipeline run (``leaderboards/**/manifests/<stage>/<job>.json``)."""
    found = {}
    for path in sorted((root / "leaderboards").rglob("manifests/*/*.json")):
        if path.name.endswith(".started.json"):
            continue
        try:
            m = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        outputs = m.get("outputs") if isinstance(m, dict) else None
        sha = outputs.get("checkpoint_sha256") if isinstance(outputs, dict) else None
        if sha:
            found.setdefault(sha, dict(manifest=str(path.relative_to(root)), stage=m.get("stage"), job=m.get("job"),
                                       key=m.get("key"), dataset=(m.get("inputs") or {}).get("dataset"),
                                       code_commit=(m.get("code") or {}).get("code_commit")))
    return found


def pruned_under(folder: Path, root: Path = REPO_ROOT) -> list[dict]:
    """History entries of weights pruned from inside ``folder`` (a file or folder in the checkout)."""
    try:
        rel = Path(folder).resolve().relative_to(Path(root).resolve())
    except ValueError:
        return []
    return [e for e in history_entries(root).values() if Path(e["path"]) == rel or rel in Path(e["path"]).parents]


def _missing_pruned(src: Path, root: Path) -> list[tuple[dict, Path]]:
    """(history entry, its path relative to ``src``) for the pruned weights under ``src`` that are not in the
    checkout (a path that holds weights again is never restored over); the latest entry per path."""
    latest = {e["path"]: e for e in pruned_under(src, root)}  # the file lists entries in pruning order
    if not latest:
        return []
    rel_src = Path(src).resolve().relative_to(Path(root).resolve())  # inside the checkout: it has entries
    out = []
    for path, entry in latest.items():
        if (Path(root) / path).exists():
            continue
        inner = Path(path).relative_to(rel_src) if Path(path) != rel_src else Path()
        out.append((entry, inner))
    return out


def copy_with_pruned(src: Path, dst: Path, copy, root: Path = REPO_ROOT) -> None:
    """``copy(src, dst)`` (a file or folder of the checkout), with the weights pruned from it restored from
    git history to their places under ``dst``: a copied checkpoint is whole again."""
    if Path(src).exists():
        copy(src, dst)
    for entry, inner in _missing_pruned(src, root):
        target = Path(dst) / inner if inner != Path() else Path(dst)
        if not target.exists():
            restore_from_history(entry, target.parent, root)


def restorable(path: Path, root: Path = REPO_ROOT) -> bool:
    """Whether ``path`` (a file or folder) can be copied whole: it is in the checkout or pruned from it, and
    every pruned weights file under it is in this clone's history."""
    missing = _missing_pruned(path, root)
    return (Path(path).exists() or bool(missing)) and all(in_history(e, root) for e, _ in missing)
