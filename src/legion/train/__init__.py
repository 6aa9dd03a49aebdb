"""Training: configuration and presets, the lifelong loop, run folders, checkpoints."""
