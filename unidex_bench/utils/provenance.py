"""Where a result or a checkpoint came from: the code commit, whether the working tree differed from it
(and a hash of that difference), and the versions of the packages outcomes depend on."""

from __future__ import annotations

import hashlib
import subprocess
from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parents[1]
PACKAGES = ("mani-skill", "sapien", "torch", "torchrl", "diffusers", "numpy", "gymnasium")


def _git(*args: str) -> str | None:
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True, cwd=_PACKAGE_DIR).stdout
    except (OSError, subprocess.CalledProcessError):
        return None


def code_commit() -> str:
    out = _git("rev-parse", "HEAD")
    return out.strip() if out else "unknown"


# The published results (the root leaderboards/ folder) are not code: a reproduction writes its archive
# there while it runs, and a committed board edited by hand does not change what a run computes (the
# policies a run reads from there are named by their sha256 in its run file).
_NOT_CODE = (":(top)", ":(top,exclude)leaderboards")


def code_dirty() -> bool | None:
    """Whether tracked files outside leaderboards/ differ from the commit (None outside a git checkout)."""
    out = _git("status", "--porcelain", "--untracked-files=no", "--", *_NOT_CODE)
    return None if out is None else bool(out.strip())


def diff_sha256() -> str | None:
    """sha256 of ``git diff HEAD`` (tracked files outside leaderboards/), so a dirty run names exactly
    which edits it ran with; None when the tree is clean or not a checkout."""
    out = _git("diff", "HEAD", "--binary", "--", *_NOT_CODE)
    return hashlib.sha256(out.encode()).hexdigest() if out else None


def source_sha256(*modules: str) -> str:
    """sha256 over the source files of the named modules (e.g. "unidex_bench.reproduction.tables"), in
    sorted order: the key of a job whose output is the code's own rendering (tables, a report), so that
    it is made again when that code changes, commit or not."""
    import importlib.util

    digest = hashlib.sha256()
    for name in sorted(modules):
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            raise ValueError(f"no source for module {name!r}")
        digest.update(name.encode() + b"\0" + Path(spec.origin).read_bytes())
    return digest.hexdigest()[:16]


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    return out


def cpu_model() -> str:
    """The processor's model name (PhysX's CPU results differ between models, so records name it)."""
    import platform

    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def provenance() -> dict:
    """The code and package fields every run file and checkpoint records, and the CPU model."""
    return dict(code_commit=code_commit(), code_dirty=code_dirty(), code_diff_sha256=diff_sha256(),
                versions=versions(), cpu=cpu_model())
