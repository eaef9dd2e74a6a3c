"""State-based Diffusion Policy (Chi et al. 2023): a 1D temporal U-Net over the action sequence, with
FiLM conditioning on the diffusion step and the flattened observation history, trained with epsilon
prediction under diffusers' DDPM scheduler and sampled with DDPM or DDIM.

The schedulers and the sinusoidal step embedding are diffusers'; the conditional U-Net is written here
because diffusers' 1D U-Nets condition on the step only, not on a global observation vector through
FiLM, which is what Diffusion Policy's ConditionalUnet1D does (same block structure: two conv blocks
with GroupNorm + Mish per residual block, FiLM scale and bias from the condition, strided down- and
transposed up-sampling, skip connections).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from diffusers.utils.torch_utils import randn_tensor

from unidex_bench.baselines.common import Normalizer, ObservationFrames
from unidex_bench.baselines.diffusion.configuration_diffusion import DiffusionConfig
from unidex_bench.tasks.grasp_lift import OBJECT_IDS


class Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1, self.block2 = Conv1dBlock(c_in, c_out, kernel, groups), Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        return self.block2(scale * h + bias) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, input_dim: int, global_cond_dim: int, down_dims: list[int], step_embed_dim: int,
                 kernel: int, groups: int):
        super().__init__()
        self.step_embed = nn.Sequential(Timesteps(step_embed_dim, flip_sin_to_cos=True, downscale_freq_shift=0),
                                        TimestepEmbedding(step_embed_dim, 4 * step_embed_dim, act_fn="mish",
                                                          out_dim=step_embed_dim))
        cond = step_embed_dim + global_cond_dim
        dims = [input_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))

        def res(a, b):
            return ConditionalResidualBlock1D(a, b, cond, kernel, groups)

        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([res(a, b), res(b, b),
                                            nn.Conv1d(b, b, 3, 2, 1) if not last else nn.Identity()]))
        self.mid = nn.ModuleList([res(down_dims[-1], down_dims[-1]), res(down_dims[-1], down_dims[-1])])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):  # every up stage upsamples, mirroring the strided down stages
            self.up.append(nn.ModuleList([res(2 * b, a), res(a, a), nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel, groups),
                                   nn.Conv1d(down_dims[0], input_dim, 1))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """sample (B, T, input_dim), timestep (B,) -> (B, T, input_dim)."""
        x = sample.transpose(1, 2)
        t = timestep.expand(x.shape[0]) if timestep.dim() == 1 and timestep.numel() == 1 else timestep
        cond = torch.cat([self.step_embed(t.to(x.device)), global_cond], -1)
        skips = []
        for r1, r2, down in self.down:
            x = r2(r1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for r in self.mid:
            x = r(x, cond)
        for r1, r2, up in self.up:
            x = r2(r1(torch.cat([x, skips.pop()], 1), cond), cond)
            x = up(x)
        return self.final(x).transpose(1, 2)


class DiffusionModel(nn.Module):
    def __init__(self, cfg: DiffusionConfig, stats: dict | None = None):
        super().__init__()
        self.cfg = cfg
        self.normalizer = Normalizer(stats)
        obs_dim = 42 + len(OBJECT_IDS) + 7 + (4 if cfg.contact else 0)
        self.unet = ConditionalUnet1D(cfg.action_dim, obs_dim * cfg.obs_horizon, cfg.down_dims,
                                      cfg.diffusion_step_embed_dim, cfg.kernel_size, cfg.n_groups)
        self.noise_scheduler = DDPMScheduler(num_train_timesteps=cfg.num_train_timesteps,
                                             beta_schedule=cfg.beta_schedule, clip_sample=cfg.clip_sample,
                                             prediction_type=cfg.prediction_type)

    def global_cond(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, obs_horizon, ...) observations -> (B, obs_horizon * obs_dim), min-max scaled like DP's."""
        parts = [self.normalizer.minmax("proprio", obs["proprio"]), obs["object_id"] * 2.0 - 1.0,
                 self.normalizer.minmax("object_pose", obs["object_pose"])]
        if self.cfg.contact:
            parts.append(obs["contact"] * 2.0 - 1.0)
        return torch.cat(parts, -1).flatten(1)

    def compute_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        actions = self.normalizer.minmax("action", batch["action"])
        noise = torch.randn_like(actions)
        t = torch.randint(0, self.cfg.num_train_timesteps, (actions.shape[0],), device=actions.device)
        noisy = self.noise_scheduler.add_noise(actions, noise, t)
        pred = self.unet(noisy, t, self.global_cond(batch))
        target = noise if self.cfg.prediction_type == "epsilon" else actions
        loss = F.mse_loss(pred, target)
        return loss, dict(mse=loss.item())

    @torch.no_grad()
    def deployed_error(self, batch: dict[str, torch.Tensor], seed: int = 0) -> float:
        """The L1 (min-max scaled) of a full denoising run against the demonstration's actions, over the steps
        deployment executes (``action_horizon`` from the current observation); the training loss measures
        one noise level's prediction instead."""
        generators = [torch.Generator().manual_seed(seed + i) for i in range(batch["action"].shape[0])]
        start = self.cfg.obs_horizon - 1  # the plan starts at the oldest observation step
        steps = slice(start, start + self.cfg.action_horizon)
        pred = self.normalizer.minmax("action", self.sample_actions(batch, generators))[:, steps]
        return float((pred - self.normalizer.minmax("action", batch["action"])[:, steps]).abs().mean())

    def inference_scheduler(self):
        if self.cfg.inference_scheduler == "ddim":
            s = DDIMScheduler(num_train_timesteps=self.cfg.num_train_timesteps, beta_schedule=self.cfg.beta_schedule,
                              clip_sample=self.cfg.clip_sample, prediction_type=self.cfg.prediction_type)
        else:
            s = DDPMScheduler.from_config(self.noise_scheduler.config)
        s.set_timesteps(self.cfg.num_inference_steps)
        return s

    @torch.no_grad()
    def sample_actions(self, obs: dict[str, torch.Tensor], generators: list[torch.Generator] | None = None) -> torch.Tensor:
        """(B, horizon, action_dim) absolute targets. One generator per sample makes each sample's noise
        its own (trial outcomes then do not depend on how trials are batched)."""
        cond = self.global_cond(obs)
        B = cond.shape[0]
        scheduler = self.inference_scheduler()
        x = randn_tensor((B, self.cfg.horizon, self.cfg.action_dim), generator=generators, device=cond.device)
        for t in scheduler.timesteps:
            eps = self.unet(x, t.reshape(1).to(cond.device), cond)
            x = scheduler.step(eps, t, x, generator=generators).prev_sample
        return self.normalizer.unminmax("action", x.clamp(-1.0, 1.0))


class DiffusionDeployment:
    """What a Diffusion Policy keeps between control steps of a trial: the last ``obs_horizon``
    observations, and the plan being executed. A plan of ``horizon`` actions is sampled (each trial's
    own generator) and its ``action_horizon`` actions from the current step on are executed before
    replanning."""

    def __init__(self, net: DiffusionModel, cfg: DiffusionConfig):
        self.net, self.cfg = net, cfg
        self.reset()

    def reset(self, generators=None) -> None:
        self.generators = generators
        self._frames = ObservationFrames(self.cfg.obs_horizon)
        self._queue: list[torch.Tensor] = []

    def select_action(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        frames = self._frames.push(obs)
        if not self._queue:
            plan = self.net.sample_actions(frames, self.generators)
            start = self.cfg.obs_horizon - 1  # the plan starts at the oldest observation step
            self._queue = list(plan[:, start:start + self.cfg.action_horizon].unbind(1))
        return self._queue.pop(0)
