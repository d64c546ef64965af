"""Where rltrain keeps its files on this machine, the same for the server, the CLI and the SDK.

The data dir is ``RLTRAIN_DATA_DIR`` when set, else the per-user data directory that platformdirs
gives for ``rltrain`` (``~/.local/share/rltrain`` on Linux, ``~/Library/Application Support/rltrain``
on macOS, ``%LOCALAPPDATA%\\rltrain`` on Windows), whatever the current directory. ``rltrain serve``
keeps its SQLite database and the API key it creates on first start there, so the CLI and SDK on the
same machine find that key from any directory.
"""

from __future__ import annotations

import os
from pathlib import Path

import platformdirs

KEY_FILE_NAME = "api_key"


def default_data_dir() -> Path:
    """The per-user data dir (``RLTRAIN_DATA_DIR`` aside)."""
    return platformdirs.user_data_path("rltrain", appauthor=False)


def data_dir() -> Path:
    """``RLTRAIN_DATA_DIR``, else the per-user data dir."""
    configured = os.environ.get("RLTRAIN_DATA_DIR")
    return Path(configured).expanduser() if configured else default_data_dir()


def key_file() -> Path:
    """The file ``rltrain serve`` saves its first key to, and the CLI and SDK read it from."""
    return data_dir() / KEY_FILE_NAME


def key_sources() -> list[str]:
    """Where a key is looked for, in order: what a 401 tells the user."""
    return ["the --api-key option or api_key argument", "RLTRAIN_API_KEY", str(key_file())]


def read_local_key() -> tuple[str | None, Path]:
    """The key saved by the local server, if there is one, and the file it was looked for in."""
    path = key_file()
    try:
        return path.read_text().strip() or None, path
    except OSError:
        return None, path
