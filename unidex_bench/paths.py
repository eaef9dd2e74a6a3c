"""Where unidex-bench keeps generated files (composed robot descriptions, object meshes, references)."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path


def cache_dir(*parts: str) -> Path:
    """The cache folder, ``$UNIDEX_BENCH_CACHE`` or ``~/.cache/unidex_bench``, with ``parts`` below it."""
    root = Path(os.environ.get("UNIDEX_BENCH_CACHE", Path.home() / ".cache" / "unidex_bench"))
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


REPO_ROOT = Path(__file__).resolve().parent.parent


def _inside_checkout(path: Path) -> Path | None:
    """``path`` (absolute) relative to this checkout, or None when it lies outside."""
    try:
        return path.resolve().relative_to(REPO_ROOT.resolve())
    except ValueError:
        return None


def repository_relative(spec: str) -> str:
    """A checkpoint path inside this checkout as a path relative to it (run files must not record a machine's
    absolute paths); any other spec as given."""
    path = Path(spec)
    if path.is_absolute() and path.exists():
        inside = _inside_checkout(path)
        return spec if inside is None else str(inside)  # outside the checkout: `publish` refuses it
    return spec


def command_line(argv: list[str] | None = None) -> str:
    """The running command (``sys.argv``) as run files record it, naming no machine's paths: the program by
    its name (``unidex-bench``, not the path of a virtual environment's script; ``python -m
    unidex_bench.cli`` for the module), and each argument that is an absolute path inside this checkout
    (alone or as ``--option=PATH``) relative to the checkout."""
    argv = list(sys.argv if argv is None else argv)
    if not argv:
        return ""

    def relative(arg: str) -> str:
        option, eq, value = arg.partition("=") if arg.startswith("--") and "=" in arg else ("", "", arg)
        if Path(value).is_absolute() and (inside := _inside_checkout(Path(value))) is not None:
            value = str(inside) or "."
        return option + eq + value

    program = Path(argv[0])
    if program.parts[-3:] == ("unidex_bench", "cli", "__main__.py"):
        name = "python -m unidex_bench.cli"
    elif program.is_absolute() and _inside_checkout(program) is None or program.parent.name == "bin":
        name = program.name  # a console script (unidex-bench, pytest) by its name
    else:
        name = relative(argv[0])
    return " ".join([name, *map(relative, argv[1:])])


def baseline_config_path(name: str, scale: str) -> Path:
    """``baselines/configs/<name>_<scale>.json`` of the zoo."""
    path = REPO_ROOT / "baselines" / "configs" / f"{name}_{scale}.json"
    if not path.is_file():
        known = sorted({p.stem.rsplit("_", 1)[0] for p in path.parent.glob("*.json")})
        raise FileNotFoundError(f"no configuration {path.name} in {path.parent}; baselines: {known}; scales: cpu, paper")
    return path


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def replace_from_temp(tmp: str, path: Path) -> None:
    """Rename a finished temporary file over ``path`` with ordinary file permissions (mkstemp makes 0600)."""
    os.chmod(tmp, _umask_mode())
    os.replace(tmp, path)


def atomic_write(path: Path, write) -> None:
    """The one atomic-write helper: ``write(tmp_path)`` fills a temporary file beside ``path``, which is
    then fsynced and renamed over ``path``, so readers (and a resumed run) never see half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        replace_from_temp(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (see ``atomic_write``)."""
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see ``atomic_write``)."""
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def file_sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
