"""Training: optimiser, sharding, train state and step, checkpoints, the loop."""
