"""Robot-side sensing: the 42-D proprioception (eq. proprio_state) and the four fingertip contact bits.

Contact (paper Sec. "A Four-Bit Tactile Interface"): b_j = 1 when the total contact force on fingertip
pad j exceeds 1.0 N. What PhysX reports, and why the bits are robust to it:
- Contacts are those of the *last physics substep* of a control step (100 Hz physics, 20 Hz control),
  and a contact point carries the *normal* impulse of that substep (friction impulses are not
  reported). Force = sum of |normal impulse| / physics dt over the pad's points: a scalar measure
  of normal force, not a force vector.
- A firm grasp keeps pad forces well above 1 N on every substep, and a grazing touch far below it,
  so a one-substep snapshot of the normal force gives the same bit as an average would; it can flicker
  only at the threshold, exactly like the calibrated barometric sensors on hardware.
- Only contacts with bodies that are not part of the hand count (self-contact between fingers never
  sets a bit), and only points on the pad: the palm-facing side and end of the fingertip, found from the
  finger's flexion direction rather than hard-coded.
On the CPU every contact is examined per pair (exact about what touched what, and cheaper than
`get_net_contact_forces`, which counts the hand touching itself); on the GPU ManiSkill's pairwise
impulse queries are used against the actors the task registers with `watch` (no pad-region test there).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np
import torch

if TYPE_CHECKING:
    from unidex_bench.agents.panda_allegro import PandaAllegro

PROPRIO_DIM = 42


def proprioception(agent: "PandaAllegro") -> torch.Tensor:
    """p_t = (hand qpos 16, arm qpos 7, wrist pose 7 (p, q wxyz), fingertip world positions 12): (N, 42)."""
    qpos = agent.robot.get_qpos()
    return torch.cat(
        [
            qpos[:, agent.hand_qpos_index],
            qpos[:, agent.arm_qpos_index],
            agent.wrist_pose,
            agent.tip_positions.reshape(qpos.shape[0], -1),
        ],
        dim=-1,
    )


class FingertipContactSensor:
    """Pad contact force (N) and contact bits for the thumb, index, middle and ring tips."""

    # A contact point is on the pad when its direction from the tip centre is within ~100 degrees of
    # the pad normal: the palm-facing hemisphere plus the rounded end of the fingertip.
    pad_min_cos = -0.2

    def __init__(self, agent: "PandaAllegro", threshold: float = 1.0):
        self.agent = agent
        self.threshold = float(threshold)
        self.scene = agent.scene
        self._hand_link_names = {l.name for l in _hand_links(agent)}
        self._pad_normals_cache: np.ndarray | None = None
        self._watched: list = []
        self._gpu_query = None
        if not self.scene.gpu_sim_enabled:
            # PhysX link components of the single CPU sub-scene, keyed by identity.
            body = {name: link._bodies[0] for name, link in agent.robot.links_map.items()}
            self._tip_index = {id(body[n]): i for i, n in enumerate(agent.tip_link_names)}
            self._hand_ids = {id(body[n]) for n in self._hand_link_names}
            self._tip_entities = [body[n].entity for n in agent.tip_link_names]

    @property
    def _pad_normals(self) -> np.ndarray:
        # Lazily: link poses are only readable once the simulation has been set up.
        if self._pad_normals_cache is None:
            self._pad_normals_cache = self._pad_normals_from_flexion()
        return self._pad_normals_cache

    def _pad_normals_from_flexion(self) -> np.ndarray:
        """Per tip, the unit direction (tip frame) in which flexing the distal joint moves the tip:
        the palm-facing pad normal. Computed from the articulation at its current configuration."""
        normals = []
        for tip in self.agent.tip_links:
            distal = tip.joint.parent_link.joint  # the fixed tip joint's parent is the distal phalanx
            axis_world = (distal.get_global_pose().to_transformation_matrix()[0, :3, :3] @ torch.tensor([1.0, 0, 0]))
            T_tip = tip.pose.to_transformation_matrix()[0]
            lever = T_tip[:3, 3] - distal.get_global_pose().p[0]
            v = torch.linalg.cross(axis_world, lever)
            # PhysX joint frames put the revolute axis on x; positive motion flexes the finger.
            n_local = T_tip[:3, :3].T @ (v / v.norm())
            normals.append(n_local.cpu().numpy())
        return np.stack(normals)

    def watch(self, actors: Sequence) -> None:
        """Register the non-hand actors (object, table, ...) whose contacts the GPU path must query."""
        self._watched = list(actors)
        self._gpu_query = None

    def forces(self) -> torch.Tensor:
        """(N, 4) total pad contact force in newtons, from the last physics substep."""
        if self.scene.gpu_sim_enabled:
            return self._forces_gpu()
        return self._forces_cpu()

    def bits(self, forces: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 4) contact bits b_t: pad force above the threshold (default 1.0 N)."""
        if forces is None:
            forces = self.forces()
        return forces > self.threshold

    def _forces_cpu(self) -> torch.Tensor:
        dt = self.scene.px.timestep
        out = np.zeros(4)
        for contact in self.scene.px.get_contacts():
            b0, b1 = contact.bodies
            i0, i1 = self._tip_index.get(id(b0)), self._tip_index.get(id(b1))
            if i0 is None and i1 is None:
                continue
            for tip, other in ((i0, b1), (i1, b0)):
                if tip is None or id(other) in self._hand_ids:
                    continue
                out[tip] += self._pad_impulse(tip, contact.points) / dt
        return torch.tensor(out[None], dtype=torch.float32, device=self.agent.device)

    def _pad_impulse(self, tip: int, points) -> float:
        T = self._tip_entities[tip].pose
        inv = T.inv()
        total = 0.0
        for p in points:
            local = inv * _as_pose(p.position)
            d = local.p / (np.linalg.norm(local.p) + 1e-9)
            if float(d @ self._pad_normals[tip]) >= self.pad_min_cos:
                total += float(np.linalg.norm(p.impulse))
        return total

    def _forces_gpu(self) -> torch.Tensor:
        if not self._watched:
            raise RuntimeError(
                "the GPU contact path needs the actors to watch: call agent.contact_sensor.watch([object, table])"
            )
        px = self.scene.px
        if self._gpu_query is None:
            pairs = []
            for tip in self.agent.tip_links:
                for actor in self._watched:
                    pairs.extend(zip(tip._bodies, actor._bodies))
            self._gpu_query = px.gpu_create_contact_pair_impulse_query(pairs)
        px.gpu_query_contact_pair_impulses(self._gpu_query)
        impulses = self._gpu_query.cuda_impulses.torch().clone()  # (4 * A * N, 3)
        n, a = self.scene.num_envs, len(self._watched)
        norms = impulses.norm(dim=-1).reshape(4, a, n).sum(1).T
        return norms / px.timestep


def _hand_links(agent: "PandaAllegro"):
    """Every link of the Allegro: the hand root and all its descendants."""
    links = agent.robot.get_links()
    names = {"base_link"}
    changed = True
    while changed:
        changed = False
        for link in links:
            parent = link.joint.parent_link
            if parent is not None and parent.name in names and link.name not in names:
                names.add(link.name)
                changed = True
    return [l for l in links if l.name in names]


def _as_pose(position):
    import sapien

    return sapien.Pose(np.asarray(position, dtype=np.float32))
