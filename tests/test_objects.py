import dataclasses
import json

import numpy as np
import pytest
import trimesh

from unidex_bench.objects import library
from unidex_bench.objects.library import SHIPPED_DIR, asset_folder_name, object_asset
from unidex_bench.objects.loader import real_ycb_dir
from unidex_bench.objects.proxies import build_proxy
from unidex_bench.objects.specs import OBJECTS, SEEN_OBJECTS, UNSEEN_OBJECTS, get_spec


@pytest.mark.parametrize("object_id", list(OBJECTS))
def test_proxy_has_the_real_dimensions_and_stands_on_the_table(object_id):
    spec = get_spec(object_id)
    mesh, _ = build_proxy(spec)
    assert np.allclose(mesh.extents, spec.size, atol=1e-3)
    assert abs(mesh.bounds[0, 2]) < 1e-9 and np.allclose(mesh.bounds[:, :2].sum(0), 0, atol=1e-9)


@pytest.mark.parametrize("object_id", list(OBJECTS))
def test_shipped_asset_is_current_and_convex_decomposed(object_id):
    """The repository ships every asset built (CoACD takes minutes on the mugs); a spec change needs
    `python -m unidex_bench.cli assets build`."""
    spec = get_spec(object_id)
    folder = SHIPPED_DIR / asset_folder_name(spec)
    assert (folder / "asset.json").is_file(), f"assets/objects lacks {folder.name}: rebuild the assets"
    asset = object_asset(object_id)
    assert asset.folder == folder
    hulls = asset.hull_meshes()
    assert all(h.is_convex for h in hulls)
    _, convex = build_proxy(spec)
    assert (len(hulls) == 1) == convex  # non-convex shapes went through CoACD
    # the hulls cover the proxy: same bounding box within a few millimetres
    lo = np.min([h.bounds[0] for h in hulls], 0)
    hi = np.max([h.bounds[1] for h in hulls], 0)
    assert np.allclose(hi - lo, spec.size, atol=6e-3)
    meta = json.loads((folder / "asset.json").read_text())
    assert meta["spec"]["mass"] == spec.mass and asset.density == pytest.approx(spec.mass / asset.volume)


def test_changed_parameters_rebuild_into_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("UNIDEX_BENCH_CACHE", str(tmp_path))
    spec = get_spec("005_tomato_soup_can")
    taller = dataclasses.replace(spec, size=(0.069, 0.069, 0.2))
    monkeypatch.setitem(library.__dict__, "get_spec", lambda oid: taller)
    asset = library.object_asset("005_tomato_soup_can")
    assert asset.folder.parent == tmp_path / "objects"  # not the shipped one: its key changed
    assert np.allclose(trimesh.load(asset.visual).extents, taller.size, atol=1e-3)
    again = library.object_asset("005_tomato_soup_can")
    assert again.folder == asset.folder


def test_metadata_and_groups():
    assert len(SEEN_OBJECTS) == 10 and len(UNSEEN_OBJECTS) == 5
    for object_id, spec in OBJECTS.items():
        assert spec.mass > 0 and spec.friction > 0 and spec.seen == (object_id in SEEN_OBJECTS)
    assert get_spec("021_bleach_cleanser").mass == pytest.approx(1.131)
    with pytest.raises(ValueError, match="valid ids are"):
        get_spec("nope")


def test_missing_real_ycb_assets_say_how_to_get_them(monkeypatch, tmp_path):
    from unidex_bench.objects import loader

    monkeypatch.setattr(loader, "YCB_DIR", tmp_path / "mani_skill2_ycb")
    with pytest.raises(FileNotFoundError, match="download_asset ycb"):
        real_ycb_dir(get_spec("005_tomato_soup_can"))
    with pytest.raises(ValueError, match="not a YCB object"):
        real_ycb_dir(get_spec("blue_mug"))


def test_real_ycb_option_loads_the_real_files_with_the_real_mass(monkeypatch, tmp_path):
    """A tiny mani_skill2_ycb tree in the real layout (collision.ply + textured.obj per model)."""
    import gymnasium as gym

    from unidex_bench.objects import loader

    folder = tmp_path / "mani_skill2_ycb" / "models" / "005_tomato_soup_can"
    folder.mkdir(parents=True)
    can = trimesh.creation.cylinder(radius=0.0335, height=0.1)
    can.apply_translation([0, 0, 0.05])
    can.export(folder / "collision.ply")
    can.export(folder / "textured.obj")
    monkeypatch.setattr(loader, "YCB_DIR", tmp_path / "mani_skill2_ycb")
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state", use_real_ycb=True)
    env.reset(seed=0)
    body = env.unwrapped.obj._bodies[0]
    assert body.mass == pytest.approx(0.349, rel=1e-4)
    assert len(body.get_collision_shapes()) == 1
    env.close()
