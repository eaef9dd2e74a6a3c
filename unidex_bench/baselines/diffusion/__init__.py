"""diffusion baseline family: configuration and modeling modules."""
