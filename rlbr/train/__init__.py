"""The training loop (Algorithm 1), its configuration, run directories and checkpoints."""
