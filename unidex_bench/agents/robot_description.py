"""Compose the Panda + Allegro URDF/SRDF from the installed mani_skill package's own robot files.

Nothing is copied by hand: the Franka arm (``panda_v2.urdf`` without its gripper) and ManiSkill's
right Allegro hand (``allegro_hand_right_glb.urdf``) are read from the wheel, joined by a fixed mount
joint on ``panda_link8`` and written to the cache under a name that hashes the sources and the mount,
so a new mani_skill release or a new mount rebuilds the file.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lxml import etree as ET

from mani_skill import PACKAGE_ASSET_DIR

from unidex_bench.paths import atomic_write_text, cache_dir

PANDA_URDF = Path(PACKAGE_ASSET_DIR) / "robots" / "panda" / "panda_v2.urdf"
ALLEGRO_URDF = Path(PACKAGE_ASSET_DIR) / "robots" / "allegro" / "allegro_hand_right_glb.urdf"

ARM_LINKS = [f"panda_link{i}" for i in range(9)]  # link0 (base) .. link8 (flange)
ARM_JOINTS = [f"panda_joint{i}" for i in range(1, 9)]  # joint8 is the fixed flange joint
HAND_ROOT = "base_link"
WRIST_LINK = "wrist"  # the Allegro's mount frame; the 21-D action's wrist pose is this link's pose

# The Allegro's `wrist` link sits 0.095 m below its `base_link` (palm_joint 0.065 + wrist_joint 0.03).
_WRIST_BELOW_BASE = 0.095


@dataclass(frozen=True)
class MountConfig:
    """How the hand is bolted to the flange: the Allegro `wrist` frame is the flange frame turned by
    ``yaw`` about the flange's z axis (the Franka gripper itself is mounted at -45 degrees)."""

    yaw: float = -math.pi / 4


@dataclass(frozen=True)
class RobotDescription:
    urdf: Path  # whole robot: 7 arm + 16 hand joints
    arm_urdf: Path  # panda_link0 .. wrist, for arm IK
    hand_urdf: Path  # the Allegro alone, rooted at base_link, for fingertip IK


def _absolute_meshes(tree: ET._Element, base: Path) -> None:
    for mesh in tree.iter("mesh"):
        filename = mesh.get("filename")
        if filename and not os.path.isabs(filename):
            mesh.set("filename", str((base / filename.removeprefix("package://")).resolve()))


def _load(path: Path) -> ET._Element:
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} is missing from the installed mani_skill package; reinstall it with "
            "`pip install --force-reinstall mani-skill==3.0.1`"
        )
    root = ET.parse(str(path)).getroot()
    _absolute_meshes(root, path.parent)
    return root


def _mount_joint(mount: MountConfig) -> ET._Element:
    joint = ET.Element("joint", name="allegro_mount_joint", type="fixed")
    ET.SubElement(joint, "parent", link="panda_link8")
    ET.SubElement(joint, "child", link=HAND_ROOT)
    # Rotating about z keeps the offset along z: base_link sits 0.095 m beyond the flange, so the
    # Allegro's own `wrist` frame coincides with the (yawed) flange frame.
    ET.SubElement(joint, "origin", xyz=f"0 0 {_WRIST_BELOW_BASE}", rpy=f"0 0 {mount.yaw!r}")
    return joint


def compose_urdfs(mount: MountConfig = MountConfig()) -> tuple[str, str, str]:
    """Return (full, arm-chain, hand) URDF strings."""
    panda = _load(PANDA_URDF)
    hand = _load(ALLEGRO_URDF)

    full = ET.Element("robot", name="panda_allegro")
    arm = ET.Element("robot", name="panda_allegro_arm")
    for node in panda:
        if node.tag == "link" and node.get("name") in ARM_LINKS:
            full.append(_copy(node))
            arm.append(_copy(node))
        elif node.tag == "joint" and node.get("name") in ARM_JOINTS:
            full.append(_copy(node))
            arm.append(_copy(node))
    full.append(_mount_joint(mount))
    for node in hand:
        if node.tag in ("link", "joint"):
            full.append(_copy(node))

    # The arm chain for IK ends at the wrist frame: flange -> base_link -> palm -> wrist, all fixed.
    arm.append(_mount_joint(mount))
    names = {HAND_ROOT, "palm", WRIST_LINK}
    for node in hand:
        if node.tag == "link" and node.get("name") in names:
            bare = ET.Element("link", name=node.get("name"))
            arm.append(bare)
        elif node.tag == "joint" and node.find("child").get("link") in names - {HAND_ROOT}:
            arm.append(_copy(node))

    hand_only = ET.Element("robot", name="allegro_right")
    for node in hand:
        if node.tag in ("link", "joint"):
            hand_only.append(_copy(node))
    return tuple(ET.tostring(r, pretty_print=True, encoding="unicode") for r in (full, arm, hand_only))


