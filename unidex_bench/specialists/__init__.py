"""Residual RL specialists (TorchRL PPO), the multi-task RL baseline, and demonstration collection."""
