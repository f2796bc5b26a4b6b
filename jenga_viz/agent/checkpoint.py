"""Checkpoints: one safetensors file, one format for both kinds of agent (``solo``, ``versus``).

The file holds the tensors and a JSON metadata record (under the header's ``jenga_viz``
key):

* tensors ``net.*`` (the Q-network's weights), and for resuming ``target.*`` (the target
  network) and ``opt.<i>.<name>`` (the optimizer's state of parameter ``i``);
* metadata: ``format_version``, ``kind``, ``levels`` (the tallest starting height the
  network plays), ``heights`` (the starting heights it was trained on), ``h_max``,
  ``network`` (every :class:`~jenga_viz.agent.network.NetConfig` field), ``encodings``,
  ``options`` (the training options), ``optimizer`` (its JSON part), ``step``
  (environment moves), ``games``, ``updates``, ``epsilon``, ``validation_score``,
  ``validation`` (what the score measures), ``sha256`` (of the tensors) and the rest the
  trainer records (``optimum``, ``stability``, ``trained_on``, ``created``).

Written atomically by :func:`write_atomically`: a temporary file beside the target,
fsynced, ``os.replace``\\ d, the folder fsynced; a reader sees the old file or the new
one, never half of one.

Loaded by :func:`read_checkpoint` without executing anything (safetensors is a JSON
header plus raw bytes; nothing is unpickled), and refused -- one :class:`CheckpointError`
(a ``ValueError``) saying what is wrong -- unless every guard passes, for both kinds:

* a regular file of at most :data:`MAX_CHECKPOINT_BYTES` (no device, FIFO or folder);
* a header that parses by hand, with offsets that cover the file exactly;
* jenga-viz metadata of this format version, with every field, of the expected kind;
* tensors of exactly the names, shapes and dtype the metadata's network needs (checked
  against a network built on the ``meta`` device, so a small file describing a huge
  network is refused without allocating it);
* a SHA-256 that matches the tensors (a flipped byte is caught);
* finite weights (a checksum is no signature: anyone can recompute it, so a NaN weight
  with its digest recomputed must still be refused).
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
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from jenga_viz.agent.network import NetConfig, QNetwork

__all__ = ["CheckpointError", "Checkpoint", "FORMAT_VERSION", "KINDS", "MAX_CHECKPOINT_BYTES", "save_checkpoint",
           "read_checkpoint", "load_checkpoint", "read_metadata", "write_atomically", "read_file_bytes", "digest"]

FORMAT_VERSION = 2
KINDS: tuple[str, ...] = ("solo", "versus")
_META_KEY = "jenga_viz"
#: Refuse headers larger than this (a safetensors header of a few hundred tensors is a few tens of KB).
_MAX_HEADER = 1 << 20
#: Refuse files larger than this before reading them (the shipped checkpoints are under 5 MB).
MAX_CHECKPOINT_BYTES = 64 << 20
_REQUIRED = ("format_version", "kind", "levels", "heights", "h_max", "encodings", "options", "network", "step",
             "games", "updates", "epsilon", "validation_score", "sha256")
_OPT_NAME = re.compile(r"^opt\.(\d+)\.([A-Za-z_]+)$")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message says why (one line)."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: the network (eval mode), its metadata, and what resuming needs."""

    net: QNetwork
    metadata: dict[str, Any]
    #: The target network's weights (None when the file has none).
    target: dict[str, torch.Tensor] | None = None
    #: The optimizer's ``state_dict`` (None when the file has none).
    optimizer: dict[str, Any] | None = None


