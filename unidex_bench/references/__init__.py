"""Human-object interaction references (paper Sec. "Human-Object Interaction References")."""
