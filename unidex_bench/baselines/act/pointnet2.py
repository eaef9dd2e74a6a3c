"""PointNet++ set abstraction (Qi et al. 2017) in pure PyTorch, for the labeled 512 x 6 cloud.

Written here because the maintained implementations need compiled CUDA/C++ ops (pointnet2_ops,
torch-cluster, pytorch3d) with no usable CPU wheels. Choices:
- Farthest-point sampling starts from the point farthest from the cloud's centroid, not from index 0,
  so the sampled centroids (and the encoder's output) do not depend on the order of the points; it is
  vectorized over the batch (one loop step per centroid).
- The ball query takes the ``nsample`` nearest points within the radius by top-k (2x faster than
  sorting); groups with fewer points repeat the nearest (the centroid itself), as the original does.
- Radii are in metres (the cloud is metric, in the scene frame); grouped offsets are divided by the
  radius so every level sees offsets of order one.
- Every level also sees where its centroid is: the absolute position, centred on the workspace and
  scaled to order one (``xyz_center``, ``xyz_scale``). With relative offsets alone the object's place
  reached only the last level at centimetre scale, and a trained ACT ignored it, predicting the same
  approach for every placement (its action spread at the first step was 0.2 cm against the
  demonstrations' 12.8 cm) and relying on proprioception, which gives the way only once on it.
- LayerNorm instead of BatchNorm: deployment runs batches of one.
- Pooling is ``amax``, not ``max(dim).values``: the same values without computing the argmax indices,
  which made ``max`` about 8x slower on CPU. Its gradient splits evenly between tied maxima (the
  repeated centroid rows of an under-full group), whose sum is the gradient ``max`` gives one of them.
- Positions stay fp32 (sampling, grouping, offsets); each level's MLP input is cast to the MLP's own
  weight dtype, so a model whose weights were cast to bf16 for inference runs its MLPs in bf16.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from unidex_bench.baselines.common import mlp


@torch.no_grad()
def farthest_point_sample(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """(B, N, 3) -> (B, npoint) indices; the first is the point farthest from the centroid.

    Small CPU batches (deployment) use fpsample's C++ vanilla FPS from the same start, which gives the
    same indices; large (training) batches use the batched torch loop, whose per-centroid step (~30 us)
    is shared by the whole batch."""
    B, N, _ = xyz.shape
    start = ((xyz - xyz.mean(1, keepdim=True)) ** 2).sum(-1).argmax(-1)
    if xyz.device.type == "cpu" and B <= 8:
        import fpsample

        pts = xyz.detach().float().cpu().numpy()
        idx = [fpsample.fps_sampling(p, npoint, start_idx=int(s)).astype(np.int64) for p, s in zip(pts, start.tolist())]
        return torch.as_tensor(np.stack(idx), device=xyz.device)
    return _fps_torch(xyz, npoint, start)


def _fps_torch(xyz: torch.Tensor, npoint: int, farthest: torch.Tensor) -> torch.Tensor:
    B, N, _ = xyz.shape
    batch = torch.arange(B, device=xyz.device)
    dist = torch.full((B, N), float("inf"), device=xyz.device, dtype=xyz.dtype)
    idx = torch.empty(B, npoint, dtype=torch.long, device=xyz.device)
    for i in range(npoint):
        idx[:, i] = farthest
        d = ((xyz - xyz[batch, farthest][:, None]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        farthest = dist.argmax(-1)
    return idx


@torch.no_grad()
def ball_query(xyz: torch.Tensor, centroids: torch.Tensor, radius: float, nsample: int) -> torch.Tensor:
    """(B, N, 3), (B, S, 3) -> (B, S, nsample) indices of the nearest points within ``radius``."""
    d2 = ((centroids[:, :, None] - xyz[:, None]) ** 2).sum(-1)  # (B, S, N)
    k = min(nsample, xyz.shape[1])
    d2k, idx = d2.topk(k, dim=-1, largest=False)
    idx = torch.where(d2k > radius * radius, idx[..., :1], idx)
    if k < nsample:
        idx = torch.cat([idx, idx[..., :1].expand(-1, -1, nsample - k)], -1)
    return idx


def gather(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), idx (B, ...) -> (B, ..., C)."""
    B = points.shape[0]
    batch = torch.arange(B, device=points.device).view(B, *([1] * (idx.dim() - 1)))
    return points[batch, idx]


class SetAbstraction(nn.Module):
    def __init__(self, npoint: int | None, radius: float, nsample: int, in_features: int, widths: list[int],
                 xyz_center=(0.0, 0.0, 0.0), xyz_scale: float = 1.0):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.register_buffer("xyz_center", torch.tensor(xyz_center, dtype=torch.float32), persistent=False)
        self.xyz_scale = xyz_scale
        self.mlp = mlp([in_features + (3 if npoint is None else 6), *widths])

    @property
    def dtype(self) -> torch.dtype:
        return self.mlp[0].weight.dtype

    def place(self, xyz: torch.Tensor) -> torch.Tensor:
        return (xyz - self.xyz_center.to(xyz.dtype)) / self.xyz_scale

    def forward(self, xyz: torch.Tensor, features: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        """(B, N, 3), (B, N, C) -> centroids (B, S, 3) and their features (B, S, widths[-1]); the group of
        all points gives (None, (B, 1, widths[-1]))."""
        if self.npoint is None:
            return None, self.pool(torch.cat([self.place(xyz), features.to(xyz.dtype)], -1)[:, None])
        centroids = gather(xyz, farthest_point_sample(xyz, self.npoint))
        nbrs = ball_query(xyz, centroids, self.radius, self.nsample)
        offsets = (gather(xyz, nbrs) - centroids[:, :, None]) / self.radius
        where = self.place(centroids)[:, :, None].expand(-1, -1, self.nsample, -1)
        grouped = torch.cat([offsets, where, gather(features, nbrs).to(xyz.dtype)], -1)
        return centroids, self.pool(grouped)

    def pool(self, grouped: torch.Tensor) -> torch.Tensor:
        """The shared MLP over each group's points, max-pooled: (B, S, K, C) -> (B, S, C')."""
        return self.mlp(grouped.to(self.dtype)).amax(dim=2)


class PointNet2Encoder(nn.Module):
    """Set abstraction levels, the last a group of all points, max-pooled to one token of ``out_dim``."""

    def __init__(self, levels, in_features: int, out_dim: int, xyz_center=(0.0, 0.0, 0.0), xyz_scale: float = 1.0):
        super().__init__()
        mods, c = [], in_features
        for lv in levels:
            mods.append(SetAbstraction(lv.npoint, lv.radius, lv.nsample, c, lv.mlp, xyz_center, xyz_scale))
            c = lv.mlp[-1]
        if levels[-1].npoint is not None:
            mods.append(SetAbstraction(None, 0.0, 0, c, [c], xyz_center, xyz_scale))
        self.levels = nn.ModuleList(mods)
        self.out = nn.Linear(c, out_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3 + F) -> (B, out_dim)."""
        xyz, feats = points[..., :3].contiguous(), points[..., 3:]
        for level in self.levels:
            new_xyz, feats = level(xyz, feats)
            xyz = new_xyz if new_xyz is not None else xyz
        return self.out(feats[:, 0])
