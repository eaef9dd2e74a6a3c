"""Configuration of the visuo-tactile ACT generalist and its variants (paper Sec. "Action-chunking
architecture" and "Compared configurations").

The variants are one model with paths switched on or off, exactly as the paper defines them:

| variant           | camera points | FK fingertip points | contact labels on them | contact token | object id + pose |
|-------------------|---------------|---------------------|------------------------|---------------|------------------|
| act_pcd_contact   | yes           | yes                 | yes                    | yes           | no               |
| act_pcd_only      | yes           | no                  | -                      | no            | no               |
| act_onehot_only   | yes           | yes                 | yes                    | no            | no               |
| act_token_only    | yes           | yes                 | no (all "no contact")  | yes           | no               |
| act_state         | no            | no                  | -                      | no            | yes              |
| act_state_contact | no            | no                  | -                      | yes           | yes              |
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class SetAbstractionConfig:
    npoint: int | None  # centroids by farthest-point sampling; None = one group of all points
    radius: float  # m (the cloud is metric, in the scene frame)
    nsample: int
    mlp: list[int]


def _pointnet_lite() -> list[SetAbstractionConfig]:
    return [SetAbstractionConfig(64, 0.04, 16, [32, 32, 64]), SetAbstractionConfig(16, 0.08, 16, [64, 64, 128]),
            SetAbstractionConfig(None, 0.0, 0, [128, 256])]


@dataclass
class ACTConfig:
    # observation paths (see the table above)
    use_pcd: bool = True
    pcd_fingertips: bool = True
    pcd_contact_labels: bool = True
    contact_token: bool = True
    state_object: bool = False  # one-hot object id + ground-truth pose (the state baselines only)
    # action chunking
    chunk: int = 30
    action_dim: int = 21
    # transformer (ACT: d_model 512, 8 heads, FFN 3200, 4 encoder layers, 4 CVAE-encoder layers)
    d_model: int = 256
    nhead: int = 8
    dim_feedforward: int = 1024
    enc_layers: int = 4
    # The original ACT code builds 7 decoder layers but returns only the first layer's output, so only
    # one is ever trained; LeRobot sets 1 on purpose. We default to 1 (the architecture ACT actually
    # trained), and every decoder layer's output is used when more are asked for.
    dec_layers: int = 1
    vae_enc_layers: int = 4
    latent_dim: int = 32
    kl_weight: float = 10.0
    dropout: float = 0.1
    # training only: the share of samples whose proprioception token is replaced by a learned "absent"
    # token. 0 is the paper's recipe. Teacher-forced, the trained policies move their wrist target with
    # the object by only 0.1-0.4 of its displacement when the scene input alone changes: they read the
    # placement from the wrist the demonstration already moved (copycat; Wen et al. 2020), which a
    # closed loop never gets from its first steps. Dropping the token makes the scene carry it.
    proprio_dropout: float = 0.0
    pointnet: list[SetAbstractionConfig] = field(default_factory=_pointnet_lite)
    # absolute point positions seen by every PointNet++ level: (p - center) / scale, in m (the object's
    # nominal place; placements vary +-0.15 m)
    xyz_center: tuple[float, float, float] = (-0.08, 0.0, 0.10)
    xyz_scale: float = 0.15
    # deployment: temporal ensembling weights exp(-k i), i = 0 the oldest prediction
    temporal_ensemble: bool = True
    temporal_ensemble_k: float = 0.01

    def __post_init__(self):
        self.pointnet = [p if isinstance(p, SetAbstractionConfig) else SetAbstractionConfig(**p) for p in self.pointnet]
        if self.use_pcd == self.state_object:
            raise ValueError("an ACT variant uses either the point cloud (use_pcd) or the object state (state_object)")
        if not self.use_pcd and (self.pcd_fingertips or self.pcd_contact_labels):
            raise ValueError("pcd_fingertips / pcd_contact_labels need use_pcd")
        if self.pcd_contact_labels and not self.pcd_fingertips:
            raise ValueError("contact labels live on the FK fingertip points: pcd_contact_labels needs pcd_fingertips")
        if not 0.0 <= self.proprio_dropout < 1.0:
            raise ValueError(f"proprio_dropout {self.proprio_dropout}: a probability in [0, 1)")

    @property
    def obs_mode(self) -> str:
        if self.use_pcd:
            return "visuotactile"
        return "state_baseline_contact" if self.contact_token else "state_baseline"

    @property
    def obs_keys(self) -> tuple[str, ...]:
        if self.use_pcd:
            return ("pcd", "proprio", "contact") if self.contact_token else ("pcd", "proprio")
        return ("proprio", "object_id", "object_pose") + (("contact",) if self.contact_token else ())


VARIANTS = {
    "act_pcd_contact": dict(),
    "act_pcd_only": dict(pcd_fingertips=False, pcd_contact_labels=False, contact_token=False),
    "act_onehot_only": dict(contact_token=False),
    "act_token_only": dict(pcd_contact_labels=False),
    "act_state": dict(use_pcd=False, pcd_fingertips=False, pcd_contact_labels=False, contact_token=False,
                      state_object=True),
    "act_state_contact": dict(use_pcd=False, pcd_fingertips=False, pcd_contact_labels=False, state_object=True),
}
