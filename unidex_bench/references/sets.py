"""Reference sets: named, versioned sets of generated references, and the folders or files a user passes.

A set gives each object its pool of references (``pool(object_id, seed)``) and has an identity
(``info(object_ids, seed)``): an id and a sha256 over every reference's arrays, object by object. Run
files, records identities, checkpoint configs and dataset cards record it; records of different sets are
never pooled.

Named sets (``--references <name>``):
- ``scripted-v1``: robot top grasps designed from the object geometry (``references.synthesize``).
- ``synthesized-v2``, ``synthesized-v3``: human-like grasps (``references.human_grasps``, imported when
  first used); v3 holds the wood block closer to the palm and is otherwise v2's.
- ``synthesized-clean-v2``, ``synthesized-clean-v3``: the same grasps without their error model.
- ``synthesized``: the latest synthesized version (the default is named by its version).
A named set whose seed-0 references ship in ``assets/references/<name>`` (written by ``unidex-bench
references build``) is read from there, without generating (no Open3D, no IK); a test checks that the
shipped files equal the generator's output.
Anything else is a path: a folder of ``.npz`` + ``.json`` references (what ``unidex-bench references
dexycb`` and ``references build`` write), id ``folder:<folder name>:<sources inside>``, or one reference.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import re
import sys
from pathlib import Path
from typing import Callable

import numpy as np

# This module only names things at import: the command line reads it without importing torch, so the
# reference type (which needs torch) is imported where references are read.

# the human-like references: mapped human grasps fail on the robot often enough that the residual
# specialists have something to correct (scripted-v1's robot grasps replay at 92.8% macro)
DEFAULT_REFERENCE_SET = "synthesized-v3"  # named by version: a record of the default stays what it meant
UNRECORDED_REFERENCE_SET = "scripted-v1"  # what runs and checkpoints made before sets were recorded used

# name -> a function (object_id, seed) -> list[HOIReference], or the module exposing one as
# `default_references`, imported when the set is first used
_GENERATORS: dict[str, Callable | str] = {}
ALIASES = {
    # records made before sets had names call scripted-v1 "synthesized-v1": the same references, same sha256
    "synthesized-v1": "scripted-v1",
    "synthesized": "synthesized-v3",  # the latest synthesized version
}
VERSIONED_NAME = re.compile(r"[a-z][a-z0-9_-]*-v(\d+)")
SHIPPED_REFERENCES = Path(__file__).resolve().parents[2] / "assets" / "references"


def register_reference_set(name: str, generator: Callable | str) -> None:
    """Register a generated set under a versioned name ``<name>-v<N>``. ``generator`` is a function
    ``(object_id, seed) -> list[HOIReference]`` or the name of a module exposing
    ``default_references(object_id, seed=0)`` and optionally ``GENERATOR_VERSION`` (which must be N), or
    ``GENERATOR_VERSIONS`` (which must hold N; ``default_references`` then takes ``version=N``)."""
    if not VERSIONED_NAME.fullmatch(name):
        raise ValueError(f"reference set name {name!r} has no version: name it <name>-v<N>, e.g. 'mine-v1'")
    if name in _GENERATORS or name in ALIASES:
        raise ValueError(f"reference set {name!r} is already registered; a changed generator gets a new version")
    _GENERATORS[name] = generator


register_reference_set("scripted-v1", "unidex_bench.references.synthesize")
for _version in (2, 3):
    register_reference_set(f"synthesized-v{_version}", "unidex_bench.references.human_grasps")


def _synthesized_clean(object_id: str, seed: int = 0, version: int = 3) -> list:
    """A synthesized set's grasps without their error model: the check that every object is learnable."""
    from unidex_bench.references.human_grasps import clean_references

    return clean_references(object_id, seed, version)


for _version in (2, 3):
    register_reference_set(f"synthesized-clean-v{_version}", functools.partial(_synthesized_clean, version=_version))


def canonical_name(name: str) -> str:
    """A registered name for an alias (``synthesized-v1`` -> ``scripted-v1``); anything else unchanged."""
    return ALIASES.get(name, name)


def describe_reference_sets() -> str:
    """The names ``--references`` takes, for help and error texts."""
    return ", ".join(sorted(_GENERATORS) + [f"{a} (= {n})" for a, n in sorted(ALIASES.items())])


def is_named_set(spec) -> bool:
    return isinstance(spec, str) and canonical_name(spec) in _GENERATORS


