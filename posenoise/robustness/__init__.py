"""Robustness experiments: scene memory, semantic maps, question answering, pose smoothing, plots."""
