"""SurfR training: the PyTorch network, training-data synthesis and the training loop."""
