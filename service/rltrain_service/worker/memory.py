"""Jobs run under a memory limit in worker processes: the job's estimate plus a headroom.

The limit is the process's address-space limit (``RLIMIT_AS``), set to what the process has mapped when
the job starts plus the job's estimate (less the baseline already mapped) and ``job_memory_headroom_bytes``,
and put back when the job ends. An allocation past it fails in the job's own thread (``MemoryError``
from numpy or Python, a ``RuntimeError`` from torch's allocator): the job fails with ``memory_limit``
and the worker process, which never needed that memory, carries on. Where ``resource`` does not exist
(Windows), jobs run without a limit.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger("rltrain.worker")

try:
    import resource
except ImportError:  # pragma: no cover - not POSIX
    resource = None  # type: ignore[assignment]

_TORCH_OUT_OF_MEMORY = ("can't allocate memory", "not enough memory", "out of memory", "bad_alloc")


def mapped_bytes() -> int:
    """The process's mapped address space now (VmSize)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")


@contextmanager
def memory_limit(extra_bytes: int | None) -> Iterator[int | None]:
    """Within the block, the process may map at most ``extra_bytes`` more than it has now; yields the
    limit set (None: no limit here)."""
    if extra_bytes is None or resource is None or not os.path.exists("/proc/self/statm"):
        yield None
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = mapped_bytes() + extra_bytes
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    try:
        yield limit
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def is_out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is an allocation that failed (the limit above, or the machine)."""
    if isinstance(exc, MemoryError):
        return True
    return isinstance(exc, RuntimeError) and any(s in str(exc).lower() for s in _TORCH_OUT_OF_MEMORY)
