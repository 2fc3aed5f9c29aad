"""Task-based structure optimisation of DH robots (the source's P-I/P-II)."""
