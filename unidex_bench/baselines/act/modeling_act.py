"""Visuo-tactile ACT (paper Sec. "Action-chunking architecture", Fig. 5; Zhao et al. 2023).

Observation tokens: PointNet++ over the labeled cloud P_t (one max-pooled token), a linear projection
of proprioception p_t, and an MLP over the contact bits c_t (the separate contact token); the state
variants replace the cloud by a linear token of the one-hot object id and its ground-truth pose. With
the CVAE latent z they form the encoder's input; a transformer decoder with one learned query per
future step predicts the 30-step chunk of the 21-D action. Training: L1 on the z-scored actions over
the non-padded steps plus ``kl_weight`` x KL(q(z | p_t, a_{t:t+30}) || N(0, I)); the CVAE encoder sees
proprioception and the demonstrated chunk (its padded steps masked). Deployment (``ACTDeployment``): z = 0,
the prior mean; one chunk predicted per control step and combined by temporal ensembling (weights
exp(-k i), i = 0 the oldest prediction, k = 0.01; Zhao et al. 2023), or, with ensembling off, each chunk
executed open loop before the next query.

Inference may run with the weights in bf16 (``common.cast_weights``): inputs are normalized in fp32 by
the checkpoint's statistics and cast to the weights' dtype at each token's projection; the chunk is
returned to fp32 before it is un-normalized, so targets keep fp32 precision.
"""

from __future__ import annotations

from collections import deque

import torch
from torch import nn

from unidex_bench.baselines.act.configuration_act import ACTConfig
from unidex_bench.baselines.act.pointnet2 import PointNet2Encoder
from unidex_bench.baselines.common import Normalizer, mlp
from unidex_bench.tasks.grasp_lift import OBJECT_IDS
from unidex_bench.tasks.observations.pointcloud import LABEL_TIP, NUM_CAMERA_POINTS


def temporal_ensemble(predictions: list[torch.Tensor], k: float) -> torch.Tensor:
    """The current action from the chunks predicted at the last ``len(predictions)`` steps.

    ``predictions`` are (B, chunk, D), oldest first, one per control step, the last made now: the one
    made j steps ago contributes its element j. Weights exp(-k i) with i = 0 the oldest, normalized."""
    m = len(predictions)
    acts = torch.stack([p[:, m - 1 - j] for j, p in enumerate(predictions)])  # (m, B, D), oldest first
    w = torch.exp(-k * torch.arange(m, dtype=acts.dtype))
    w = w / w.sum()
    return (w[:, None, None] * acts).sum(0)


