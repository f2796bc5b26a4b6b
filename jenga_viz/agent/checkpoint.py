"""Checkpoints: one safetensors file holding the weights and a JSON metadata record.

* Written atomically: the bytes go to a temporary file in the same folder, are fsynced,
  then ``os.replace`` puts the file in place (and the folder is fsynced), so a reader sees
  either the old checkpoint or the new one, never half of one.
* Loaded without executing code: safetensors is a JSON header plus raw tensor bytes; no
  pickle is ever involved.
* Checked on load: the format version, the metadata fields, a SHA-256 of the tensor bytes
  (a flipped byte is caught), and every tensor's name and shape against the architecture
  the metadata describes (a checkpoint for another height or architecture is refused).
  Every refusal is a :class:`CheckpointError` (a ``ValueError``) saying what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import stat
import struct
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from jenga_viz.agent.network import NetConfig, QNetwork

__all__ = ["CheckpointError", "FORMAT_VERSION", "save_checkpoint", "load_checkpoint", "read_metadata",
           "write_atomically", "read_file_bytes"]

FORMAT_VERSION = 1
_META_KEY = "jenga_viz"
#: Refuse headers larger than this (a safetensors header of a few tensors is a few KB).
_MAX_HEADER = 1 << 20
#: Refuse files larger than this before reading them (shipped checkpoints are under 5 MB).
MAX_CHECKPOINT_BYTES = 64 << 20
_REQUIRED = ("format_version", "levels", "h_max", "encodings", "options", "network", "step", "episode",
             "epsilon", "validation_score", "sha256")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message says why."""


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(path: str | os.PathLike, net: QNetwork, metadata: dict[str, Any]) -> Path:
    """Write ``net``'s weights and ``metadata`` (plus format version, network config, digest) atomically."""
    path = Path(path)
    tensors = {k: v.detach().contiguous().cpu().clone() for k, v in net.state_dict().items()}
    meta = dict(metadata)
    meta["format_version"] = FORMAT_VERSION
    meta["network"] = net.cfg.to_json()
    meta["levels"] = net.cfg.levels
    meta["h_max"] = net.cfg.h_max
    meta["encodings"] = {"dir": net.cfg.dir, "heu": net.cfg.heu}
    meta["sha256"] = _digest(tensors)
    for key in _REQUIRED:
        meta.setdefault(key, None)
    data = st_save(tensors, metadata={_META_KEY: json.dumps(meta, sort_keys=True)})
    return write_atomically(path, data)


def _temp_prefix(path: Path) -> str:
    return f".{path.name}."


#: Test-only fault injection (tests/test_hardening_faults.py): the stage of a write at which
#: :func:`write_atomically` SIGKILLs its own process, ``STAGE[@K]`` for the K-th write of the
#: process (default the first): ``bytes:N`` (N bytes of the temporary file written),
#: ``fsync`` (the temporary file whole and fsynced, not yet renamed), ``rename`` (renamed
#: into place, the folder not yet fsynced). Read once, at the first write.
KILL_ENV = "JENGA_VIZ_KILL_IN_WRITE"
_KILL_SPEC = re.compile(r"(?:(bytes):(\d+)|(fsync|rename))(?:@([1-9]\d*))?")
_kill: dict[str, Any] = {}  # "at": (stage, n_bytes, k) or None, "writes": writes so far


