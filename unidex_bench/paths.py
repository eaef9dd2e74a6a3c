"""Where unidex-bench keeps generated files (composed robot descriptions, object meshes, references)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def cache_dir(*parts: str) -> Path:
    """The cache folder, ``$UNIDEX_BENCH_CACHE`` or ``~/.cache/unidex_bench``, with ``parts`` below it."""
    root = Path(os.environ.get("UNIDEX_BENCH_CACHE", Path.home() / ".cache" / "unidex_bench"))
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def replace_from_temp(tmp: str, path: Path) -> None:
    """Rename a finished temporary file over ``path`` with ordinary file permissions (mkstemp makes 0600)."""
    os.chmod(tmp, _umask_mode())
    os.replace(tmp, path)


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename, so readers never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        replace_from_temp(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
