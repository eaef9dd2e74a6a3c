"""Optimizer and tensor state as flat safetensors dicts (no pickle), written atomically."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_file

from unidex_bench.paths import atomic_write


def save_tensors(tensors: dict, path: Path, metadata: dict | None = None) -> None:
    """A safetensors file through the atomic-write helper (temp file, fsync, rename)."""
    cpu = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    atomic_write(Path(path), lambda tmp: save_file(cpu, tmp, metadata=metadata))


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
