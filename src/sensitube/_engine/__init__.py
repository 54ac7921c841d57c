"""Engine layer: generated C kernels for propagate and simulate (below the core; knows nothing of robots)."""
