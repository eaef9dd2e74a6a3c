"""A run's per-trial records, the identity that keys them, and the trial-key secret kept beside them.

``<run>.jsonl`` holds one JSON record per finished trial, keyed by ``key``; it is appended and fsynced
trial by trial, so an interrupted run resumes where it stopped and loses nothing. ``<run>.identity.json``
says what the records depend on (for an evaluation: the policy and its checkpoint, the protocol, task and
reference-set versions); records are never resumed under another identity. ``<run>.trial_keys`` holds the
secret the trials' keys are derived with (``evaluation.protocol.trial_key``), never sent to a policy.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
from pathlib import Path

from unidex_bench.paths import atomic_write_text
from unidex_bench.references.sets import canonical_name


class RecordsMismatch(ValueError):
    """Existing records were made under another identity (another policy, protocol, task or references)."""


def identity_hash(identity: dict) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()


def flatten(d, prefix: str = "") -> dict:
    """A nested dict as one level of dotted keys ("task.version": 4); an empty dict is a value."""
    out = {}
    for k, v in (d.items() if isinstance(d, dict) else []):
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


class _Absent:
    def __repr__(self) -> str:
        return "(absent)"


_ABSENT = _Absent()


def differences(old: dict, new: dict) -> list[str]:
    """The dotted keys in which two nested dicts differ, as "key: old -> new" (a key only one has reads
    "(absent)" on the other side, never as None)."""
    a, b = flatten(old), flatten(new)
    return [f"{k}: {a.get(k, _ABSENT)!r} -> {b.get(k, _ABSENT)!r}" for k in sorted(set(a) | set(b))
            if a.get(k, _ABSENT) != b.get(k, _ABSENT)]


def identity_path(records_path: Path) -> Path:
    return Path(records_path).with_suffix(".identity.json")


def check_identity(records_path: Path, identity: dict) -> None:
    """Write the identity of a new records file, or refuse to resume one made under another identity."""
    records_path, ident_path = Path(records_path), identity_path(records_path)
    normal = json.loads(json.dumps(identity, default=str))
    if ident_path.is_file():
        old = json.loads(ident_path.read_text())
        if isinstance(old.get("references"), dict) and "id" in old["references"]:  # synthesized-v1 is scripted-v1
            old["references"]["id"] = canonical_name(old["references"]["id"])
        if old != normal:
            raise RecordsMismatch(f"{records_path} holds trials of another evaluation; refusing to mix them. "
                                  f"Differences: {'; '.join(differences(old, normal)[:12])}. "
                                  "Use another run name (--run) or --out.")
        return
    if records_path.is_file() and records_path.stat().st_size > 0:
        raise RecordsMismatch(f"{records_path} holds trials without an identity file (an older version wrote "
                              "them), so nothing says which policy made them; move them away or use another --run")
    atomic_write_text(ident_path, json.dumps(normal, indent=1, sort_keys=True))


def load_records(path: Path) -> dict[str, dict]:
    """Finished trials by key; a torn last line (a run killed while writing) is ignored."""
    out = {}
    path = Path(path)
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            out[rec["key"]] = rec
    return out


def append_records(path: Path, records: list[dict]) -> None:
    # A run killed mid-write leaves a torn last line: start on a fresh line so it stays the only loss.
    path = Path(path)
    torn = False
    if path.is_file() and path.stat().st_size > 0:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
    with open(path, "a") as f:
        if torn:
            f.write("\n")
        for rec in records:
            f.write(json.dumps(rec) + "\n")
        f.flush()
        os.fsync(f.fileno())


def trial_key_secret_path(records_path: Path) -> Path:
    return Path(records_path).with_suffix(".trial_keys")


def read_trial_key_secret(records_path: Path) -> bytes | None:
    """The trial-key secret kept beside ``records_path``, or None where there is none."""
    path = trial_key_secret_path(records_path)
    return bytes.fromhex(path.read_text().strip()) if path.is_file() else None


def trial_key_secret(records_path: Path, secret: bytes | None = None) -> bytes:
    """The secret the trial keys of ``records_path`` are derived with, kept beside the records and never
    sent to a policy: read it, or write ``secret`` (None: 32 random bytes) when the records are new. A
    resumed run, and ``verify``, reuse it, so a stochastic policy draws the same noise."""
    path = trial_key_secret_path(records_path)
    stored = read_trial_key_secret(records_path)
    if stored is not None:
        if secret is not None and secret != stored:
            raise RecordsMismatch(f"{records_path}'s trials were keyed with another trial-key secret ({path}); "
                                  "use another run name (--run) or --out")
        return stored
    secret = secrets.token_bytes(32) if secret is None else bytes(secret)
    Path(records_path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, secret.hex() + "\n")
    return secret