def write_atomically(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` so a reader sees the old file or the new one, never half.

    The bytes go to a temporary file beside ``path``, are fsynced, and ``os.replace``
    puts them in place (the folder is fsynced too). Temporary files that an earlier
    writer left when it was killed mid-write are removed first. On any error the
    temporary file is removed, the old file is untouched and the ``OSError`` is raised.
    """
    if not _kill:  # the fault-injection hook, parsed at the first write
        spec = os.environ.get(KILL_ENV, "")
        m = _KILL_SPEC.fullmatch(spec)
        if spec and m is None:
            raise ValueError(f"{KILL_ENV}={spec!r}: give bytes:N, fsync or rename, optionally @K")
        _kill.update(at=(m[1] or m[3], int(m[2] or 0), int(m[4] or 1)) if m else None, writes=0)
    _kill["writes"] += 1
    at = _kill["at"]
    kill_at = at[0] if at is not None and at[2] == _kill["writes"] else None

    def die() -> None:
        os.kill(os.getpid(), signal.SIGKILL)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            if kill_at == "bytes":
                f.write(data[:at[1]])
                f.flush()
                die()
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if kill_at == "fsync":
            die()
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a checkpoint is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    if kill_at == "rename":
        die()
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return path


def _remove_stale_temporaries(path: Path) -> None:
    """Delete ``.NAME.*.tmp`` files beside ``path``: what a writer killed mid-write left."""
    prefix = _temp_prefix(path)
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return
    for entry in entries:
        if entry.name.startswith(prefix) and entry.name.endswith(".tmp"):
            try:
                os.unlink(entry.path)
            except OSError:
                pass  # read-only folder or gone already: the write below will say so


def read_file_bytes(path: str | os.PathLike, error: type[ValueError] = ValueError) -> bytes:
    """The bytes of a checkpoint file; ``error`` (a ``ValueError``) for anything but a regular
    file of at most :data:`MAX_CHECKPOINT_BYTES` (so ``/dev/zero`` or a FIFO is refused, not read)."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"checkpoint {path} does not exist") from None
    except OSError as exc:
        raise error(f"checkpoint {path} cannot be read ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"checkpoint {path} is a folder, not a file") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"checkpoint {path} is not a regular file (a device or pipe): give a checkpoint file")
    if st.st_size > MAX_CHECKPOINT_BYTES:
        raise error(f"checkpoint {path} is {st.st_size / 1e6:.0f} MB, over the {MAX_CHECKPOINT_BYTES >> 20} MB "
                    f"a jenga-viz checkpoint can be: not a jenga-viz checkpoint")
    try:
        with open(path, "rb") as f:
            return f.read(MAX_CHECKPOINT_BYTES + 1)
    except OSError as exc:
        raise error(f"checkpoint {path} cannot be read ({exc.strerror})") from None


def _read(path: Path) -> bytes:
    return read_file_bytes(path, CheckpointError)


def _header(path: Path, data: bytes) -> dict[str, Any]:
    """Parse and sanity-check the safetensors header by hand before safetensors touches it."""
    if len(data) < 8:
        raise CheckpointError(f"checkpoint {path} is truncated ({len(data)} bytes): not a safetensors file")
    (n,) = struct.unpack("<Q", data[:8])
    if n > _MAX_HEADER or 8 + n > len(data):
        raise CheckpointError(f"checkpoint {path} is not a safetensors file or is truncated "
                              f"(header says {n} bytes, file has {len(data)})")
    try:
        header = json.loads(data[8:8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise CheckpointError(f"checkpoint {path} has a damaged header (not JSON): not a jenga-viz checkpoint") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"checkpoint {path} has a damaged header")
    end = 0
    for name, info in header.items():
        if name == "__metadata__":
            continue
        try:
            end = max(end, int(info["data_offsets"][1]))
        except (TypeError, KeyError, IndexError, ValueError):
            raise CheckpointError(f"checkpoint {path}: tensor {name!r} has a damaged header entry") from None
    if 8 + n + end != len(data):
        raise CheckpointError(f"checkpoint {path} is truncated or has trailing bytes "
                              f"(expected {8 + n + end} bytes, found {len(data)})")
    return header


def _metadata(path: Path, header: dict[str, Any]) -> dict[str, Any]:
    raw = (header.get("__metadata__") or {}).get(_META_KEY)
    if raw is None:
        raise CheckpointError(f"checkpoint {path} has no jenga-viz metadata: it was not written by jenga-viz train")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError:
        raise CheckpointError(f"checkpoint {path} has damaged metadata (not JSON)") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint {path} has damaged metadata")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {version!r}; this jenga-viz reads version "
                              f"{FORMAT_VERSION}: retrain it with jenga-viz train")
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise CheckpointError(f"checkpoint {path} metadata lacks {', '.join(missing)}")
    return meta


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata of a checkpoint, checked as far as the header allows (weights not loaded)."""
    path = Path(path)
    data = _read(path)
    return _metadata(path, _header(path, data))


def load_checkpoint(path: str | os.PathLike, *, levels: int | None = None) -> tuple[QNetwork, dict[str, Any]]:
    """Load a checkpoint as ``(network in eval mode, metadata)``.

    ``levels``: refuse a checkpoint trained for another height. Raises
    :class:`CheckpointError` for anything wrong.
    """
    path = Path(path)
    data = _read(path)
    header = _header(path, data)
    meta = _metadata(path, header)
    try:
        cfg = NetConfig(**meta["network"])
    except TypeError as exc:
        raise CheckpointError(f"checkpoint {path} describes an unknown network ({exc})") from None
    if cfg.levels != meta["levels"] or cfg.h_max != meta["h_max"]:
        raise CheckpointError(f"checkpoint {path} metadata disagrees with itself about the height "
                              f"(levels {meta['levels']}, network for {cfg.levels})")
    if levels is not None and cfg.levels != levels:
        raise CheckpointError(f"checkpoint {path} was trained for {cfg.levels} levels, not {levels}: "
                              f"use a checkpoint for {levels} levels")
    # The shapes the metadata's network needs, from a network on the "meta" device (no memory
    # allocated), checked against the header before anything is built: a tiny file describing
    # a huge network is refused without allocating it.
    try:
        with torch.device("meta"):
            expected = {k: tuple(v.shape) for k, v in QNetwork(cfg).state_dict().items()}
    except (ValueError, RuntimeError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path} describes an impossible network: {exc}") from None
    try:
        found = {k: tuple(int(d) for d in v["shape"]) for k, v in header.items() if k != "__metadata__"}
    except (TypeError, KeyError, ValueError):
        raise CheckpointError(f"checkpoint {path} has a damaged header (tensor shapes)") from None
    if expected != found:
        extra = sorted(set(found) - set(expected))
        lacking = sorted(set(expected) - set(found))
        wrong = sorted(k for k in set(found) & set(expected) if found[k] != expected[k])
        parts = []
        if lacking:
            parts.append(f"missing {', '.join(lacking[:3])}")
        if extra:
            parts.append(f"unexpected {', '.join(extra[:3])}")
        if wrong:
            parts.append(", ".join(f"{k} is {found[k]} not {expected[k]}" for k in wrong[:3]))
        raise CheckpointError(f"checkpoint {path} does not fit the network its metadata describes: {'; '.join(parts)}")
    try:
        tensors = st_load(data)
    except (SafetensorError, Exception) as exc:  # safetensors raises several types on damage
        raise CheckpointError(f"checkpoint {path} is damaged: {exc}") from None
    if _digest(tensors) != meta["sha256"]:
        raise CheckpointError(f"checkpoint {path} has been altered: its weights do not match the recorded checksum")
    net = QNetwork(cfg)
    if any(not torch.isfinite(t).all() for t in tensors.values() if t.is_floating_point()):
        raise CheckpointError(f"checkpoint {path} holds non-finite weights")
    net.load_state_dict(tensors)
    net.eval()
    return net, meta
