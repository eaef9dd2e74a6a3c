"""Optimizer and tensor state as flat safetensors dicts (no pickle), written atomically."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_file

from unidex_bench.paths import atomic_write, atomic_write_text, file_sha256


def save_tensors(tensors: dict, path: Path, metadata: dict | None = None) -> None:
    """A safetensors file through the atomic-write helper (temp file, fsync, rename)."""
    cpu = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    atomic_write(Path(path), lambda tmp: save_file(cpu, tmp, metadata=metadata))


def half_matrices(state: dict) -> dict:
    """``state`` with every floating-point weight matrix in float16 (vectors, such as biases and
    normalization statistics, keep their dtype): half a checkpoint's size; the evaluator loads it into the
    float32 model."""
    return {k: v.half() if v.is_floating_point() and v.dim() >= 2 else v for k, v in state.items()}


def save_checkpoint_pair(folder: Path, tensors: dict, config: dict) -> None:
    """An evaluator checkpoint: ``model.safetensors``, then ``config.json`` naming the weights' sha256. The
    config is written last, so a save interrupted between the two files leaves a pair the loader
    recognizes as torn."""
    folder = Path(folder)
    save_tensors(tensors, folder / "model.safetensors")
    config = dict(config, weights_sha256=file_sha256(folder / "model.safetensors"))
    atomic_write_text(folder / "config.json", json.dumps(config, indent=1))


def flatten_optimizer(optim: torch.optim.Optimizer) -> tuple[dict, dict]:
    """(tensors ``optim.<param index>.<name>``, JSON-able param groups)."""
    sd = optim.state_dict()
    tensors = {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"optim.{idx}.{k}"] = torch.as_tensor(v)
    return tensors, dict(param_groups=sd["param_groups"])


def unflatten_optimizer(tensors: dict, meta: dict | str) -> dict:
    """The inverse of ``flatten_optimizer``: an optimizer state dict."""
    meta = json.loads(meta) if isinstance(meta, str) else meta
    state: dict[int, dict] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, idx, name = k.split(".", 2)
            state.setdefault(int(idx), {})[name] = v
    return dict(state=state, param_groups=meta["param_groups"])
