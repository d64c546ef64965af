"""rltrain's training service: API, job queue, workers and agents."""

__version__ = "0.1.0"
