"""What an API process loads at start: not the libraries only a rare request needs.

Every ``rltrain serve`` and every extra API process (``--api-processes``) imports the app; onnx (with
ml_dtypes) and scipy.stats took 1.7 of its 4.8 s of imports on a 2-core VM and their memory, for the
ONNX export and the group views alone, which import them when first asked (docs/benchmarks.md,
nineteenth session)."""

from __future__ import annotations

import subprocess
import sys

LAZY = ("onnx", "ml_dtypes", "scipy.stats", "onnxruntime")


def test_the_api_app_and_the_cli_load_without_the_libraries_of_rare_requests():
    code = ("import sys\n"
            "import rltrain_service.cli, rltrain_service.api.app, rltrain_service.sweeps.scheduler\n"
            f"print(','.join(m for m in {LAZY!r} if m in sys.modules))\n")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert loaded.stdout.strip() == "", f"imported at start: {loaded.stdout.strip()}"
