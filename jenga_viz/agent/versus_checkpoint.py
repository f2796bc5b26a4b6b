"""Versus checkpoints: one safetensors file, tensors plus JSON metadata, written atomically.

The file is written to a temporary file beside the target, fsynced and renamed over
it, so a reader never sees half a checkpoint. Loading uses ``safetensors`` only:
nothing in the file is executed. Anything wrong (missing, truncated, tampered,
another kind of checkpoint) raises :class:`VersusCheckpointError`, a ``ValueError``
whose message says what is wrong.

The atomic write and the guarded read are the single-player checkpoint module's
(``write_atomically``, ``read_file_bytes``); this module adds the versus format.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load_bytes
from safetensors.torch import save as st_save_bytes

from jenga_viz.agent.checkpoint import read_file_bytes, write_atomically

#: Bumped whenever the tensors or metadata change meaning.
FORMAT_VERSION = 1
KIND = "versus"


class VersusCheckpointError(ValueError):
    """A versus checkpoint cannot be used; the message says why."""


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over the tensors' names, shapes, dtypes and bytes: catches tampering and bit rot."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}|{tuple(t.shape)}|{t.dtype}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata: dict) -> Path:
    """Write ``tensors`` and ``metadata`` (JSON-able) to ``path`` atomically."""
    path = Path(path)
    meta = dict(metadata)
    meta.setdefault("format_version", FORMAT_VERSION)
    meta.setdefault("kind", KIND)
    meta["digest"] = _digest(tensors)
    blob = st_save_bytes({k: v.detach().contiguous().cpu() for k, v in tensors.items()},
                         metadata={"jenga_viz": json.dumps(meta, sort_keys=True)})
    return write_atomically(path, blob)


def _read_header_metadata(data: bytes, path: Path) -> dict:
    if len(data) < 8:
        raise VersusCheckpointError(f"checkpoint {path} is truncated ({len(data)} bytes): retrain or copy it again")
    n = int.from_bytes(data[:8], "little")
    if n <= 0 or 8 + n > len(data):
        raise VersusCheckpointError(f"checkpoint {path} is truncated or not a safetensors file: retrain or copy it again")
    try:
        header = json.loads(data[8:8 + n])
        meta = json.loads(header.get("__metadata__", {}).get("jenga_viz", "null"))
    except (ValueError, AttributeError, TypeError):
        raise VersusCheckpointError(f"checkpoint {path} has a damaged header: retrain or copy it again") from None
    if not isinstance(meta, dict):
        raise VersusCheckpointError(f"{path} is not a jenga-viz checkpoint (no metadata)")
    return meta


def load_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict]:
    """``(tensors, metadata)`` of a versus checkpoint; :class:`VersusCheckpointError` if unusable."""
    path = Path(path)
    data = read_file_bytes(path, VersusCheckpointError)
    meta = _read_header_metadata(data, path)
    if meta.get("kind") != KIND:
        raise VersusCheckpointError(f"{path} is a {meta.get('kind', 'single-player')!s} checkpoint, "
                                    f"not a versus one: pass a versus checkpoint (checkpoints/versus*.safetensors)")
    if meta.get("format_version") != FORMAT_VERSION:
        raise VersusCheckpointError(f"{path} has format version {meta.get('format_version')!r}; "
                                    f"this code reads version {FORMAT_VERSION}: retrain it")
    try:
        tensors = st_load_bytes(data)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise VersusCheckpointError(f"checkpoint {path} is damaged ({exc}): retrain or copy it again") from None
    if meta.get("digest") != _digest(tensors):
        raise VersusCheckpointError(f"checkpoint {path} does not match its recorded digest (damaged or edited): "
                                    f"retrain or copy it again")
    return tensors, meta
