"""BC-Transformer (robomimic's BC_Transformer_GMM): a GPT-style causal transformer over a context of
observation frames, each embedded by a linear layer plus a learned position embedding, and a Gaussian
mixture head (torch.distributions) trained by negative log-likelihood of the z-scored action. At
evaluation robomimic's low-noise mode sets every component's std to ``min_std``: a component is drawn
by its weight and its mean is the action. Only the last frame's action is supervised unless
``supervise_all_steps`` (robomimic's default too)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import distributions as D
from torch import nn

from unidex_bench.baselines.bct.configuration_bct import BCTConfig
from unidex_bench.baselines.common import Normalizer, ObservationFrames
from unidex_bench.tasks.grasp_lift import OBJECT_IDS


class BCTModel(nn.Module):
    def __init__(self, cfg: BCTConfig, stats: dict | None = None):
        super().__init__()
        self.cfg = cfg
        self.normalizer = Normalizer(stats)
        obs_dim = 42 + len(OBJECT_IDS) + 7 + (4 if cfg.contact else 0)
        self.embed = nn.Linear(obs_dim, cfg.embed_dim)
        self.pos = nn.Parameter(torch.randn(cfg.context, cfg.embed_dim) * 0.02)
        self.drop = nn.Dropout(cfg.dropout)
        layer = nn.TransformerEncoderLayer(cfg.embed_dim, cfg.num_heads, 4 * cfg.embed_dim, cfg.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.gpt = nn.TransformerEncoder(layer, cfg.num_layers, norm=nn.LayerNorm(cfg.embed_dim),
                                         enable_nested_tensor=False)
        k, a = cfg.gmm_modes, cfg.action_dim
        self.head = nn.Linear(cfg.embed_dim, k * 2 * a + k)
        self.register_buffer("causal_mask", nn.Transformer.generate_square_subsequent_mask(cfg.context), persistent=False)

    def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, context, ...) observations -> (B, context, embed_dim)."""
        parts = [self.normalizer.zscore("proprio", obs["proprio"]), obs["object_id"],
                 self.normalizer.zscore("object_pose", obs["object_pose"])]
        if self.cfg.contact:
            parts.append(obs["contact"])
        x = self.drop(self.embed(torch.cat(parts, -1)) + self.pos)
        return self.gpt(x, mask=self.causal_mask, is_causal=True)

    def distribution(self, h: torch.Tensor, low_noise: bool = False) -> D.MixtureSameFamily:
        k, a = self.cfg.gmm_modes, self.cfg.action_dim
        out = self.head(h)
        means = out[..., : k * a].unflatten(-1, (k, a))
        scales = F.softplus(out[..., k * a : 2 * k * a].unflatten(-1, (k, a))) + self.cfg.min_std
        if low_noise:
            scales = torch.full_like(scales, self.cfg.min_std)
        logits = out[..., 2 * k * a :]
        return D.MixtureSameFamily(D.Categorical(logits=logits), D.Independent(D.Normal(means, scales), 1))

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        h = self.features(batch)
        actions = self.normalizer.zscore("action", batch["action"])  # (B, 1 or context, a)
        if self.cfg.supervise_all_steps:
            nll = -self.distribution(h).log_prob(actions).mean()
        else:
            nll = -self.distribution(h[:, -1]).log_prob(actions[:, -1]).mean()
        return nll, dict(nll=nll.item())

    @torch.no_grad()
    def deployed_error(self, batch: dict[str, torch.Tensor], seed: int = 0) -> float:
        """The L1 (z-scored) of the deployed action against the demonstration's: as the evaluator runs it, a
        mode sampled with one seeded generator per sample and that mode's mean, for the last frame (the
        training loss is the mixture's negative log-likelihood)."""
        generators = [torch.Generator().manual_seed(seed + i) for i in range(batch["action"].shape[0])]
        pred = self.normalizer.zscore("action", self.act(batch, generators))
        return float((pred - self.normalizer.zscore("action", batch["action"][:, -1])).abs().mean())

    @torch.no_grad()
    def act(self, obs: dict[str, torch.Tensor], generators: list[torch.Generator] | None = None) -> torch.Tensor:
        """(B, action_dim) absolute targets for the last frame of each context."""
        dist = self.distribution(self.features(obs)[:, -1], low_noise=self.cfg.low_noise_eval)
        probs = dist.mixture_distribution.probs
        if generators is None:
            mode = probs.argmax(-1)
        else:
            mode = torch.stack([torch.multinomial(p, 1, generator=g)[0] for p, g in zip(probs, generators)])
        means = dist.component_distribution.base_dist.loc
        action = means[torch.arange(means.shape[0]), mode]
        return self.normalizer.unzscore("action", action)


class BCTDeployment:
    """What a BC-Transformer keeps between control steps of a trial: the frame stack of the last
    ``context`` observations (the first repeated at reset); each step samples its action with the
    trial's own generator."""

    def __init__(self, net: BCTModel, cfg: BCTConfig):
        self.net, self.cfg = net, cfg
        self.reset()

    def reset(self, generators=None) -> None:
        self.generators = generators
        self._frames = ObservationFrames(self.cfg.context)

    def select_action(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.net.act(self._frames.push(obs), self.generators)
