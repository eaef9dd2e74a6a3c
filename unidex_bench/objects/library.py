"""Object assets: proxy meshes and their collision hulls, built once and cached.

The cache folder's name hashes everything that shapes the result (the spec, the builder code version,
the CoACD settings), so changing an object's parameters rebuilds it and nothing else.
Non-convex proxies are split into convex parts by CoACD; convex ones are their own hull.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from unidex_bench.objects.proxies import build_proxy
from unidex_bench.objects.specs import ObjectSpec, get_spec
from unidex_bench.paths import REPO_ROOT, atomic_write, atomic_write_text, cache_dir

log = logging.getLogger(__name__)

ASSET_VERSION = 1  # bump when a builder changes shape
COACD_SETTINGS = dict(threshold=0.04, max_convex_hull=16, preprocess_mode="auto", resolution=2000, seed=0)


@dataclass(frozen=True)
class ObjectAsset:
    spec: ObjectSpec
    folder: Path
    visual: Path
    hulls: tuple[Path, ...]
    volume: float  # m^3, the sum of the hull volumes (what the simulator integrates mass over)

    @property
    def density(self) -> float:
        """kg/m^3 that gives the object its real mass over its collision hulls."""
        return self.spec.mass / self.volume

    def hull_meshes(self) -> list[trimesh.Trimesh]:
        return [trimesh.load(p, force="mesh", process=False) for p in self.hulls]


def _key(spec: ObjectSpec) -> str:
    blob = json.dumps(dict(spec=spec.to_dict(), version=ASSET_VERSION, coacd=COACD_SETTINGS), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _write_mesh(mesh: trimesh.Trimesh, path: Path) -> None:
    atomic_write(path, lambda tmp: mesh.export(tmp, file_type="obj"))


def _convex_parts(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh]:
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), **COACD_SETTINGS)
    return [trimesh.Trimesh(v, f).convex_hull for v, f in parts]


# Assets shipped with the repository (CoACD takes minutes on the mugs): <repo>/assets/objects.
SHIPPED_DIR = Path(os.environ.get("UNIDEX_BENCH_ASSETS", REPO_ROOT / "assets")) / "objects"


def asset_folder_name(spec: ObjectSpec) -> str:
    return f"{spec.object_id}_{_key(spec)}"


def object_asset(object_id: str, build_into: Path | None = None) -> ObjectAsset:
    """The asset of an object: the shipped one when it is current, else built once into the cache
    (or into ``build_into``)."""
    spec = get_spec(object_id)
    name = asset_folder_name(spec)
    shipped = SHIPPED_DIR / name
    if build_into is None and (shipped / "asset.json").is_file():
        folder = shipped
    else:
        folder = (build_into / name) if build_into is not None else cache_dir("objects", name)
        folder.mkdir(parents=True, exist_ok=True)
    meta_path = folder / "asset.json"
    if not meta_path.is_file():
        log.info("building the %s proxy asset into %s", spec.object_id, folder)
        mesh, convex = build_proxy(spec)
        parts = [mesh.convex_hull] if convex else _convex_parts(mesh)
        _write_mesh(mesh, folder / "visual.obj")
        for i, part in enumerate(parts):
            _write_mesh(part, folder / f"hull_{i:02d}.obj")
        meta = dict(
            spec=spec.to_dict(),
            hulls=[f"hull_{i:02d}.obj" for i in range(len(parts))],
            volume=float(sum(p.volume for p in parts)),
            bounds=np.asarray(mesh.bounds).tolist(),
            coacd=None if convex else COACD_SETTINGS,
        )
        atomic_write_text(meta_path, json.dumps(meta, indent=1))  # last: marks the asset complete
    meta = json.loads(meta_path.read_text())
    return ObjectAsset(
        spec=spec, folder=folder, visual=folder / "visual.obj",
        hulls=tuple(folder / h for h in meta["hulls"]), volume=meta["volume"],
    )
