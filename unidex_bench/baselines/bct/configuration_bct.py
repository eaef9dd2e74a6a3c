"""Configuration of the BC-Transformer baseline (robomimic's BC_Transformer_GMM design, Mandlekar et al.
2021; paper Sec. "Compared configurations": state inputs)."""

from __future__ import annotations

from dataclasses import dataclass

from unidex_bench.baselines.common import StateInputs


@dataclass
class BCTConfig(StateInputs):
    context: int = 10  # observation frames in the causal context (robomimic: frame_stack 10)
    action_dim: int = 21
    contact: bool = False
    embed_dim: int = 256  # robomimic / paper scale: 512
    num_layers: int = 4  # paper scale: 6
    num_heads: int = 8
    dropout: float = 0.1
    gmm_modes: int = 5
    min_std: float = 1e-4
    low_noise_eval: bool = True  # robomimic: component stds set to min_std at evaluation
    supervise_all_steps: bool = False  # robomimic's default: only the last step's action is supervised
