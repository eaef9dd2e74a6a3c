"""The benchmark's objects: the paper's 10 seen YCB objects and its 5 unseen real-robot objects.

Dimensions are the bounding boxes of the YCB meshes (ManiSkill's mani_skill2_ycb info_pick_v0.json)
and masses those the YCB object set publishes (Calli et al., "The YCB object and model set", 2015);
the unseen objects are estimates of the everyday items of the paper's real-robot study. x is the object's long horizontal axis, z is up.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass(frozen=True)
class ObjectSpec:
    object_id: str
    shape: str  # a builder in unidex_bench.objects.proxies
    size: tuple[float, float, float]  # bounding box (m): x, y, z
    mass: float  # kg
    seen: bool
    friction: float = 0.8  # static friction; dynamic is 0.8x
    dexycb_id: int | None = None  # the object's index in DexYCB's 21 classes
    notes: str = ""
    params: dict = field(default_factory=dict, hash=False, compare=False)

    def to_dict(self) -> dict:
        return asdict(self)


_SPECS = [
    ObjectSpec("002_master_chef_can", "cylinder", (0.103, 0.103, 0.142), 0.414, True, dexycb_id=1),
    ObjectSpec("004_sugar_box", "box", (0.049, 0.095, 0.178), 0.514, True, dexycb_id=3),
    ObjectSpec("005_tomato_soup_can", "cylinder", (0.069, 0.069, 0.103), 0.349, True, dexycb_id=4),
    ObjectSpec("006_mustard_bottle", "bottle", (0.099, 0.060, 0.196), 0.603, True, dexycb_id=5,
               params=dict(body_height=0.13, neck_radius=0.014, cap_radius=0.016, cap_height=0.02)),
    ObjectSpec("008_pudding_box", "box", (0.115, 0.092, 0.041), 0.187, True, dexycb_id=7,
               notes="mass unverified"),
    ObjectSpec("010_potted_meat_can", "rounded_box", (0.104, 0.059, 0.084), 0.370, True, dexycb_id=9,
               params=dict(corner_radius=0.015)),
    ObjectSpec("021_bleach_cleanser", "bottle_with_handle", (0.104, 0.072, 0.257), 1.131, True, dexycb_id=12,
               notes="mass unverified",
               params=dict(body_height=0.19, neck_radius=0.016, cap_radius=0.018, cap_height=0.03)),
    ObjectSpec("025_mug", "mug", (0.107, 0.085, 0.082), 0.118, True, dexycb_id=14, notes="mass unverified",
               params=dict(wall=0.006, bottom=0.008)),
    ObjectSpec("035_power_drill", "drill", (0.188, 0.191, 0.060), 0.895, True, dexycb_id=15,
               notes="lies on its side, as in YCB's canonical pose"),
    ObjectSpec("036_wood_block", "box", (0.094, 0.093, 0.210), 0.729, True, dexycb_id=16,
               notes="mass unverified", friction=0.6),
    # unseen objects of the real-robot study (estimates)
    ObjectSpec("maxwell_coffee_can", "cylinder", (0.110, 0.110, 0.170), 0.400, False, notes="estimate"),
    ObjectSpec("brown_salt_box", "cylinder", (0.090, 0.090, 0.135), 0.450, False, notes="estimate"),
    ObjectSpec("plastic_wine_cup", "stemmed_cup", (0.075, 0.075, 0.160), 0.035, False, notes="estimate",
               params=dict(stem_radius=0.005, base_radius=0.032, bowl_height=0.085, wall=0.002)),
    ObjectSpec("blue_mug", "mug", (0.110, 0.085, 0.095), 0.350, False, notes="estimate",
               params=dict(wall=0.006, bottom=0.01)),
    ObjectSpec("pringles_bottle", "cylinder", (0.078, 0.078, 0.230), 0.190, False, notes="estimate"),
]

OBJECTS: dict[str, ObjectSpec] = {s.object_id: s for s in _SPECS}
SEEN_OBJECTS = [s.object_id for s in _SPECS if s.seen]
UNSEEN_OBJECTS = [s.object_id for s in _SPECS if not s.seen]


def get_spec(object_id: str) -> ObjectSpec:
    try:
        return OBJECTS[object_id]
    except KeyError:
        raise ValueError(
            f"unknown object id {object_id!r}; valid ids are: seen {SEEN_OBJECTS}, unseen {UNSEEN_OBJECTS}"
        ) from None
