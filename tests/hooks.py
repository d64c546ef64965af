"""In-memory TrainingHooks for driving agents without a database."""

from __future__ import annotations


class RecordingHooks:
    def __init__(self, stop_after_timesteps: int | None = None):
        self.metrics: list[tuple[str, int, int, dict]] = []
        self.checkpoints: list[dict] = []
        self.stop_after_timesteps = stop_after_timesteps
        self.timesteps = 0

    def metric(self, kind, timestep, episode, values):
        self.metrics.append((kind, timestep, episode, dict(values)))

    def checkpoint(self, kind, timestep, episode, eval_return, tensors, metadata):
        self.checkpoints.append({"kind": kind, "timestep": timestep, "eval_return": eval_return,
                                 "tensors": tensors, "metadata": metadata})

    def progress(self, timestep, episode):
        self.timesteps = timestep

    def should_stop(self):
        return self.stop_after_timesteps is not None and self.timesteps >= self.stop_after_timesteps

    def checkpoint_before_stop(self):
        return self.stop_after_timesteps is not None

    def of_kind(self, kind):
        return [m for m in self.metrics if m[0] == kind]
