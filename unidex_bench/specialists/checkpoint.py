"""Specialist checkpoints without pickle.

``config.json`` + ``model.safetensors`` (the actor) form a submission directory the evaluator loads.
``trainer_state.safetensors`` holds everything a resumed run needs (actor, critic, Adam moments,
counters) in one file, replaced atomically, so a run killed mid-save resumes from the previous one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file


def _atomic_save(tensors: dict, path: Path, metadata: dict | None = None) -> None:
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def _atomic_text(text: str, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_policy(folder: Path, actor_net, meta: dict) -> None:
    """The evaluator's view of a specialist: architecture 'specialist', flat ``state`` observation."""
    folder = Path(folder)
    _atomic_save(actor_net.state_dict(), folder / "model.safetensors")
    config = dict(architecture="specialist", obs_mode="state", control_mode="pd_wrist_fingertip_residual", **meta)
    _atomic_text(json.dumps(config, indent=1), folder / "config.json")


def _flatten_optim(optim: torch.optim.Optimizer) -> tuple[dict, dict]:
    sd = optim.state_dict()
    tensors = {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"optim.{idx}.{k}"] = torch.as_tensor(v)
    return tensors, dict(param_groups=sd["param_groups"])


def save_trainer_state(folder: Path, config: dict, actor_net, critic_net, optim, update: int, frames: int,
                       wall_s: float) -> None:
    tensors = {f"actor.{k}": v for k, v in actor_net.state_dict().items()}
    tensors.update({f"critic.{k}": v for k, v in critic_net.state_dict().items()})
    opt_tensors, opt_meta = _flatten_optim(optim)
    tensors.update(opt_tensors)
    meta = dict(config=json.dumps(config), optim=json.dumps(opt_meta), update=str(update), frames=str(frames),
                wall_s=str(wall_s))
    _atomic_save(tensors, Path(folder) / "trainer_state.safetensors", meta)


def load_trainer_state(folder: Path) -> dict:
    from safetensors import safe_open

    path = Path(folder) / "trainer_state.safetensors"
    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata()
        tensors = load_file(str(path))
        config = json.loads(meta["config"])
        opt_meta = json.loads(meta["optim"])
    except Exception as e:
        raise ValueError(f"{path}: not a readable trainer state ({e}); delete it to start the run afresh") from None
    state: dict[int, dict] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, idx, name = k.split(".", 2)
            state.setdefault(int(idx), {})[name] = v
    return dict(
        config=config,
        actor={k[6:]: v for k, v in tensors.items() if k.startswith("actor.")},
        critic={k[7:]: v for k, v in tensors.items() if k.startswith("critic.")},
        optim=dict(state=state, param_groups=opt_meta["param_groups"]),
        update=int(meta["update"]), frames=int(meta["frames"]), wall_s=float(meta["wall_s"]),
    )
