"""Hyperparameter sweeps: a search space, a sampler (grid, random, TPE), trials that are groups of seeds."""
