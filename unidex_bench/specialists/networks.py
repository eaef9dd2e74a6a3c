"""Actor and critic of the specialists ("Privileged observation"): MLPs with hidden sizes
[1024, 1024, 512, 256] and ELU, over running-normalized observations.

The actor outputs the location and log-scale of a tanh-squashed Gaussian over the 18-D residual; its
deterministic action is tanh(loc). The last layer starts at zero, so an untrained specialist is
reference replay and PPO starts from the reference's success rate, not from noise.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class RunningNorm(nn.Module):
    """Observation normalization with running mean/variance (Chan et al.'s parallel update); the
    statistics live in buffers, so they travel with the weights in model.safetensors."""

    def __init__(self, dim: int, clip: float = 5.0, eps: float = 1e-4):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.tensor(eps))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, x.shape[-1]).to(self.mean)
        n, mean, var = x.shape[0], x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        self.var.copy_((self.var * self.count + var * n + delta**2 * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def std(self) -> torch.Tensor:
        # constant features (e.g. an object's mass without randomization) have ~0 variance: floor the scale
        return self.var.clamp_min(1e-4).sqrt()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / self.std()).clamp(-self.clip, self.clip)


def mlp(in_dim: int, hidden: list[int], out_dim: int) -> nn.Sequential:
    layers, d = [], in_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ELU()]
        d = h
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """obs -> (loc, scale) of the residual distribution; the scale is a learned state-independent vector,
    or two of them: ``log_std_no_contact`` where no fingertip touches (the observation's contact bits at
    ``contact_slice`` all zero), ``log_std`` elsewhere. Before contact a residual only moves where the hand
    goes, and the integrator keeps what that noise explored as an offset for the grasp; after contact the
    same noise breaks grasps. The deterministic action ignores both."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], init_log_std: float = -1.0,
                 init_log_std_no_contact: float | None = None, contact_slice: tuple[int, int] | None = None):
        super().__init__()
        # the constructor's arguments: a rollout worker builds its copy of the actor from them
        self.spec = dict(obs_dim=obs_dim, action_dim=action_dim, hidden=list(hidden), init_log_std=init_log_std,
                         init_log_std_no_contact=init_log_std_no_contact,
                         contact_slice=None if contact_slice is None else tuple(contact_slice))
        self.norm = RunningNorm(obs_dim)
        self.body = mlp(obs_dim, hidden, action_dim)
        nn.init.zeros_(self.body[-1].weight)
        nn.init.zeros_(self.body[-1].bias)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std)))
        self.contact_slice = None
        if init_log_std_no_contact is not None:
            if contact_slice is None:
                raise ValueError("init_log_std_no_contact needs contact_slice, where the observation's contact bits are")
            self.contact_slice = slice(*contact_slice)
            self.log_std_no_contact = nn.Parameter(torch.full((action_dim,), float(init_log_std_no_contact)))

    def scales(self) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(the std where a fingertip touches, the std where none does or None), each (action_dim,)."""
        free = None if self.contact_slice is None else self.log_std_no_contact.clamp(-5.0, 1.0).exp()
        return self.log_std.clamp(-5.0, 1.0).exp(), free

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.body(self.norm(obs))
        touching, free_scale = self.scales()
        scale = touching.expand_as(loc)
        if self.contact_slice is not None:
            free = obs[..., self.contact_slice].sum(-1, keepdim=True) < 0.5
            scale = torch.where(free, free_scale.expand_as(loc), scale)
        return loc, scale

    @torch.no_grad()
    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.body(self.norm(obs)))


class ActorInference:
    """``Actor.forward`` for one observation, in numpy: a CPU rollout worker's action draws.

    Why not the torch module: at batch 1 a forward is five matrix-vector products with 7 MB of weights
    and a few dozen tiny ops. torch's MKL sgemv on this AMD EPYC takes 97 us for a 1024 x 1024 layer
    where numpy's OpenBLAS takes 44 us, and numpy's per-op overhead is a fraction of torch's; a worker's
    control step, interleaved with the torch forward in two side-by-side processes, took 7.5-7.9 ms
    against 8.2-8.4 ms (benchmarks/bench_pipeline.py). The numbers are the module's to
    float32 rounding (the products sum in another order; tested), so PPO's batches are not bit for bit
    the torch path's; the exploration scales are torch's own, computed once per copy. Needs numpy's BLAS
    at one thread (``threadpoolctl``), as the workers set it: at two per worker the gemv threads spin
    against the other worker's simulation (19 ms a step, measured)."""

    def __init__(self, actor: Actor):
        with torch.no_grad():
            self.mean = actor.norm.mean.numpy().copy()
            self.std = actor.norm.std().numpy()  # the module's divisor, the same bits
            self.clip = actor.norm.clip
            linears = [m for m in actor.body if isinstance(m, nn.Linear)]
            self.layers = [(m.weight.numpy().copy(), m.bias.numpy().copy()) for m in linears]
            touching, free = actor.scales()
            self.scale = touching[None].clone()
            self.contact_slice = actor.contact_slice
            if self.contact_slice is not None:
                self.scale_no_contact = free[None].clone()

    def __call__(self, obs: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(loc, scale), each (1, action_dim) float32 tensors, for one observation (obs_dim,)."""
        obs = np.asarray(obs, dtype=np.float32).reshape(-1)
        h = np.clip((obs - self.mean) / self.std, -self.clip, self.clip)
        last = len(self.layers) - 1
        for i, (weight, bias) in enumerate(self.layers):
            h = weight @ h + bias
            if i < last:  # ELU (alpha 1): h where h > 0, expm1(h) elsewhere
                h = np.maximum(h, 0.0) + np.expm1(np.minimum(h, 0.0))
        loc = torch.from_numpy(h.astype(np.float32, copy=False)).reshape(1, -1)
        if self.contact_slice is not None and float(obs[self.contact_slice].sum()) < 0.5:
            return loc, self.scale_no_contact
        return loc, self.scale


class Critic(nn.Module):
    def __init__(self, obs_dim: int, hidden: list[int]):
        super().__init__()
        self.norm = RunningNorm(obs_dim)
        self.body = mlp(obs_dim, hidden, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.body(self.norm(obs))
