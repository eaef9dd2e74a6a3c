"""Baseline checkpoints as evaluator policies, batched over the evaluator's environments.

Each family's modeling module owns its deployment (LeRobot's ``select_action``): the state a rollout keeps
between control steps (``ACTDeployment``: temporal ensembling or open-loop chunks; ``DiffusionDeployment``:
observation frames and the plan; ``BCTDeployment``: the frame stack), reset per trial so that outcomes do
not depend on how trials are batched. This adapter checks the observations against the checkpoint's
layout and hands them to it; the same adapter runs under the deployment loop on hardware.

ACT policies can run faster (``configure_inference``): weights in bf16 (the CPU's AMX / AVX512-BF16
matrix units; normalization and the returned targets stay fp32) and the dense blocks compiled by
torch.compile. Both change float rounding, so they are recorded in the policy's metadata and an
evaluation with them is its own run.
"""

from __future__ import annotations

import numpy as np
import torch

from unidex_bench.baselines.common import ACTION_DIM, CONTROL_MODE, cast_weights, check_layout, layout_of
from unidex_bench.baselines.registry import build_model, family as family_of
from unidex_bench.evaluation.policy import Policy
from unidex_bench.references.sets import UNRECORDED_REFERENCE_SET


PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}


def inference_features() -> str:
    """The CPU's vector and matrix features that torch's kernels use here (for benchmarks and records)."""
    extra = [name for name, has in (("AMX", torch.cpu._is_amx_tile_supported()),
                                    ("AVX512_BF16", torch.cpu._is_avx512_bf16_supported())) if has]
    return "+".join([torch.backends.cpu.get_cpu_capability(), *extra])


def _obs_tensors(obs: dict, keys) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.asarray(obs[k]), dtype=torch.float32) for k in keys}


def _generators(seeds, n: int) -> list[torch.Generator]:
    seeds = list(seeds) if seeds is not None else list(range(n))
    return [torch.Generator().manual_seed(int(s) % (2**63)) for s in seeds]


class BaselinePolicy(Policy):
    """A trained baseline (``config.json`` says ``architecture: baseline``) on absolute 21-D targets."""

    control_mode = CONTROL_MODE
    action_dim = ACTION_DIM

    def __init__(self, family: str, name: str, model: dict, obs_mode: str, layout: dict | None = None,
                 control_mode: str = CONTROL_MODE, temporal_ensemble: bool | None = None, **provenance):
        self.family, self.name, self.obs_mode = family, name, obs_mode
        if control_mode != CONTROL_MODE:
            raise ValueError(f"baselines act in {CONTROL_MODE!r}, the checkpoint says {control_mode!r}")
        self.layout = layout or layout_of(obs_mode)
        self.cfg, self.net = build_model(family, model)
        self.net.eval()
        self.provenance = provenance
        if temporal_ensemble is not None and family == "act":
            self.cfg.temporal_ensemble = bool(temporal_ensemble)
        self.precision, self.compiled = "fp32", False
        self.deployment = family_of(family).deployment_cls(self.net, self.cfg)
        self._n = 0

    @property
    def trained_reference_set(self) -> str:
        """The reference set its demonstrations were collected on: the evaluator's default for it, so that
        its records pool with those of its training data's set. Generalists do not observe references,
        so the set only names the protocol; checkpoints from before datasets recorded it used
        scripted-v1."""
        dataset = self.provenance.get("training", {}).get("dataset", {})
        return dataset.get("reference_set") or UNRECORDED_REFERENCE_SET

    @property
    def trained_task_version(self) -> int | None:
        """The task version its demonstrations were collected on: the evaluator's and select's default
        for it (None for checkpoints from before training recorded it: they run on the current version)."""
        return self.provenance.get("training", {}).get("dataset", {}).get("task_version")

    @property
    def temporal_ensemble(self) -> bool | None:
        return self.cfg.temporal_ensemble if self.family == "act" else None

    @temporal_ensemble.setter
    def temporal_ensemble(self, on: bool) -> None:
        if self.family != "act":
            raise ValueError(f"temporal ensembling is an ACT setting; {self.name} is a {self.family} policy")
        self.cfg.temporal_ensemble = bool(on)

    def configure_inference(self, precision: str = "fp32", compile: bool = False) -> None:
        """ACT only: cast the weights to ``precision`` ("fp32" or "bf16"; one way, after the weights are
        loaded) and/or torch.compile the dense blocks."""
        if precision not in PRECISIONS:
            raise ValueError(f"precision {precision!r}: choose one of {sorted(PRECISIONS)}")
        if (precision != "fp32" or compile) and self.family != "act":
            raise ValueError(f"reduced precision and compilation are ACT settings; {self.name} is a {self.family} "
                             "policy: evaluate it in fp32, uncompiled")
        if precision == "fp32" and self.precision != "fp32":
            raise ValueError(f"the weights were cast to {self.precision}; load the checkpoint again for fp32")
        if precision != self.precision:
            cast_weights(self.net, PRECISIONS[precision])
            self.precision = precision
        if compile and not self.compiled:
            self.net.compile_dense_blocks()
            self.compiled = True

    def metadata(self) -> dict:
        meta = super().metadata()
        meta.update(family=self.family, layout=self.layout)
        if self.precision != "fp32":  # absent: fp32 (the records made before this setting existed)
            meta.update(inference_precision=self.precision)
        if self.compiled:
            meta.update(compiled=True)
        if self.family == "act":
            meta.update(temporal_ensemble=self.cfg.temporal_ensemble,
                        temporal_ensemble_k=self.cfg.temporal_ensemble_k if self.cfg.temporal_ensemble else None)
        return meta

    def reset(self, num_envs: int, keys=None) -> None:
        self._n = num_envs
        self.deployment.reset(_generators(keys, num_envs))

    @property
    def last_chunk(self):
        """ACT: the newest predicted chunk (B, chunk, 21), which the deployment loop logs; None otherwise."""
        return getattr(self.deployment, "last_chunk", None)

    def act(self, obs) -> np.ndarray:
        check_layout(obs, self.layout, self.obs_mode)
        n = np.shape(obs[next(iter(self.layout))])[0]
        if n != self._n:
            raise ValueError(f"observations for {n} envs; reset() was called for {self._n}")
        x = _obs_tensors(obs, self.cfg.obs_keys)
        with torch.inference_mode():
            action = self.deployment.select_action(x)
        return action.numpy().astype(np.float32)
