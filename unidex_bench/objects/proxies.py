"""Procedural proxy meshes of the objects, built with trimesh at their real dimensions.

Each builder returns (mesh, is_convex) with the mesh resting on z = 0 and centred in x and y on its
bounding box. Convex shapes are used as their own collision hull; the rest go through CoACD.
Round solids are made with trimesh's `revolve` of a 2-D profile, so they are watertight.
"""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh import creation

from unidex_bench.objects.specs import ObjectSpec

SECTIONS = 48  # facets around round solids


def _revolve(profile: list[tuple[float, float]]) -> trimesh.Trimesh:
    """Revolve a (radius, z) profile about z, from the axis round the outside and back to the axis."""
    return creation.revolve(np.asarray(profile, dtype=np.float64), sections=SECTIONS)


def _stand(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Centre the mesh's bounding box in x, y and put its bottom on z = 0."""
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return mesh


def cylinder(spec: ObjectSpec):
    x, y, z = spec.size
    m = creation.cylinder(radius=min(x, y) / 2, height=z, sections=SECTIONS)
    return _stand(m), True


def box(spec: ObjectSpec):
    return _stand(creation.box(extents=spec.size)), True


def rounded_box(spec: ObjectSpec):
    x, y, z = spec.size
    r = spec.params.get("corner_radius", 0.01)
    corners = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = creation.cylinder(radius=r, height=z, sections=16)
            c.apply_translation([sx * (x / 2 - r), sy * (y / 2 - r), 0])
            corners.append(c)
    return _stand(trimesh.util.concatenate(corners).convex_hull), True


def _bottle_profile(spec: ObjectSpec, radius: float) -> list[tuple[float, float]]:
    p = spec.params
    z = spec.size[2]
    body, neck_r, cap_r, cap_h = p["body_height"], p["neck_radius"], p["cap_radius"], p["cap_height"]
    shoulder = z - cap_h - 0.015
    return [(0, 0), (radius, 0), (radius, body), (neck_r, shoulder), (neck_r, shoulder + 0.015),
            (cap_r, shoulder + 0.015), (cap_r, z), (0, z)]


def bottle(spec: ObjectSpec):
    """A round bottle squashed to the body's elliptical footprint, with shoulder, neck and cap."""
    x, y, _ = spec.size
    m = _revolve(_bottle_profile(spec, x / 2))
    m.apply_scale([1.0, y / x, 1.0])
    return _stand(m), False


def bottle_with_handle(spec: ObjectSpec):
    """A bleach bottle: a rounded body, neck and cap, and a carrying handle bridging the upper back."""
    x, y, z = spec.size
    p = spec.params
    body_x = x * 0.78  # the handle takes the rest of the footprint
    m = _revolve(_bottle_profile(spec, body_x / 2))
    m.apply_scale([1.0, y / body_x, 1.0])
    m.apply_translation([-(x - body_x) / 2, 0, 0])
    # The handle: a bar parallel to the body at the back, joined to it at two heights.
    t = 0.014
    top, bottom = p["body_height"] + 0.02, p["body_height"] - 0.07
    bar = creation.box(extents=[t, t * 1.4, top - bottom + t])
    bar.apply_translation([x / 2 - t / 2, 0, (top + bottom) / 2])
    parts = [m, bar]
    for h in (top, bottom):
        rung = creation.box(extents=[x - body_x + 0.02, t * 1.4, t])
        rung.apply_translation([x / 2 - (x - body_x + 0.02) / 2, 0, h])
        parts.append(rung)
    return _stand(trimesh.util.concatenate(parts)), False


def mug(spec: ObjectSpec):
    """An open cup (revolved wall and bottom) with a loop handle on +x."""
    x, y, z = spec.size
    p = spec.params
    r, wall, bottom = y / 2, p["wall"], p["bottom"]
    cup = _revolve([(0, 0), (r, 0), (r, z), (r - wall, z), (r - wall, bottom), (0, bottom)])
    reach = x - 2 * r  # how far the handle stands out of the body
    minor = 0.006
    major = (z * 0.55) / 2
    # The loop: short cylinders along a half-ellipse in the x-z plane, from the wall out and back.
    arc = np.linspace(-np.pi / 2, np.pi / 2, 9)
    pts = np.stack([r - wall / 2 + (reach - minor + wall / 2) * np.cos(arc), np.zeros_like(arc), z / 2 + major * np.sin(arc)], -1)
    segments = [creation.cylinder(radius=minor, segment=(a, b), sections=12) for a, b in zip(pts[:-1], pts[1:])]
    handle = trimesh.util.concatenate(segments)
    return _stand(trimesh.util.concatenate([cup, handle])), False


def drill(spec: ObjectSpec):
    """A power drill lying on its side: barrel along x at the top, grip along y, battery pack at the bottom."""
    x, y, z = spec.size
    barrel_r = z / 2
    barrel = creation.cylinder(radius=barrel_r, height=x * 0.9, sections=24)
    barrel.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    barrel.apply_translation([-x * 0.05, y / 2 - barrel_r, 0])
    chuck = creation.cylinder(radius=barrel_r * 0.5, height=x * 0.1, sections=16)
    chuck.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    chuck.apply_translation([x * 0.45, y / 2 - barrel_r, 0])
    grip = creation.box(extents=[0.045, y * 0.6, z * 0.8])
    grip.apply_translation([-0.02, 0.0, 0])
    battery = creation.box(extents=[x * 0.45, y * 0.22, z])
    battery.apply_translation([-0.02, -y / 2 + y * 0.11, 0])
    return _stand(trimesh.util.concatenate([barrel, chuck, grip, battery])), False


def stemmed_cup(spec: ObjectSpec):
    """A wine cup: a flat foot, a thin stem and an open bowl."""
    x, _, z = spec.size
    p = spec.params
    r, wall, bowl_h = x / 2, p["wall"], p["bowl_height"]
    stem_r, base_r = p["stem_radius"], p["base_radius"]
    bowl_bottom = z - bowl_h
    profile = [(0, 0), (base_r, 0), (base_r, 0.004), (stem_r, 0.008), (stem_r, bowl_bottom),
               (r * 0.8, bowl_bottom + bowl_h * 0.25), (r, z), (r - wall, z),
               (r * 0.8 - wall, bowl_bottom + bowl_h * 0.25 + wall), (0, bowl_bottom + wall)]
    return _stand(_revolve(profile)), False


BUILDERS = dict(cylinder=cylinder, box=box, rounded_box=rounded_box, bottle=bottle,
                bottle_with_handle=bottle_with_handle, mug=mug, drill=drill, stemmed_cup=stemmed_cup)


def build_proxy(spec: ObjectSpec) -> tuple[trimesh.Trimesh, bool]:
    if spec.shape not in BUILDERS:
        raise ValueError(f"object {spec.object_id!r} has unknown shape {spec.shape!r}; known: {sorted(BUILDERS)}")
    return BUILDERS[spec.shape](spec)
