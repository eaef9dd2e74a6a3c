"""Put an object into a ManiSkill scene: the procedural proxy (default) or ManiSkill's real YCB mesh."""

from __future__ import annotations

from pathlib import Path

import sapien

from mani_skill import ASSET_DIR

from unidex_bench.objects.library import object_asset
from unidex_bench.objects.specs import ObjectSpec

YCB_DIR = Path(ASSET_DIR) / "assets" / "mani_skill2_ycb"
# The proxies' colours: muted tints so the objects read apart in pictures.
_COLORS = [(0.75, 0.2, 0.15, 1), (0.85, 0.7, 0.3, 1), (0.2, 0.45, 0.75, 1), (0.9, 0.8, 0.2, 1), (0.5, 0.3, 0.2, 1)]


def real_ycb_dir(spec: ObjectSpec) -> Path:
    """The folder of ManiSkill's real YCB model, or a FileNotFoundError saying how to get it."""
    folder = YCB_DIR / "models" / spec.object_id
    if not spec.seen:
        raise ValueError(f"{spec.object_id!r} is not a YCB object: only the proxy exists (use_real_ycb=False)")
    if not (folder / "collision.ply").is_file() or not (folder / "textured.obj").is_file():
        raise FileNotFoundError(
            f"the real YCB mesh of {spec.object_id} is not at {folder}. Download ManiSkill's YCB assets with "
            "`python -m mani_skill.utils.download_asset ycb` (set MS_ASSET_DIR to choose where), "
            "or use the procedural proxies (use_real_ycb=False, the default)."
        )
    return folder


def build_object(scene, spec: ObjectSpec, name: str, scene_idxs=None, scale: float = 1.0,
                 mass_scale: float = 1.0, friction_scale: float = 1.0, use_real_ycb: bool = False, color_index=0):
    """Build one dynamic object actor with the spec's real mass and friction (optionally randomized)."""
    builder = scene.create_actor_builder()
    friction = spec.friction * friction_scale
    material = sapien.pysapien.physx.PhysxMaterial(static_friction=friction, dynamic_friction=0.8 * friction,
                                                   restitution=0.0)
    mass = spec.mass * mass_scale
    if use_real_ycb:
        folder = real_ycb_dir(spec)
        builder.add_multiple_convex_collisions_from_file(str(folder / "collision.ply"), scale=[scale] * 3,
                                                        material=material)
        if scene.can_render():
            builder.add_visual_from_file(str(folder / "textured.obj"), scale=[scale] * 3)
    else:
        asset = object_asset(spec.object_id)
        for hull in asset.hulls:
            builder.add_convex_collision_from_file(str(hull), scale=[scale] * 3, material=material)
        if scene.can_render():  # a render material costs ~30 ms where no render device exists
            render_material = sapien.render.RenderMaterial(base_color=_COLORS[color_index % len(_COLORS)])
            builder.add_visual_from_file(str(asset.visual), scale=[scale] * 3, material=render_material)
    builder.initial_pose = sapien.Pose(p=[0, 0, 1.0])
    if scene_idxs is not None:
        builder.set_scene_idxs(scene_idxs)
    actor = builder.build(name=name)
    # Real masses, not density defaults (ManiSkill's YCB masses are far from the real ones): rescale mass
    # and inertia together, which keeps the uniform-density inertia of the hulls.
    for body in actor._bodies:
        ratio = mass / body.mass
        body.mass = mass
        body.inertia = body.inertia * ratio
    return actor
