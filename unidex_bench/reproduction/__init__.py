"""The reproduction of the paper's Table 4.1: ordered, resumable stages at a named scale (`cpu`, `paper`)."""