class ReferenceSet:
    """One set of references: the pool of each object and the set's identity. ``shipped``: a folder of the
    set's seed-0 references, read instead of generating them."""

    def __init__(self, set_id: str, pool: Callable[[str, int], list], shipped: Path | None = None):
        self.id = set_id
        self._pool = pool
        self.shipped = shipped

    def pool(self, object_id: str, seed: int = 0) -> list:
        """The object's references (a list of HOIReference); ``seed`` varies generated sets only."""
        if seed == 0 and self.shipped is not None and (self.shipped / f"{object_id}_0.json").is_file():
            return list(_read_shipped(self.shipped, object_id))
        return self._pool(object_id, seed)

    def generate(self, object_id: str, seed: int = 0) -> list:
        """The object's references as the set's generator makes them (never the shipped copy)."""
        return self._pool(object_id, seed)

    def info(self, object_ids, seed: int = 0) -> dict:
        """dict(id, seed, sha256): the sha256 runs over every reference's arrays, object by object in
        sorted order, as float32 (a set saved to a folder and read back hashes the same)."""
        return dict(id=self.id, seed=seed, sha256=_sha256({o: self.pool(o, seed) for o in object_ids}))

    def card(self, pools: dict[str, list], seed: int = 0) -> dict:
        """The card of the set's references ``pools`` (object id -> references): the set's identity over
        them, the generator, its version and parameters, and the references per object."""
        first = next(iter(pools.values()))[0].provenance
        generator, version = first.get("generator"), first.get("version")
        parameters = None
        if generator:
            make = getattr(importlib.import_module(generator), "generator_parameters", None)
            parameters = make(version) if make is not None else None
        return dict(id=self.id, seed=seed, sha256=_sha256(pools), generator=generator, version=version,
                    clean=first.get("clean", False), objects={o: len(refs) for o, refs in sorted(pools.items())},
                    parameters=parameters)


SET_CARD = "reference_set.json"  # beside the references a build writes: not a reference (no .npz of its name)


def _sha256(pools: dict[str, list]) -> str:
    from unidex_bench.references.reference import ARRAYS

    h = hashlib.sha256()
    for object_id in sorted(pools):
        for ref in pools[object_id]:
            h.update(object_id.encode())
            for name in ARRAYS:
                h.update(np.ascontiguousarray(getattr(ref, name), dtype=np.float32).tobytes())
    return h.hexdigest()


def write_reference_set(name: str, out: Path | None = None, objects=None, seed: int = 0, regenerate: bool = False,
                        progress: bool = True) -> str:
    """Write the generated set ``name``'s references (npz + json per reference) and its card into ``out``
    (default: the cache's ``references/<set>``); ``regenerate`` runs the generator even where the set is
    shipped. Returns what was written, in a line."""
    import json

    from tqdm import tqdm

    from unidex_bench.objects.specs import OBJECTS
    from unidex_bench.paths import atomic_write_text, cache_dir

    if not is_named_set(name):
        raise ValueError(f"{name!r}: not a generated reference set; the registered sets are {describe_reference_sets()}")
    refs = resolve_reference_set(name)
    out = Path(out) if out is not None else cache_dir("references", refs.id)
    pools = {}
    for object_id in tqdm(objects or list(OBJECTS), desc=f"{refs.id} references", disable=not progress):
        pools[object_id] = refs.generate(object_id, seed) if regenerate else refs.pool(object_id, seed)
        for i, ref in enumerate(pools[object_id]):
            ref.save(out / f"{object_id}_{i}")
    card = refs.card(pools, seed)
    atomic_write_text(out / SET_CARD, json.dumps(card, indent=1))
    return (f"{sum(card['objects'].values())} references of {refs.id} in {out} (sha256 {card['sha256'][:12]}, "
            f"card {SET_CARD})")


def resolve_reference_set(spec=None) -> ReferenceSet:
    """``spec``: None (DEFAULT_REFERENCE_SET), a registered name or alias, a folder of references, one
    reference file (``.npz``/``.json``), an HOIReference, a list of these, or a ReferenceSet."""
    if isinstance(spec, ReferenceSet):
        return spec
    spec = DEFAULT_REFERENCE_SET if spec is None else spec
    if is_named_set(spec):
        name = canonical_name(spec)
        shipped = SHIPPED_REFERENCES / name
        if shipped.is_dir():  # its generator is imported only if another seed is asked for
            return ReferenceSet(name, functools.partial(_generate, name), shipped)
        return ReferenceSet(name, _generator(name))
    return _given_references(spec)


def _generate(name: str, object_id: str, seed: int) -> list:
    return _generator(name)(object_id, seed)