def digest(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 over the tensors' names, shapes, dtypes and bytes."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}|{tuple(t.shape)}|{t.dtype}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """An optimizer's state as ``opt.<param index>.<name>`` tensors plus its JSON part."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            t = torch.as_tensor(v, dtype=torch.float32)
            tensors[f"opt.{pid}.{k}"] = t.detach().clone().reshape(-1) if t.dim() == 0 else t.detach().clone()
    return tensors, {"param_groups": sd["param_groups"], "class": type(opt).__name__}


def save_checkpoint(path: str | os.PathLike, net: QNetwork, metadata: dict[str, Any], *, kind: str = "solo",
                    target: QNetwork | None = None, optimizer: torch.optim.Optimizer | None = None) -> Path:
    """Write ``net`` (and, for resuming, ``target`` and ``optimizer``) with ``metadata`` atomically.

    The format version, kind, network, height, encodings and digest are filled in here;
    ``metadata`` brings the rest (step, games, validation score, options, ...).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    tensors = {f"net.{k}": v.detach().contiguous().cpu().clone() for k, v in net.state_dict().items()}
    meta = dict(metadata)
    if target is not None:
        tensors.update({f"target.{k}": v.detach().contiguous().cpu().clone() for k, v in target.state_dict().items()})
    if optimizer is not None:
        opt_tensors, meta["optimizer"] = _optimizer_tensors(optimizer)
        tensors.update(opt_tensors)
    cfg = net.cfg
    meta.update(format_version=FORMAT_VERSION, kind=kind, network=cfg.to_json(), levels=cfg.levels, h_max=cfg.h_max,
                encodings={"dir": cfg.dir, "heu": cfg.heu, "takeable": cfg.takeable, "counts": cfg.counts},
                sha256=digest(tensors))
    meta.setdefault("heights", [cfg.levels])
    meta.setdefault("created", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    for key in _REQUIRED:
        meta.setdefault(key, None)
    data = st_save(tensors, metadata={_META_KEY: json.dumps(meta, sort_keys=True)})
    return write_atomically(Path(path), data)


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
    data = read_file_bytes(path, CheckpointError)
    if len(data) > MAX_CHECKPOINT_BYTES:  # it grew between the size check and the read
        raise CheckpointError(f"checkpoint {path} is over the {MAX_CHECKPOINT_BYTES >> 20} MB a jenga-viz "
                              f"checkpoint can be: not a jenga-viz checkpoint")
    return data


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


def _metadata(path: Path, header: dict[str, Any], kind: str | None) -> dict[str, Any]:
    meta_block = header.get("__metadata__")
    raw = meta_block.get(_META_KEY) if isinstance(meta_block, dict) else None
    if raw is None:
        raise CheckpointError(f"checkpoint {path} has no jenga-viz metadata: it was not written by jenga-viz train")
    try:
        meta = json.loads(raw)
    except (TypeError, json.JSONDecodeError):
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
    if meta["kind"] not in KINDS:
        raise CheckpointError(f"checkpoint {path} is of an unknown kind {meta['kind']!r}")
    if kind is not None and meta["kind"] != kind:
        raise CheckpointError(f"{path} is a {meta['kind']} checkpoint, not a {kind} one: pass a {kind} checkpoint "
                              f"({'checkpoints/versus.safetensors' if kind == 'versus' else 'checkpoints/dqn-levels-NN.safetensors'})")
    return meta


def read_metadata(path: str | os.PathLike, kind: str | None = None) -> dict[str, Any]:
    """The metadata of a checkpoint, checked as far as the header allows (weights not loaded)."""
    path = Path(path)
    data = _read(path)
    return _metadata(path, _header(path, data), kind)


def _network_config(path: Path, meta: dict[str, Any], levels: int | None) -> NetConfig:
    try:
        cfg = NetConfig.from_json(meta["network"])
    except ValueError as exc:
        raise CheckpointError(f"checkpoint {path} describes an unknown network ({exc})") from None
    if cfg.levels != meta["levels"] or cfg.h_max != meta["h_max"]:
        raise CheckpointError(f"checkpoint {path} metadata disagrees with itself about the height "
                              f"(levels {meta['levels']}, network for {cfg.levels})")
    if levels is not None:
        if meta["kind"] == "solo" and cfg.levels != levels:
            raise CheckpointError(f"checkpoint {path} was trained for {cfg.levels} levels, not {levels}: "
                                  f"use a checkpoint for {levels} levels")
        if meta["kind"] == "versus" and levels > cfg.levels:
            raise CheckpointError(f"checkpoint {path} plays towers of up to {cfg.levels} starting levels, "
                                  f"not {levels}: train a versus agent with --levels {levels}")
    return cfg


def _check_shapes(path: Path, header: dict[str, Any], cfg: NetConfig, meta: dict[str, Any]) -> None:
    """Every tensor the header lists is one the metadata's network (or its training state) has, of
    that shape, in float32; all of the network's are there. Nothing is allocated."""
    try:
        with torch.device("meta"):
            params = QNetwork(cfg).state_dict()
            trainable = [tuple(p.shape) for p in QNetwork(cfg).parameters()]
    except (ValueError, RuntimeError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path} describes an impossible network: {exc}") from None
    expected = {f"net.{k}": tuple(v.shape) for k, v in params.items()}
    try:
        found = {k: (tuple(int(d) for d in v["shape"]), v["dtype"]) for k, v in header.items() if k != "__metadata__"}
    except (TypeError, KeyError, ValueError):
        raise CheckpointError(f"checkpoint {path} has a damaged header (tensor shapes)") from None
    has_target = any(k.startswith("target.") for k in found)
    if has_target:
        expected.update({f"target.{k}": tuple(v.shape) for k, v in params.items()})
    problems = []
    for name, (shape, dtype) in found.items():
        m = _OPT_NAME.match(name)
        if m and "optimizer" in meta:
            pid, key = int(m.group(1)), m.group(2)
            if pid >= len(trainable):
                problems.append(f"unexpected {name}")
            elif shape not in (trainable[pid], (1,)):
                problems.append(f"{name} is {shape}, not {trainable[pid]}")
        elif name not in expected:
            problems.append(f"unexpected {name}")
        elif shape != expected[name]:
            problems.append(f"{name} is {shape} not {expected[name]}")
        if dtype != "F32":
            problems.append(f"{name} is {dtype}, not F32")
    lacking = sorted(set(expected) - set(found))
    if lacking:
        problems.insert(0, f"missing {', '.join(lacking[:3])}")
    if problems:
        raise CheckpointError(f"checkpoint {path} does not fit the network its metadata describes: "
                              f"{'; '.join(problems[:3])}")


def read_checkpoint(path: str | os.PathLike, *, kind: str | None = None, levels: int | None = None) -> Checkpoint:
    """Load a checkpoint of either kind (or only ``kind``), refusing it unless every guard passes.

    ``levels``: a solo checkpoint must be for exactly that height, a versus one must cover it.
    """
    path = Path(path)
    data = _read(path)
    header = _header(path, data)
    meta = _metadata(path, header, kind)
    cfg = _network_config(path, meta, levels)
    _check_shapes(path, header, cfg, meta)
    try:
        tensors = st_load(data)
    except (SafetensorError, Exception) as exc:  # safetensors raises several types on damage
        raise CheckpointError(f"checkpoint {path} is damaged: {' '.join(str(exc).split())}") from None
    if digest(tensors) != meta["sha256"]:
        raise CheckpointError(f"checkpoint {path} has been altered: its tensors do not match the recorded checksum")
    bad = sorted(k for k, t in tensors.items() if not torch.isfinite(t).all())
    if bad:
        raise CheckpointError(f"checkpoint {path} holds non-finite weights ({', '.join(bad[:3])}): "
                              f"it cannot be played; retrain it")
    net = QNetwork(cfg)
    net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
    net.eval()
    target = {k[7:]: v for k, v in tensors.items() if k.startswith("target.")} or None
    optimizer = None
    if "optimizer" in meta and isinstance(meta["optimizer"], dict):
        state: dict[int, dict[str, torch.Tensor]] = {}
        for name, v in tensors.items():
            m = _OPT_NAME.match(name)
            if m:
                state.setdefault(int(m.group(1)), {})[m.group(2)] = v.reshape(()) if m.group(2) == "step" else v
        optimizer = {"state": state, "param_groups": meta["optimizer"].get("param_groups"),
                     "class": meta["optimizer"].get("class")}
    return Checkpoint(net, meta, target, optimizer)


def load_checkpoint(path: str | os.PathLike, *, kind: str | None = None,
                    levels: int | None = None) -> tuple[QNetwork, dict[str, Any]]:
    """``(network in eval mode, metadata)`` of a checkpoint: :func:`read_checkpoint` without the training state."""
    ck = read_checkpoint(path, kind=kind, levels=levels)
    return ck.net, ck.metadata
