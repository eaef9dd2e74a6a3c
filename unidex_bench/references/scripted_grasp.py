"""A scripted top grasp from the object's geometry: the task's physics check, and the shape that the
synthesized references refine.

The hand comes from above with the palm down and the fingers pointing along +y, so the thumb closes on
the object's -y side and the index, middle and ring fingers on its +y side, then lifts 0.30 m and
holds. The hand geometry comes from FK: with the fingers half flexed and the thumb opposed, the object
centre sits GRASP_CENTRE_IN_WRIST from the wrist (x along the palm normal, z along the fingers).
"""

from __future__ import annotations

import numpy as np
import torch

from unidex_bench.utils.rotations import matrix_to_rotation_6d

# Palm down (wrist x = -z), fingers along +y (wrist z = +y), wrist y = z cross x = -x.
TOP_GRASP_ROTATION = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
GRASP_CENTRE_IN_WRIST = (0.095, 0.0, 0.122)  # palm-normal distance, -, along-the-fingers distance
SQUEEZE = 0.02  # m: closing targets lie this far inside the surface, so the PD drives press
APPROACH_HEIGHT = 0.15
LIFT_HEIGHT = 0.30


def grasp_tips(centre, half_width: float, spread: float, Rz: np.ndarray | None = None) -> np.ndarray:
    """(4, 3) fingertip points around a grasp centre (3,): the thumb on the near (-y) side, index, middle
    and ring on the far side spread along x, on a circle of radius half_width (also right for boxes up
    to the spread); ``Rz`` turns the pattern about the vertical. Shared with the synthesized references."""
    pts = [np.array([0.0, -half_width, 0.0])]
    for dx in (-spread, 0.0, spread):
        pts.append(np.array([dx, np.sqrt(max(half_width**2 - dx**2, 1e-6)), 0.0]))
    pts = np.stack(pts)
    if Rz is not None:
        pts = pts @ Rz.T
    return np.asarray(centre, dtype=np.float64) + pts


def _tips(centre: torch.Tensor, half_width: float, z: float) -> torch.Tensor:
    at = [float(centre[0]), float(centre[1]), z]
    return torch.as_tensor(grasp_tips(at, half_width, min(0.03, 0.7 * half_width))).float()


def _action(wrist: torch.Tensor, tips_world: torch.Tensor) -> torch.Tensor:
    R = TOP_GRASP_ROTATION
    rel = (tips_world - wrist) @ R
    return torch.cat([wrist, matrix_to_rotation_6d(R), rel.reshape(-1)])


def top_grasp_plan(object_pos: torch.Tensor, size: tuple[float, float, float]) -> list[tuple[str, torch.Tensor, int]]:
    """Phases (name, 21-D pd_wrist_fingertip_target action, control steps) for one object.

    object_pos: the object's base position (x, y, z of its bottom centre); size: its bounding box.
    """
    half = min(size[0], size[1]) / 2
    z = float(object_pos[2]) + max(0.6 * size[2], 0.04)
    centre = object_pos.clone().float()
    dx, _, dz = GRASP_CENTRE_IN_WRIST
    wrist = torch.tensor([float(centre[0]), float(centre[1]) - dz, z + dx])
    up = torch.tensor([0.0, 0.0, APPROACH_HEIGHT])
    lift = torch.tensor([0.0, 0.0, LIFT_HEIGHT])
    open_tips, closed = _tips(centre, half + 0.04, z), _tips(centre, half - SQUEEZE, z)
    return [
        ("approach", _action(wrist + up, open_tips + up), 40),
        ("descend", _action(wrist, open_tips), 40),
        ("close", _action(wrist, closed), 30),
        ("lift", _action(wrist + lift, closed + lift), 40),
        ("hold", _action(wrist + lift, closed + lift), 70),
    ]


def run_top_grasp(env, seed: int = 0) -> dict:
    """Reset ``env`` (a single UniDexGraspLift task) with ``seed``, run the plan, return the final info."""
    env.reset(seed=seed)
    u = env.unwrapped
    plan = top_grasp_plan(u.obj.pose.p[0], u.object_specs[0].size)
    info = {}
    for _, action, steps in plan:
        for _ in range(steps):
            _, _, _, _, info = env.step(action.numpy())
    return info
