"""The references a task draws from, by the reference set it was given (see ``references.sets``)."""

from __future__ import annotations

from unidex_bench.references.sets import resolve_reference_set


def load_reference_pool(reference, object_id: str, seed: int = 0) -> list:
    """``reference``: anything ``resolve_reference_set`` takes (None: the default set). Only the
    object's own references are returned."""
    return resolve_reference_set(reference).pool(object_id, seed)


def reference_set_info(object_ids, reference=None, seed: int = 0) -> dict:
    """The identity of the reference set ``reference`` (None: the default set) over ``object_ids``:
    dict(id, seed, sha256)."""
    return resolve_reference_set(reference).info(object_ids, seed)
