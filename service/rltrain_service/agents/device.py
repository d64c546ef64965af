"""Which torch device a job trains on: its ``device`` field, resolved on the worker that runs it.

``auto`` takes the GPU when the job's resources ask for one (``resources.num_gpus`` > 0, so the
executor placed it where there is one) and this worker has CUDA; else the CPU. ``cuda`` and ``cuda:N``
are what they say, and an attempt on a worker without that device fails at once with the reason rather
than training on the CPU unasked.

``auto`` and ``cuda`` (no index) name this worker's home GPU: a pool of local workers on a machine with
several GPUs spreads over them, worker slot ``i`` on ``cuda:(i mod the GPUs it sees)`` (``use_gpu_slot``,
set once when the worker process starts); under Ray each actor sees only the GPU Ray gave it, its
``cuda:0``. The resolved device is always explicit (``cuda:1``, not ``cuda``), as the job's manifest
records it. On the CPU, agents with a hand-written backward pass (PPO) use it; on
any other device every agent runs its autograd path (``Agent.autograd``).
"""

from __future__ import annotations

import torch


class DeviceUnavailable(ValueError):
    """The job asks for a device this worker does not have."""


_gpu_slot = 0  # this process's place among the local workers: which GPU ``auto`` and ``cuda`` mean


def use_gpu_slot(slot: int) -> None:
    """Make ``auto`` and ``cuda`` mean GPU ``slot`` mod the GPUs this process sees (a worker process
    calls it once, with its place in its pool)."""
    global _gpu_slot
    if slot < 0:
        raise ValueError(f"a GPU slot is a place in the worker pool, from 0; not {slot}")
    _gpu_slot = slot


def home_gpu() -> torch.device:
    """The GPU ``auto`` and ``cuda`` mean on this worker (torch must see at least one)."""
    # device_count() asks the driver without creating a CUDA context: a worker that never trains on the
    # GPU takes none of its memory.
    return torch.device("cuda", _gpu_slot % torch.cuda.device_count())


def resolve_device(requested: str, num_gpus: float) -> torch.device:
    """The device ``requested`` (``auto | cpu | cuda | cuda:N``) means on this worker."""
    if requested == "cpu":
        return torch.device("cpu")
    has_cuda = torch.cuda.is_available()
    if requested == "auto":
        return home_gpu() if num_gpus > 0 and has_cuda else torch.device("cpu")
    device = torch.device(requested)
    if device.type != "cuda":
        raise DeviceUnavailable(f"device '{requested}': not a device rltrain trains on (auto, cpu, cuda, cuda:N)")
    if not has_cuda:
        raise DeviceUnavailable(f"device '{requested}': this worker has no CUDA device "
                                f"(torch {torch.__version__}, torch.cuda.is_available() is False)")
    if device.index is None:
        return home_gpu()
    count = torch.cuda.device_count()
    if device.index >= count:
        raise DeviceUnavailable(f"device '{requested}': this worker has {count} CUDA device(s)")
    return device