def _encoder(cfg: ACTConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.nhead, cfg.dim_feedforward, cfg.dropout, batch_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ACTModel(nn.Module):
    def __init__(self, cfg: ACTConfig, stats: dict | None = None):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.normalizer = Normalizer(stats)
        self.proprio_proj = nn.Linear(42, d)
        if cfg.proprio_dropout > 0:
            self.proprio_absent = nn.Parameter(torch.randn(d) * 0.02)
        n_tokens = 2  # latent, proprio
        if cfg.use_pcd:
            self.pointnet = PointNet2Encoder(cfg.pointnet, in_features=3, out_dim=d, xyz_center=cfg.xyz_center,
                                             xyz_scale=cfg.xyz_scale)
            n_tokens += 1
        if cfg.state_object:
            self.object_proj = nn.Linear(len(OBJECT_IDS) + 7, d)
            n_tokens += 1
        if cfg.contact_token:
            self.contact_mlp = mlp([4, d, d], final_act=False)
            n_tokens += 1
        self.latent_proj = nn.Linear(cfg.latent_dim, d)
        self.token_pos = nn.Parameter(torch.randn(n_tokens, d) * 0.02)
        self.encoder = _encoder(cfg, cfg.enc_layers)
        dec_layer = nn.TransformerDecoderLayer(d, cfg.nhead, cfg.dim_feedforward, cfg.dropout, batch_first=True)
        self.decoder = nn.TransformerDecoder(dec_layer, cfg.dec_layers)  # every layer feeds the next and the head
        self.queries = nn.Parameter(torch.randn(cfg.chunk, d) * 0.02)
        self.action_head = nn.Linear(d, cfg.action_dim)
        # CVAE encoder: [CLS, proprio, a_t .. a_{t+chunk-1}] -> (mu, log var) of z
        self.vae_cls = nn.Parameter(torch.randn(1, d) * 0.02)
        self.vae_proprio = nn.Linear(42, d)
        self.vae_action = nn.Linear(cfg.action_dim, d)
        self.vae_pos = nn.Parameter(torch.randn(2 + cfg.chunk, d) * 0.02)
        self.vae_encoder = _encoder(cfg, cfg.vae_enc_layers)
        self.latent_out = nn.Linear(d, 2 * cfg.latent_dim)

    # ------------------------------------------------------------------ inputs
    def point_cloud(self, pcd: torch.Tensor, contact: torch.Tensor | None = None) -> torch.Tensor:
        """The variant's view of P_t: camera points only (PCD Only), or with the FK fingertips, whose
        labels carry contact (PCD+Contact, One-hot Only) or not (Token Only: all "no contact")."""
        if not self.cfg.pcd_fingertips:
            return pcd[:, :NUM_CAMERA_POINTS]
        if self.cfg.pcd_contact_labels:
            return pcd
        tips = pcd[:, NUM_CAMERA_POINTS:].clone()
        tips[..., 3:] = torch.tensor(LABEL_TIP, dtype=pcd.dtype, device=pcd.device)
        return torch.cat([pcd[:, :NUM_CAMERA_POINTS], tips], 1)

    @property
    def dtype(self) -> torch.dtype:
        """The weights' dtype (fp32 in training; bf16 when cast for inference)."""
        return self.queries.dtype

    def observation_tokens(self, obs: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        cfg, dt = self.cfg, self.dtype
        proprio = self.proprio_proj(self.normalizer.zscore("proprio", obs["proprio"]).to(dt))
        if self.training and cfg.proprio_dropout > 0:
            absent = torch.rand(proprio.shape[0], 1, device=proprio.device) < cfg.proprio_dropout
            proprio = torch.where(absent, self.proprio_absent.to(dt), proprio)
        tokens = [proprio]
        if cfg.use_pcd:
            tokens.append(self.pointnet(self.point_cloud(obs["pcd"])))
        if cfg.state_object:
            pose = self.normalizer.zscore("object_pose", obs["object_pose"])
            tokens.append(self.object_proj(torch.cat([obs["object_id"], pose], -1).to(dt)))
        if cfg.contact_token:
            tokens.append(self.contact_mlp(obs["contact"].to(dt)))
        return tokens

    # ------------------------------------------------------------------ model
    def encode_latent(self, proprio_n: torch.Tensor, actions_n: torch.Tensor, is_pad: torch.Tensor):
        B = proprio_n.shape[0]
        x = torch.cat([self.vae_cls.expand(B, 1, -1), self.vae_proprio(proprio_n)[:, None], self.vae_action(actions_n)], 1)
        mask = torch.cat([torch.zeros(B, 2, dtype=torch.bool, device=is_pad.device), is_pad], 1)
        h = self.vae_encoder(x + self.vae_pos, src_key_padding_mask=mask)[:, 0]
        mu, logvar = self.latent_out(h).chunk(2, -1)
        return mu, logvar

    def decode(self, tokens: list[torch.Tensor], z: torch.Tensor) -> torch.Tensor:
        memory = torch.stack([self.latent_proj(z), *tokens], 1) + self.token_pos
        memory = self.encoder(memory)
        tgt = self.queries.expand(z.shape[0], -1, -1)
        return self.action_head(self.decoder(tgt, memory))  # (B, chunk, action_dim), z-scored

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        actions_n = self.normalizer.zscore("action", batch["action"])
        is_pad = batch["action_is_pad"]
        mu, logvar = self.encode_latent(self.normalizer.zscore("proprio", batch["proprio"]), actions_n, is_pad)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        pred = self.decode(self.observation_tokens(batch), z)
        valid = (~is_pad).unsqueeze(-1).float()
        # masked L1: padded steps repeat the last target and must not be learned as "stay put"
        l1 = ((pred - actions_n).abs() * valid).sum() / (valid.sum() * pred.shape[-1]).clamp(min=1.0)
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        loss = l1 + self.cfg.kl_weight * kl
        return loss, dict(l1=l1.item(), kl=kl.item())

    @torch.no_grad()
    def deployed_error(self, batch: dict[str, torch.Tensor]) -> float:
        """The masked L1 (z-scored, as ``compute_loss``'s l1) of what runs at deployment, the chunk decoded
        with z at the prior mean, against the demonstration; the training l1 uses the posterior's z."""
        actions_n = self.normalizer.zscore("action", batch["action"])
        z = torch.zeros(actions_n.shape[0], self.cfg.latent_dim, device=actions_n.device, dtype=self.dtype)
        pred = self.decode(self.observation_tokens(batch), z).float()
        valid = (~batch["action_is_pad"]).unsqueeze(-1).float()
        return float(((pred - actions_n).abs() * valid).sum() / (valid.sum() * pred.shape[-1]).clamp(min=1.0))

    def compile_dense_blocks(self) -> None:
        """torch.compile (inductor, static shapes) the dense blocks: each PointNet++ level's shared MLP with
        its max-pool, the encoder and the decoder. Sampling and grouping stay eager (farthest-point
        sampling calls fpsample's C++). The first call per batch size compiles (about 15-30 s on 2 cores).

        The bound methods are compiled and set on the instances (``nn.Module.compile()`` captured nothing
        with torch 2.13 here: it compiles ``Module._call_impl``, whose frame dynamo skips), so the state
        dict keeps its keys."""
        blocks = [*(self.pointnet.levels if self.cfg.use_pcd else []), self.encoder, self.decoder]
        # one method's code serves every level and every loaded policy: past dynamo's default of 8
        # compiled versions per code object it would fall back to eager without saying so
        torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
        for block in blocks:
            name = "pool" if hasattr(block, "pool") else "forward"
            setattr(block, name, torch.compile(getattr(block, name), dynamic=False))

    @torch.no_grad()
    def predict_chunk(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, chunk, action_dim) absolute targets, with z at the prior mean."""
        B = obs["proprio"].shape[0]
        z = torch.zeros(B, self.cfg.latent_dim, device=obs["proprio"].device, dtype=self.dtype)
        return self.normalizer.unzscore("action", self.decode(self.observation_tokens(obs), z).float())


class ACTDeployment:
    """What an ACT policy keeps between control steps of a trial (LeRobot's ``select_action``): the chunks
    predicted at the last ``chunk`` steps (temporal ensembling) or the rest of the chunk being executed
    open loop. ``last_chunk`` is the newest prediction, which the deployment loop logs."""

    def __init__(self, net: ACTModel, cfg: ACTConfig):
        self.net, self.cfg = net, cfg
        self.reset()

    def reset(self, generators=None) -> None:
        self._chunks: deque = deque(maxlen=self.cfg.chunk)  # predictions, oldest first
        self._queue: list[torch.Tensor] = []  # open-loop actions still to execute
        self.last_chunk = None  # (B, chunk, 21)

    def _predict(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        chunk = self.net.predict_chunk(obs)
        self.last_chunk = chunk.numpy()
        return chunk

    def select_action(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.cfg.temporal_ensemble:
            self._chunks.append(self._predict(obs))
            return temporal_ensemble(list(self._chunks), self.cfg.temporal_ensemble_k)
        if not self._queue:
            self._queue = list(self._predict(obs).unbind(1))
        return self._queue.pop(0)
