"""Neural Radiance Field Codebooks: the model, its training loop and its evaluation."""
