"""The generalist baseline zoo (ACT variants, state ACT, Diffusion Policy, BC-Transformer) and their data."""
