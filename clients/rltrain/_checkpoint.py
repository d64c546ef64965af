"""rltrain's checkpoint file: a safetensors file whose header metadata holds one JSON document.

Data only: tensors are raw arrays, the metadata is JSON under the ``rltrain`` key. Nothing is pickled,
so reading a checkpoint from anywhere cannot run code. See docs/checkpoints.md for the fields.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

FORMAT = "rltrain.checkpoint"
FORMAT_VERSION = 1
_MAX_HEADER = 100 * 1024 * 1024


class CheckpointFormatError(ValueError):
    """The bytes are not an rltrain checkpoint this version can read."""


@dataclass(frozen=True)
class CheckpointFile:
    """A decoded checkpoint: named numpy arrays and the JSON metadata."""

    tensors: dict[str, Any]
    metadata: dict[str, Any]


def write_checkpoint(tensors: dict[str, Any], metadata: dict[str, Any]) -> bytes:
    """Serialise numpy arrays and JSON metadata into checkpoint bytes."""
    from safetensors.numpy import save

    document = {"format": FORMAT, "format_version": FORMAT_VERSION, **metadata}
    return save(tensors, metadata={"rltrain": json.dumps(document, allow_nan=False)})


def read_metadata(payload: bytes) -> dict[str, Any]:
    """The JSON metadata of checkpoint bytes, without reading the tensors."""
    if len(payload) < 8:
        raise CheckpointFormatError("not a checkpoint: too short")
    (header_len,) = struct.unpack("<Q", payload[:8])
    if header_len > min(_MAX_HEADER, len(payload) - 8):
        raise CheckpointFormatError("not a checkpoint: bad header length")
    try:
        header = json.loads(payload[8 : 8 + header_len])
        document = json.loads(header["__metadata__"]["rltrain"])
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointFormatError(f"not an rltrain checkpoint: {exc}") from None
    if document.get("format") != FORMAT:
        raise CheckpointFormatError("not an rltrain checkpoint: wrong format tag")
    if document.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointFormatError(
            f"checkpoint format {document.get('format_version')} is newer than this SDK reads ({FORMAT_VERSION})"
        )
    return document


def read_checkpoint(payload: bytes) -> CheckpointFile:
    """Decode checkpoint bytes into tensors and metadata."""
    from safetensors import SafetensorError
    from safetensors.numpy import load

    metadata = read_metadata(payload)
    try:
        tensors = load(payload)
    except SafetensorError as exc:
        raise CheckpointFormatError(f"corrupt checkpoint: {exc}") from None
    return CheckpointFile(tensors=tensors, metadata=metadata)