def _copy(node: ET._Element) -> ET._Element:
    return ET.fromstring(ET.tostring(node))


def adjacent_collision_pairs(urdf: str) -> list[tuple[str, str]]:
    """Pairs of links with collision geometry that touch through one joint, looking through links
    that have no collision shapes (virtual frames such as panda_link8, palm and wrist)."""
    root = ET.fromstring(urdf.encode())
    has_collision = {l.get("name"): l.find("collision") is not None for l in root.iter("link")}
    parent_of = {j.find("child").get("link"): j.find("parent").get("link") for j in root.iter("joint")}

    def collider_ancestor(link: str) -> str | None:
        link = parent_of.get(link)
        while link is not None and not has_collision[link]:
            link = parent_of.get(link)
        return link

    pairs = []
    for link, colliding in has_collision.items():
        if not colliding:
            continue
        anc = collider_ancestor(link)
        if anc is not None:
            pairs.append((anc, link))
    return pairs


def compose_srdf(urdf: str) -> str:
    # SAPIEN's SRDF parser honours only reason="Default" entries; any other reason is silently ignored.
    lines = ['<?xml version="1.0" ?>', '<robot name="panda_allegro">']
    for a, b in adjacent_collision_pairs(urdf):
        lines.append(f'  <disable_collisions link1="{a}" link2="{b}" reason="Default"/>')
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


_DESCRIPTIONS: dict[str, RobotDescription] = {}  # per process: every scene rebuild asks again


def build_robot_description(mount: MountConfig = MountConfig()) -> RobotDescription:
    """Compose (once) and return the cached URDF/SRDF files of the Panda + Allegro robot."""
    known = _DESCRIPTIONS.get(repr(mount))
    if known is not None and all(p.is_file() for p in (known.urdf, known.urdf.with_suffix(".srdf"), known.arm_urdf,
                                                          known.hand_urdf)):
        return known
    full, arm, hand = compose_urdfs(mount)
    digest = hashlib.sha256((full + arm + hand).encode()).hexdigest()[:12]
    folder = cache_dir("robots", f"panda_allegro_{digest}")
    paths = RobotDescription(
        urdf=folder / "panda_allegro.urdf",
        arm_urdf=folder / "panda_allegro_arm.urdf",
        hand_urdf=folder / "allegro_right.urdf",
    )
    srdf = folder / "panda_allegro.srdf"
    if not (paths.urdf.is_file() and srdf.is_file() and paths.arm_urdf.is_file() and paths.hand_urdf.is_file()):
        atomic_write_text(srdf, compose_srdf(full))
        atomic_write_text(paths.arm_urdf, arm)
        atomic_write_text(paths.hand_urdf, hand)
        atomic_write_text(paths.urdf, full)  # last: its presence marks a complete set
    _DESCRIPTIONS[repr(mount)] = paths
    return paths


def joint_limits(urdf: str, joint_names) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) position limits (rad) of the named joints, read from the URDF: the limits the
    simulator's articulation has, for code that runs without a simulator (the real robot's IK)."""
    root = ET.fromstring(urdf.encode())
    limits = {}
    for joint in root.iter("joint"):
        limit = joint.find("limit")
        if limit is not None and joint.get("type") in ("revolute", "prismatic"):
            limits[joint.get("name")] = (float(limit.get("lower")), float(limit.get("upper")))
    missing = [n for n in joint_names if n not in limits]
    if missing:
        raise ValueError(f"the URDF has no position limits for joints {missing}")
    lower, upper = zip(*(limits[n] for n in joint_names))
    return np.array(lower), np.array(upper)
