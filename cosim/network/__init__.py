"""Network side of the co-simulator: frame service draws and SimPy links."""
