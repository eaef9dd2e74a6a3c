"""The baseline families: each one's configuration class, model class, deployment (the state it keeps between
control steps of a trial, in its modeling module) and the Dataset view it trains on.

A family's modeling module is imported when its model or deployment is first asked for, as LeRobot's policy
factory does: a process that scores an ACT checkpoint (every evaluation, collection and Ray worker) does not
pay for importing diffusers, a few seconds at each worker's start."""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable

from torch import nn

from unidex_bench.baselines.act.configuration_act import VARIANTS as ACT_VARIANTS
from unidex_bench.baselines.act.configuration_act import ACTConfig
from unidex_bench.baselines.bct.configuration_bct import BCTConfig
from unidex_bench.baselines.common import typed_config
from unidex_bench.baselines.diffusion.configuration_diffusion import DiffusionConfig


@dataclass(frozen=True)
class Family:
    config_cls: type
    modeling: str  # the module that holds the two classes below
    model_name: str
    deployment_name: str  # (model, config) -> reset(generators), select_action(observation tensors)
    dataset_view: Callable  # model config -> DemonstrationDataset keyword arguments

    @property
    def model_cls(self) -> type:
        return getattr(importlib.import_module(self.modeling), self.model_name)

    @property
    def deployment_cls(self) -> type:
        return getattr(importlib.import_module(self.modeling), self.deployment_name)


FAMILIES = {
    "act": Family(ACTConfig, "unidex_bench.baselines.act.modeling_act", "ACTModel", "ACTDeployment",
                  lambda c: dict(chunk=c.chunk, obs_horizon=1, action_offset=0, obs_keys=c.obs_keys)),
    "diffusion": Family(DiffusionConfig, "unidex_bench.baselines.diffusion.modeling_diffusion", "DiffusionModel",
                        "DiffusionDeployment", lambda c: dict(
        chunk=c.horizon, obs_horizon=c.obs_horizon, action_offset=-(c.obs_horizon - 1), obs_keys=c.obs_keys)),
    "bct": Family(BCTConfig, "unidex_bench.baselines.bct.modeling_bct", "BCTModel", "BCTDeployment", lambda c: dict(
        chunk=c.context if c.supervise_all_steps else 1, obs_horizon=c.context,
        action_offset=-(c.context - 1) if c.supervise_all_steps else 0, obs_keys=c.obs_keys)),
}

# The zoo's eight baselines: name -> (family, model settings beyond the family's defaults)
ZOO = {**{name: ("act", flags) for name, flags in ACT_VARIANTS.items()},
       "diffusion_policy": ("diffusion", {}), "bc_transformer": ("bct", {})}


def family(name: str) -> Family:
    if name not in FAMILIES:
        raise ValueError(f"unknown baseline family {name!r}; known: {sorted(FAMILIES)}")
    return FAMILIES[name]


def model_config(family_name: str, model: dict):
    """The family's typed model configuration (no network is built)."""
    return typed_config(family(family_name).config_cls, model)


def build_model(family_name: str, model: dict, stats: dict | None = None):
    """(typed model config, nn.Module)."""
    cfg = model_config(family_name, model)
    net: nn.Module = family(family_name).model_cls(cfg, stats)
    return cfg, net
