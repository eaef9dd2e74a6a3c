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
`get_net_contact_forces`, which counts the hand touching itself); on the GPU PhysX's pairwise
impulse queries are used against the actors the task registers with `watch` (no pad-region test there,
and contacts with unwatched bodies are not seen).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np
import torch

if TYPE_CHECKING:
    from unidex_bench.agents.panda_allegro import PandaAllegro

PROPRIO_DIM = 42


def proprio_vector(hand_qpos, arm_qpos, wrist_pose, tip_positions) -> torch.Tensor:
    """p_t of eq. (proprio_state): hand qpos (N, 16), arm qpos (N, 7), wrist pose (N, 7: position and
    quaternion wxyz), fingertip world positions (N, 4, 3) -> (N, 42). The one assembly for simulation
    and hardware (where the poses come from forward kinematics of the measured joints)."""
    hand_qpos, arm_qpos, wrist_pose, tip_positions = (
        torch.as_tensor(x, dtype=torch.float32) for x in (hand_qpos, arm_qpos, wrist_pose, tip_positions))
    return torch.cat([hand_qpos, arm_qpos, wrist_pose, tip_positions.reshape(hand_qpos.shape[0], -1)], dim=-1)


def proprioception(agent: "PandaAllegro") -> torch.Tensor:
    """p_t of the simulated agent: (N, 42)."""
    qpos = agent.robot.get_qpos()
    return proprio_vector(qpos[:, agent.hand_qpos_index], qpos[:, agent.arm_qpos_index], agent.wrist_pose,
                          agent.tip_positions)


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
            self._robot_ids = {id(b) for b in body.values()}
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
        return self.measure()[0]

    def measure(self) -> tuple[torch.Tensor, torch.Tensor]:
        """One pass over the contacts: pad forces (N, 4) and the total force (N,) of robot links other
        than the fingertips against anything outside the robot (the reward's body-impact penalty)."""
        if self.scene.gpu_sim_enabled:
            return self._measure_gpu()
        return self._measure_cpu()

    def bits(self, forces: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 4) contact bits b_t: pad force above the threshold (default 1.0 N)."""
        if forces is None:
            forces = self.forces()
        return forces > self.threshold

    def _measure_cpu(self) -> tuple[torch.Tensor, torch.Tensor]:
        dt = self.scene.px.timestep
        tips, body = np.zeros(4), 0.0
        inverses = [None] * 4  # each tip's world-to-tip pose, found once per measurement
        robot_ids, tip_index, hand_ids = self._robot_ids, self._tip_index, self._hand_ids
        for contact in self.scene.px.get_contacts():
            b0, b1 = contact.bodies
            r0, r1 = id(b0) in robot_ids, id(b1) in robot_ids
            if r0 == r1:  # robot self-contact, or nothing of the robot
                if r0:
                    for i, other in ((tip_index.get(id(b0)), b1), (tip_index.get(id(b1)), b0)):
                        if i is not None and id(other) not in hand_ids:  # tip on the arm
                            tips[i] += self._pad_impulse(i, contact.points, inverses) / dt
                continue
            i = tip_index.get(id(b0 if r0 else b1))
            if i is not None:
                tips[i] += self._pad_impulse(i, contact.points, inverses) / dt
            else:
                body += sum(_norm(p.impulse) for p in contact.points) / dt
        device = self.agent.device
        return (torch.tensor(tips[None], dtype=torch.float32, device=device),
                torch.tensor([body], dtype=torch.float32, device=device))

    def _pad_impulse(self, tip: int, points, inverses: list) -> float:
        """Sum of |impulse| over the points on the pad. Most points PhysX reports carry no impulse (about
        nine in ten in a grasp): adding their 0.0 changes no bit of the sum, so their pad test is skipped."""
        normal, total = self._pad_normals[tip], 0.0
        for p in points:
            impulse = _norm(p.impulse)
            if impulse == 0.0:
                continue
            inv = inverses[tip]
            if inv is None:
                inv = inverses[tip] = self._tip_entities[tip].pose.inv()
            local = (inv * _as_pose(p.position)).p
            d = local / (np.sqrt(local.dot(local)) + 1e-9)
            if float(d @ normal) >= self.pad_min_cos:
                total += impulse
        return total

    def _measure_gpu(self) -> tuple[torch.Tensor, torch.Tensor]:
        if not self._watched:
            raise RuntimeError(
                "the GPU contact path needs the actors to watch: call agent.contact_sensor.watch([object, table])"
            )
        px = self.scene.px
        links = list(self.agent.tip_links) + [
            l for l in self.agent.robot.get_links() if l.name not in self.agent.tip_link_names and l._bodies[0].get_collision_shapes()
        ]
        if self._gpu_query is None:
            pairs = []
            for link in links:
                for actor in self._watched:
                    pairs.extend(zip(link._bodies, actor._bodies))
            self._gpu_query = px.gpu_create_contact_pair_impulse_query(pairs)
        px.gpu_query_contact_pair_impulses(self._gpu_query)
        impulses = self._gpu_query.cuda_impulses.torch().clone()  # (links * actors * N, 3)
        n, a = self.scene.num_envs, len(self._watched)
        per_link = impulses.norm(dim=-1).reshape(len(links), a, n).sum(1) / px.timestep  # (links, N)
        return per_link[:4].T, per_link[4:].sum(0)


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


def _norm(v: np.ndarray) -> float:
    """``float(np.linalg.norm(v))`` of a 1-D float vector, the same bits (numpy's norm is sqrt(v.dot(v))
    there) without its dispatch, which costs more than the math for 3 numbers."""
    return float(np.sqrt(v.dot(v)))


def _as_pose(position):
    import sapien

    return sapien.Pose(np.asarray(position, dtype=np.float32))
