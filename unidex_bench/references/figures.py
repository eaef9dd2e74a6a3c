"""A picture grid of a reference set: per object a row, per reference a panel, each at the grasp (the
frame the lift starts): the object's surface, the human hand's 21 keypoints as a skeleton, and the
robot fingertip targets they retarget to. So a reader sees the grasps a set holds, not only its name."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unidex_bench.references.human_hand import FINGERS, FIRST_KEYPOINT
from unidex_bench.references.reference import HOIReference
from unidex_bench.references.retarget import matrix_from_wxyz


def grasp_step(ref: HOIReference) -> int:
    """The frame the grasp is shown at: where the lift starts, else where the object first moves."""
    phases = ref.provenance.get("phase_starts", {})
    if "lift" in phases:
        return int(phases["lift"])
    moved = np.flatnonzero(np.linalg.norm(ref.object_pose[:, :3] - ref.object_pose[0, :3], axis=-1) > 1e-4)
    return int(moved[0]) if len(moved) else len(ref) - 1


def _skeleton_segments(keypoints: np.ndarray) -> list[np.ndarray]:
    segments = []
    for finger in FINGERS:
        first = FIRST_KEYPOINT[finger]
        segments.append(keypoints[[0, first, first + 1, first + 2, first + 3]])
    return segments


def plot_reference_grid(references: dict[str, list[HOIReference]], out: Path, title: str = "") -> Path:
    """``references``: object id -> its references. Writes a PNG at ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from unidex_bench.references.human_grasps import _surface_points

    objects = list(references)
    cols = max(len(r) for r in references.values())
    fig = plt.figure(figsize=(2.4 * cols, 2.4 * len(objects)))
    for row, object_id in enumerate(objects):
        surface = _surface_points(object_id)[::6]
        for col, ref in enumerate(references[object_id]):
            ax = fig.add_subplot(len(objects), cols, row * cols + col + 1, projection="3d")
            t = grasp_step(ref)
            origin = ref.object_pose[t, :3]
            R_obj = matrix_from_wxyz(ref.object_pose[t, 3:])
            ax.scatter(*(surface @ R_obj.T + origin).T, s=0.2, c="0.7")
            kp = ref.provenance.get("human_keypoints_at_grasp")
            if kp is not None:
                for seg in _skeleton_segments(np.asarray(kp)):
                    ax.plot(*seg.T, c="tab:green", lw=1.2)
            R = matrix_from_wxyz(ref.robot_wrist_quat[t])
            tips = ref.robot_tips_rel[t] @ R.T + ref.robot_wrist_pos[t]
            ax.scatter(*tips.T, s=12, c="tab:red")
            ax.scatter(*ref.robot_wrist_pos[t], s=12, c="tab:blue", marker="s")
            centre = origin + [0.0, 0.0, 0.08]
            for axis, set_lim in zip(range(3), (ax.set_xlim, ax.set_ylim, ax.set_zlim)):
                set_lim(centre[axis] - 0.13, centre[axis] + 0.13)
            ax.set_axis_off()
            ax.view_init(elev=25, azim=-60)
            ax.set_title(f"{object_id[:18]} {col}\n{ref.provenance.get('family', '')}", fontsize=7)
    if title:
        fig.suptitle(title + "  (green: human keypoints; red: robot fingertip targets; blue: robot wrist)", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from unidex_bench.paths import atomic_write

    atomic_write(out, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)
    return out
