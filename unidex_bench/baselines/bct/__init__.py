"""bct baseline family: configuration and modeling modules."""
