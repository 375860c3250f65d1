"""Training: the jitted, data-parallel train step, the loop around it, checkpoints and sweeps."""
