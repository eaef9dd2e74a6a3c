"""Specialist checkpoints without pickle.

``config.json`` + ``model.safetensors`` (the actor) form a submission directory the evaluator loads.
``trainer_state.safetensors`` holds everything a resumed run needs (actor, critic, Adam moments,
counters) in one file, replaced atomically, so a run killed mid-save resumes from the previous one.
"""

from __future__ import annotations

import json
from pathlib import Path

from safetensors.torch import load_file

from unidex_bench.utils.torch_state import flatten_optimizer, save_checkpoint_pair, save_tensors, unflatten_optimizer


def save_policy(folder: Path, actor_net, meta: dict) -> None:
    """The evaluator's view of a specialist: architecture 'specialist', flat ``state`` observation."""
    save_checkpoint_pair(folder, actor_net.state_dict(), dict(
        architecture="specialist", obs_mode="state", control_mode="pd_wrist_fingertip_residual", **meta))


def save_trainer_state(folder: Path, config: dict, actor_net, critic_net, optim, update: int, frames: int,
                       wall_s: float, env_rng_states: list | None = None, segments: list | None = None,
                       curriculum: dict | None = None) -> None:
    """``env_rng_states``: the rollout workers' generator states; with torch's RNG state (saved here too)
    a resumed run continues the random streams instead of reseeding. ``segments``: which code trained
    which updates (``runs.run_dir.training_segments``). ``curriculum``: the reference curriculum's state
    (``curriculum.ReferenceCurriculum.state``), None without one."""
    import torch

    tensors = {f"actor.{k}": v for k, v in actor_net.state_dict().items()}
    tensors.update({f"critic.{k}": v for k, v in critic_net.state_dict().items()})
    opt_tensors, opt_meta = flatten_optimizer(optim)
    tensors.update(opt_tensors)
    tensors["rng.torch"] = torch.get_rng_state()
    meta = dict(config=json.dumps(config), optim=json.dumps(opt_meta), update=str(update), frames=str(frames),
                wall_s=str(wall_s), env_rng=json.dumps(env_rng_states), segments=json.dumps(segments),
                curriculum=json.dumps(curriculum))
    save_tensors(tensors, Path(folder) / "trainer_state.safetensors", meta)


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
    return dict(
        config=config,
        actor={k[6:]: v for k, v in tensors.items() if k.startswith("actor.")},
        critic={k[7:]: v for k, v in tensors.items() if k.startswith("critic.")},
        optim=unflatten_optimizer(tensors, opt_meta),
        update=int(meta["update"]), frames=int(meta["frames"]), wall_s=float(meta["wall_s"]),
        torch_rng=tensors.get("rng.torch"), env_rng=json.loads(meta.get("env_rng", "null")),
        segments=json.loads(meta.get("segments", "null")),  # None: a state written before they were kept
        curriculum=json.loads(meta.get("curriculum", "null")),
    )