@functools.lru_cache(maxsize=None)
def _read_shipped(folder: Path, object_id: str) -> tuple:
    from unidex_bench.references.reference import HOIReference

    files = sorted(folder.glob(f"{object_id}_*.json"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    return tuple(HOIReference.load(p) for p in files)


def _generator(name: str) -> Callable:
    generator = _GENERATORS[name]
    if callable(generator):
        return generator
    try:
        module = importlib.import_module(generator)
    except ModuleNotFoundError as e:
        if e.name != generator:  # the module is there and fails to import something else: show that
            raise
        raise ValueError(f"reference set {name!r} is generated by the module {generator}, which this checkout "
                         f"does not have; use another set ({describe_reference_sets()}) or a folder of "
                         "references") from None
    wanted = int(VERSIONED_NAME.fullmatch(name).group(1))
    versions = getattr(module, "GENERATOR_VERSIONS", None)
    if versions is not None:
        if wanted not in versions:
            raise ValueError(f"{generator} generates versions {versions}, but it is registered as {name!r}")
        return functools.partial(module.default_references, version=wanted)
    version = getattr(module, "GENERATOR_VERSION", None)
    if version is not None and version != wanted:
        raise ValueError(f"{generator} is generator version {version}, but it is registered as {name!r}: register "
                         f"the new version under its own name in {__name__}")
    return module.default_references


def _is_reference_file(path: Path) -> bool:
    base = path.with_suffix("")  # as HOIReference.load reads it: <name>.npz beside <name>.json
    return base.with_suffix(".npz").is_file() or base.with_suffix(".json").is_file()


def _given_references(spec) -> ReferenceSet:
    """References the user gave: a folder, files, HOIReferences or a list of them."""
    from unidex_bench.references.reference import HOIReference

    items = spec if isinstance(spec, (list, tuple)) else [spec]
    refs: list[HOIReference] = []
    for item in items:
        if isinstance(item, HOIReference):
            refs.append(item)
        elif Path(item).is_dir():
            # a reference is a .json beside a .npz of one name; other JSON files in the folder are not ones
            found = [HOIReference.load(p) for p in sorted(Path(item).glob("*.json")) if p.with_suffix(".npz").is_file()]
            if not found:
                raise ValueError(f"{item}: the folder holds no references (pairs <name>.npz + <name>.json); write "
                                 "some with `unidex-bench references build --out` or `references dexycb --out`")
            refs.extend(found)
        elif _is_reference_file(Path(item)):
            refs.append(HOIReference.load(item))
        else:
            raise ValueError(f"unknown reference set {str(item)!r} (and no folder or reference file of that name): "
                             f"the registered sets are {describe_reference_sets()}; a folder of references "
                             "(.npz + .json) or one reference file is also accepted")
    if not refs:
        raise ValueError("no references given: pass a reference set name, a folder or reference files")
    sources = "+".join(sorted({r.source for r in refs}))
    single_folder = isinstance(spec, (str, Path)) and Path(spec).is_dir()
    set_id = f"folder:{Path(spec).resolve().name}:{sources}" if single_folder else sources

    def pool(object_id: str, seed: int) -> list[HOIReference]:
        mine = [r for r in refs if r.object_id == object_id]
        if not mine:
            have = sorted({r.object_id for r in refs})
            raise ValueError(f"no reference for object {object_id!r} among the {len(refs)} given (objects: {have}); "
                             f"pass references of this object or a reference set name ({DEFAULT_REFERENCE_SET})")
        return mine

    return ReferenceSet(set_id, pool)


def reference_set_for_policy(policy, requested=None):
    """The reference set to run ``policy`` on: ``requested`` when given, else the set it was trained on
    (a specialist's ``trained_reference_set``), else DEFAULT_REFERENCE_SET. A requested set other than the
    trained one is used, with a warning."""
    trained = getattr(policy, "trained_reference_set", None)
    if requested is None:
        return trained or DEFAULT_REFERENCE_SET
    if trained is not None and not same_reference_set(requested, trained):
        print(f"warning: {policy.name} was trained on the reference set {trained!r}; running it on {requested!r} "
              "as --references asks", file=sys.stderr)
    return requested


def same_reference_set(a, b) -> bool:
    """Whether two specs name one set: aliases of one name, or paths to one folder or file."""
    def key(spec):
        if is_named_set(spec):
            return canonical_name(spec)
        return str(Path(spec).resolve()) if isinstance(spec, (str, Path)) else spec

    return key(a) == key(b)
