"""Training: configuration, the trainer loop, checkpoints and distributed helpers."""
