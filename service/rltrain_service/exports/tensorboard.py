"""TensorBoard event files of jobs, written by tensorboardX, packed as one ``.tar.gz``.

Each job is a run (a directory): a job export has one, a group export one per seed (``seed_<n>``).
Each metric value is a scalar tagged ``<kind>/<name>`` (``eval/eval_return_mean``, ``episode/return``,
``train/loss``) at its timestep, with the metric's own wall time. ``tar -xzf`` the file and point
``tensorboard --logdir`` at the directory.
"""

from __future__ import annotations

import tarfile
import tempfile
from pathlib import Path

from tensorboardX import SummaryWriter

from rltrain_service.db.engine import Database
from rltrain_service.exports.tables import metric_pages


def write_run(db: Database, job_id: str, logdir: Path) -> int:
    """Write the job's metrics (superseded ones left out) as one run in ``logdir``; returns the scalars written."""
    written = 0
    writer = SummaryWriter(logdir=str(logdir), max_queue=1000, flush_secs=3600)
    try:
        for page in metric_pages(db, job_id, None, include_superseded=False):
            for event in page:
                walltime = event.time.timestamp()
                for name, value in event.data.get("values", {}).items():
                    if isinstance(value, int | float):
                        writer.add_scalar(f"{event.kind}/{name}", float(value), event.timestep, walltime=walltime)
                        written += 1
    finally:
        writer.close()
    return written


def tensorboard_archive(db: Database, runs: dict[str, str], top: str) -> Path:
    """A ``.tar.gz`` (in a temporary file the caller deletes) holding ``top/<run>/events...`` for each
    ``run name -> job id`` (a run named "" is ``top`` itself)."""
    with tempfile.TemporaryDirectory(prefix="rltrain-tb-") as work:
        root = Path(work) / top
        for run, job_id in runs.items():
            write_run(db, job_id, root / run)
        handle, name = tempfile.mkstemp(prefix="rltrain-tb-", suffix=".tar.gz")
        with open(handle, "wb") as raw, tarfile.open(fileobj=raw, mode="w:gz") as archive:
            archive.add(root, arcname=top)
    return Path(name)
