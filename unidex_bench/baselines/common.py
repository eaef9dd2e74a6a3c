"""What every baseline family shares: the observation layouts, the normalizer that travels inside a
checkpoint, the configuration base class and the small network blocks.

Observation layouts (key -> per-step shape) are those of the task's observation modes:
``visuotactile`` = pcd (512, 6), proprio (42), contact (4); ``state_baseline`` = proprio, object_id (15),
object_pose (7); ``state_baseline_contact`` adds contact (4). A checkpoint records the layout it was
trained on and refuses observations of another (``check_layout``).
"""

from __future__ import annotations

import dataclasses
import json
from collections import deque
from pathlib import Path

import numpy as np
import torch
from torch import nn

from unidex_bench.tasks.grasp_lift import OBJECT_IDS
from unidex_bench.tasks.observations.pointcloud import NUM_POINTS

ACTION_DIM = 21  # the absolute task-space target of eq. (action), control mode pd_wrist_fingertip_target
CONTROL_MODE = "pd_wrist_fingertip_target"
KEY_SHAPES = {"pcd": (NUM_POINTS, 6), "proprio": (42,), "contact": (4,), "object_id": (len(OBJECT_IDS),),
              "object_pose": (7,)}
OBS_MODE_KEYS = {
    "visuotactile": ("pcd", "proprio", "contact"),
    "state_baseline": ("proprio", "object_id", "object_pose"),
    "state_baseline_contact": ("proprio", "object_id", "object_pose", "contact"),
}


class StateInputs:
    """The inputs of the state-based baselines (paper Sec. "Compared configurations"): proprioception,
    one-hot object id and ground-truth object pose, plus the 4 contact bits when ``contact``."""

    contact: bool

    @property
    def obs_mode(self) -> str:
        return "state_baseline_contact" if self.contact else "state_baseline"

    @property
    def obs_keys(self) -> tuple[str, ...]:
        return OBS_MODE_KEYS[self.obs_mode]


def layout_of(obs_mode: str) -> dict[str, list[int]]:
    return {k: list(KEY_SHAPES[k]) for k in OBS_MODE_KEYS[obs_mode]}


class LayoutError(ValueError):
    """Observations that do not match the layout a checkpoint was trained on."""


def check_layout(obs: dict, layout: dict[str, list[int]], obs_mode: str) -> None:
    """Raise a LayoutError naming the first key that is missing or shaped differently."""
    if not isinstance(obs, dict):
        raise LayoutError(f"this policy takes the dict observation of obs_mode {obs_mode!r} ({layout}); got a "
                          f"{type(obs).__name__}: evaluate it with obs_mode={obs_mode!r}")
    for key, shape in layout.items():
        if key not in obs:
            raise LayoutError(f"observation has no key {key!r} (it has {sorted(obs)}); this checkpoint was trained on "
                              f"{layout}: evaluate it with obs_mode={obs_mode!r}")
        got = tuple(np.shape(obs[key]))[1:]
        if got != tuple(shape):
            raise LayoutError(f"observation {key!r} has per-env shape {got}; this checkpoint was trained on {key} "
                              f"{tuple(shape)} (layout {layout}, obs_mode {obs_mode!r})")


