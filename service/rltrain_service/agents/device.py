"""Which torch device a job trains on: its ``device`` field, resolved on the worker that runs it.

``auto`` takes the GPU when the job's resources ask for one (``resources.num_gpus`` > 0, so the
executor placed it where there is one) and this worker has CUDA; else the CPU. ``cuda`` and ``cuda:N``
are what they say, and an attempt on a worker without that device fails at once with the reason rather
than training on the CPU unasked. On the CPU, agents with a hand-written backward pass (PPO) use it; on
any other device every agent runs its autograd path (``Agent.autograd``).
"""

from __future__ import annotations

import torch


class DeviceUnavailable(ValueError):
    """The job asks for a device this worker does not have."""


def resolve_device(requested: str, num_gpus: float) -> torch.device:
    """The device ``requested`` (``auto | cpu | cuda | cuda:N``) means on this worker."""
    if requested == "cpu":
        return torch.device("cpu")
    has_cuda = torch.cuda.is_available()
    if requested == "auto":
        return torch.device("cuda") if num_gpus > 0 and has_cuda else torch.device("cpu")
    device = torch.device(requested)
    if device.type != "cuda":
        raise DeviceUnavailable(f"device '{requested}': not a device rltrain trains on (auto, cpu, cuda, cuda:N)")
    if not has_cuda:
        raise DeviceUnavailable(f"device '{requested}': this worker has no CUDA device "
                                f"(torch {torch.__version__}, torch.cuda.is_available() is False)")
    count = torch.cuda.device_count()
    if device.index is not None and device.index >= count:
        raise DeviceUnavailable(f"device '{requested}': this worker has {count} CUDA device(s)")
    return device
