"""What runs the RL core and keeps what it did: the run folder, the training loop, sweeps,
reports, recordings, frame sets and pre-training (docs/architecture.md)."""