class Normalizer(nn.Module):
    """Dataset statistics as buffers, so they are saved inside ``model.safetensors`` with the weights.

    ``zscore`` for ACT and BC-T (as ACT does), ``minmax`` to [-1, 1] for Diffusion Policy (its sample
    clipping assumes that range)."""

    def __init__(self, stats: dict | None = None, dims: dict[str, int] | None = None):
        super().__init__()
        dims = dims or {"action": ACTION_DIM, "proprio": 42, "object_pose": 7}
        for key, d in dims.items():
            for stat, fill in (("mean", 0.0), ("std", 1.0), ("min", -1.0), ("max", 1.0)):
                value = torch.full((d,), fill)
                if stats is not None and f"{key}_{stat}" in stats:
                    value = torch.as_tensor(np.asarray(stats[f"{key}_{stat}"]), dtype=torch.float32)
                self.register_buffer(f"{key}_{stat}", value)

    def _get(self, key, stat):
        return getattr(self, f"{key}_{stat}")

    def zscore(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return (x - self._get(key, "mean")) / self._get(key, "std")

    def unzscore(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return x * self._get(key, "std") + self._get(key, "mean")

    def _span(self, key):
        lo, hi = self._get(key, "min"), self._get(key, "max")
        return lo, torch.clamp(hi - lo, min=1e-4)  # a constant dimension maps to -1

    def minmax(self, key: str, x: torch.Tensor) -> torch.Tensor:
        lo, span = self._span(key)
        return (x - lo) / span * 2.0 - 1.0

    def unminmax(self, key: str, x: torch.Tensor) -> torch.Tensor:
        lo, span = self._span(key)
        return (x + 1.0) / 2.0 * span + lo


def cast_weights(net: nn.Module, dtype: torch.dtype) -> nn.Module:
    """Cast ``net``'s parameters to ``dtype`` in place, keeping every buffer (the normalization statistics,
    fixed constants) in its own dtype, for reduced-precision inference."""
    buffers = {name: b.detach().clone() for name, b in net.named_buffers()}
    net.to(dtype)
    for name, b in net.named_buffers():
        b.data = buffers[name]
    return net


def mlp(sizes: list[int], norm: bool = True, final_act: bool = True) -> nn.Sequential:
    """Linear layers with LayerNorm + ReLU between them (no BatchNorm: batches of one at deployment)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or final_act:
            if norm:
                layers.append(nn.LayerNorm(sizes[i + 1]))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


@dataclasses.dataclass
class TrainConfig:
    """The training schedule. The unit of training is gradient steps x batch size (``steps`` x
    ``batch_size`` samples); ``epoch_note`` in a configuration file says how the paper's epochs map to it."""

    steps: int = 6000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    grad_clip: float = 10.0
    ema_decay: float = 0.9999  # with diffusers' warm-up (power 3/4, as Diffusion Policy): ~0.998 at 6k steps
    ema_power: float = 0.75
    val_every: int = 500
    val_batches: int = 8
    save_every: int = 500
    snapshot_every: int = 0  # 0: none; else copies of the deployable weights for model selection
    num_workers: int = 0
    seed: int = 0
    val_fraction: float = 0.1
    per_object: int | None = None  # the first N kept demonstrations of each object (None: all of them)
    # "bf16": the training forward pass under CPU autocast (bf16 matrix products where the CPU has bf16
    # units; weights, optimizer and validation stay fp32): a different rounding, so its own runs
    precision: str = "fp32"
    time_budget_min: float | None = None  # stop (and save) after this many minutes of one run; resume continues


@dataclasses.dataclass
class BaselineConfig:
    """A named baseline: its family's model configuration plus the schedule. Files under
    ``baselines/configs/`` are these, as JSON."""

    name: str
    family: str
    scale: str
    model: dict
    train: TrainConfig
    epoch_note: str = ""

    def to_dict(self) -> dict:
        return dict(name=self.name, family=self.family, scale=self.scale, model=self.model,
                    train=dataclasses.asdict(self.train), epoch_note=self.epoch_note)

    @classmethod
    def from_dict(cls, d: dict) -> "BaselineConfig":
        known = {f.name for f in dataclasses.fields(TrainConfig)}
        unknown = set(d.get("train", {})) - known
        if unknown:
            raise ValueError(f"unknown training keys {sorted(unknown)}; known: {sorted(known)}")
        return cls(name=d["name"], family=d["family"], scale=d.get("scale", "custom"), model=dict(d["model"]),
                   train=TrainConfig(**d.get("train", {})), epoch_note=d.get("epoch_note", ""))

    @classmethod
    def load(cls, path: Path) -> "BaselineConfig":
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a baseline configuration ({e}); see baselines/configs/ for examples") from None


def typed_config(cls, d: dict):
    """A family's model dataclass from a dict, naming unknown keys."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {sorted(unknown)}; known: {sorted(known)}")
    return cls(**d)


class ObservationFrames:
    """The last ``length`` observations of every environment, stacked on dim 1 (B, length, ...): the
    first observation of a trial repeated to fill the stack, as the Dataset pads a trajectory's start."""

    def __init__(self, length: int):
        self.length = int(length)
        self._frames: deque | None = None

    def push(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if self._frames is None:
            self._frames = deque([obs] * self.length, maxlen=self.length)
        else:
            self._frames.append(obs)
        return {k: torch.stack([f[k] for f in self._frames], 1) for k in obs}
