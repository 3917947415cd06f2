"""Training: LazyTriplet / LazyQuadruplet losses, negative mining, cached inputs, the training loop, checkpoints."""
