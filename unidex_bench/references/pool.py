"""The references a task draws from: what the user passed, or the embedded synthesized default set."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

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
            # a reference is a .json beside a .npz of one name; other JSON files in the folder are not ones
            refs.extend(HOIReference.load(p) for p in sorted(Path(item).glob("*.json")) if p.with_suffix(".npz").is_file())
        else:
            refs.append(HOIReference.load(item))
    mine = [r for r in refs if r.object_id == object_id]
    if not mine:
        have = sorted({r.object_id for r in refs})
        raise ValueError(f"no reference for object {object_id!r} among the {len(refs)} given (objects: {have}); "
                         "pass references of this object or reference=None for the synthesized defaults")
    return mine


def reference_set_info(object_ids, reference=None, seed: int = 0) -> dict:
    """The identity of the references a run drew from: an id (the synthesized set's generator version, or
    the source) and a sha256 over every reference's arrays, object by object."""
    from unidex_bench.references.reference import ARRAYS
    from unidex_bench.references.synthesize import SYNTH_VERSION

    h, sources = hashlib.sha256(), set()
    for object_id in sorted(object_ids):
        for ref in load_reference_pool(reference, object_id, seed):
            sources.add(ref.source)
            h.update(object_id.encode())
            for name in ARRAYS:
                h.update(np.ascontiguousarray(getattr(ref, name), dtype=np.float32).tobytes())
    set_id = f"synthesized-v{SYNTH_VERSION}" if reference is None else "+".join(sorted(sources))
    return dict(id=set_id, seed=seed, sha256=h.hexdigest())
