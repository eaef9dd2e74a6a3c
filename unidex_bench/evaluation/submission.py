"""Where a policy comes from: a built-in name, a checkpoint directory (config.json + model.safetensors,
never pickle), a Python entry point ``module:factory``, or a remote server ``ws://host:port``."""

from __future__ import annotations

import importlib
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

from unidex_bench.evaluation.policy import BUILTIN, Policy
from unidex_bench.paths import file_sha256


class CheckpointError(ValueError):
    """A checkpoint directory is missing a file, or its config and weights do not fit."""


class MLPPolicy(Policy):
    """An MLP over the flat ``state`` observation with tanh outputs: the architecture of checkpoint
    directories whose config.json says "architecture": "mlp"."""

    def __init__(self, obs_dim: int, action_dim: int, hidden=(256, 256), name="mlp", obs_mode="state",
                 control_mode="pd_wrist_fingertip_residual"):
        layers, d = [], obs_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ELU()]
            d = h
        layers.append(nn.Linear(d, action_dim))
        self.net = nn.Sequential(*layers)
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.name, self.obs_mode, self.control_mode = name, obs_mode, control_mode

    def act(self, obs) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        with torch.no_grad():
            return torch.tanh(self.net(x)).numpy()


def _specialist(**kwargs):
    from unidex_bench.specialists.policy import SpecialistPolicy

    return SpecialistPolicy(**kwargs)


def _baseline(**kwargs):
    from unidex_bench.baselines.policy import BaselinePolicy

    return BaselinePolicy(**kwargs)


ARCHITECTURES = {"mlp": MLPPolicy, "specialist": _specialist, "baseline": _baseline}


def load_checkpoint(folder: Path) -> Policy:
    from safetensors.torch import load_file

    folder = Path(folder)
    config_path, weights = folder / "config.json", folder / "model.safetensors"
    if not config_path.is_file():
        raise CheckpointError(f"{config_path}: missing; a checkpoint directory holds config.json and model.safetensors")
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{config_path}: not valid JSON ({e})") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{config_path}: expected a JSON object, got {type(config).__name__}")
    if not weights.is_file():
        weights = _weights_from_store(folder, config.get("weights_sha256"))
    arch = config.get("architecture")
    if arch not in ARCHITECTURES:
        raise CheckpointError(f"{config_path}: key 'architecture' is {arch!r}; known: {sorted(ARCHITECTURES)}")
    recorded = config.get("weights_sha256")
    actual = file_sha256(weights)
    if recorded is not None and recorded != actual:
        raise CheckpointError(f"{folder}: config.json names weights with sha256 {str(recorded)[:12]}..., but "
                              f"model.safetensors has {actual[:12]}...: the pair is torn (a save was interrupted, "
                              "or one file was replaced); save the checkpoint again")
    kwargs = {k: v for k, v in config.items() if k not in ("architecture", "weights_sha256", "float16_of")}
    try:
        policy = ARCHITECTURES[arch](**kwargs)
    except CheckpointError:
        raise
    except (TypeError, ValueError, KeyError, AttributeError, IndexError) as e:  # a wrong-typed or missing value
        raise CheckpointError(f"{config_path}: does not fit architecture {arch!r}: {type(e).__name__}: {e}") from None
    try:
        state = load_file(str(weights))
    except Exception as e:
        raise CheckpointError(f"{weights}: not a readable safetensors file ({e})") from None
    try:
        policy.net.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(f"{weights}: weights do not fit {config_path.name}: {e}") from None
    policy.checkpoint_sha256 = actual
    return policy


def _weights_from_store(folder: Path, sha256: str | None) -> Path:
    """The weights of a checkpoint folder whose model.safetensors was pruned from the checkout to the
    artifact budget: restored, byte for byte, from git history (a full clone)."""
    from unidex_bench.utils.artifact_store import locate, pruned_under

    missing = folder / "model.safetensors"
    entries = pruned_under(missing)
    if entries:
        # older configs do not name their weights: then the latest entry for this path does
        sha256 = sha256 if any(e["sha256"] == sha256 for e in entries) else entries[-1]["sha256"]
        try:
            found = locate(str(folder.resolve()), sha256, restore=True)
        except FileNotFoundError as e:
            raise CheckpointError(f"{missing}: {e}") from None
        if found is not None and found.exact and (found.folder / "model.safetensors").is_file():
            return found.folder / "model.safetensors"
    raise CheckpointError(f"{missing}: missing; a checkpoint directory holds config.json and model.safetensors")


def save_checkpoint(policy: MLPPolicy, folder: Path, **config) -> Path:
    from unidex_bench.utils.torch_state import save_checkpoint_pair

    folder = Path(folder)
    save_checkpoint_pair(folder, policy.net.state_dict(), dict(architecture="mlp", **config))
    return folder


def prepare_policy(spec: str, timeout: float = 30.0, temporal_ensemble: bool | None = None,
                   precision: str = "fp32", compile: bool = False) -> Policy:
    """``load_policy`` plus the evaluator's settings: ACT's temporal ensembling (None: the checkpoint's
    setting) and its inference path (``BaselinePolicy.configure_inference``). The evaluator's main
    process and each of its rollout workers prepare a policy this one way."""
    policy = load_policy(spec, timeout=timeout)
    if temporal_ensemble is not None:
        if not hasattr(policy, "temporal_ensemble") or policy.temporal_ensemble is None:
            raise ValueError(f"{spec}: temporal ensembling is an ACT setting; this policy has none")
        policy.temporal_ensemble = temporal_ensemble
    if precision != "fp32" or compile:
        if not hasattr(policy, "configure_inference"):
            raise ValueError(f"{spec}: reduced precision and compilation apply to ACT checkpoints only")
        policy.configure_inference(precision, compile)
    return policy


def load_policy(spec: str, timeout: float = 30.0) -> Policy:
    """``spec``: 'reference_replay', 'random', a checkpoint directory, 'module:factory' or 'ws://host:port'."""
    if spec in BUILTIN:
        return BUILTIN[spec]()
    if spec.startswith(("ws://", "wss://")):
        from unidex_bench.evaluation.remote import RemotePolicy

        return RemotePolicy(spec, timeout=timeout)
    if Path(spec).is_dir():
        return load_checkpoint(Path(spec))
    if ":" in spec:
        module, _, factory = spec.partition(":")
        # a module in the working directory imports as `python -m` would import it (as uvicorn's app-dir
        # does); kept on the path, which spawned workers inherit
        if os.getcwd() not in sys.path:
            sys.path.insert(0, os.getcwd())
        try:
            policy = getattr(importlib.import_module(module), factory)()
        except (ImportError, AttributeError) as e:
            raise ValueError(f"cannot load the entry point {spec!r}: {e}") from None
        if not callable(getattr(policy, "act", None)):
            raise ValueError(f"{spec!r} returned {type(policy).__name__}, which has no act(obs)")
        return policy
    raise ValueError(f"unknown policy {spec!r}: use {sorted(BUILTIN)}, a checkpoint directory "
                     "(config.json + model.safetensors), 'module:factory' or 'ws://host:port'")
