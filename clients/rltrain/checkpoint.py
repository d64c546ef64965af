"""rltrain's checkpoint file format (public): a safetensors file whose header metadata holds one JSON
document.

Data only: tensors are raw arrays, the metadata is JSON under the ``rltrain`` key. Nothing is pickled,
so reading a checkpoint from anywhere cannot run code. See docs/checkpoints.md for the fields.

    from rltrain.checkpoint import read_checkpoint, read_metadata, write_checkpoint

``read_metadata`` needs nothing beyond the standard library; reading or writing tensors needs the
``policy`` extra (numpy and safetensors): ``pip install 'rltrain[policy]'``.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

from rltrain._errors import MissingExtra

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
    save = _safetensors_numpy("writing a checkpoint").save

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
    load = _safetensors_numpy("reading a checkpoint's tensors").load
    from safetensors import SafetensorError

    metadata = read_metadata(payload)
    try:
        tensors = load(payload)
    except SafetensorError as exc:
        raise CheckpointFormatError(f"corrupt checkpoint: {exc}") from None
    return CheckpointFile(tensors=tensors, metadata=metadata)


def _safetensors_numpy(feature: str) -> Any:
    """``safetensors.numpy``, or a ``MissingExtra`` that names the extra to install."""
    for module in ("numpy", "safetensors"):
        try:
            __import__(module)
        except ModuleNotFoundError:
            raise MissingExtra(feature, "policy", module) from None
    import safetensors.numpy

    return safetensors.numpy
