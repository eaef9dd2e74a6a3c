"""act baseline family: configuration and modeling modules."""
