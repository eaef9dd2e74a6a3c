"""The references a task draws from: what the user passed, or the embedded synthesized default set."""

from __future__ import annotations

from pathlib import Path

from unidex_bench.references.reference import HOIReference


def load_reference_pool(reference, object_id: str, seed: int = 0) -> list[HOIReference]:
    """``reference`` is None (the five synthesized defaults of the object), an HOIReference, a path to one
    (.npz/.json), a folder of them, or a list of these. Only the object's own references are kept."""
    if reference is None:
        from unidex_bench.references.synthesize import default_references

        return default_references(object_id, seed)
    items = reference if isinstance(reference, (list, tuple)) else [reference]
    refs: list[HOIReference] = []
    for item in items:
        if isinstance(item, HOIReference):
            refs.append(item)
        elif Path(item).is_dir():
            refs.extend(HOIReference.load(p) for p in sorted(Path(item).glob("*.json")))
        else:
            refs.append(HOIReference.load(item))
    mine = [r for r in refs if r.object_id == object_id]
    if not mine:
        have = sorted({r.object_id for r in refs})
        raise ValueError(f"no reference for object {object_id!r} among the {len(refs)} given (objects: {have}); "
                         "pass references of this object or reference=None for the synthesized defaults")
    return mine
