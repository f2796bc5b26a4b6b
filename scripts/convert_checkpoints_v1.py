#!/usr/bin/env python
"""Rewrite format-1 solo checkpoints in format 2: the same weights, new metadata.

Format 1 held the solo network's tensors under their own names (``conv.0.weight``, ...)
and metadata without ``kind``. Format 2 (``jenga_viz/agent/checkpoint.py``) names them
``net.*``, adds ``kind: "solo"``, ``heights``, ``games`` (format 1's ``episode``) and
``updates``, and a digest over names, shapes, dtypes and bytes. Each file is checked
before it is replaced: the format-1 digest must match, every tensor of the new file must
be bit-for-bit the old one, and the Q-values of a few positions must be identical.

Usage: ``python scripts/convert_checkpoints_v1.py checkpoints/dqn-levels-*.safetensors``
(this is how the shipped solo checkpoints were converted; ``--check`` only verifies).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import struct
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load as st_load

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from jenga_viz.agent.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from jenga_viz.agent.network import NetConfig, QNetwork  # noqa: E402
from jenga_viz.tower import Tower  # noqa: E402


def v1_digest(tensors: dict[str, torch.Tensor]) -> str:
    """Format 1's SHA-256: names, shapes and bytes."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def read_v1(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    meta = json.loads(json.loads(data[8:8 + n])["__metadata__"]["jenga_viz"])
    if meta.get("format_version") != 1:
        raise SystemExit(f"{path}: format version {meta.get('format_version')!r}, not 1")
    tensors = st_load(data)
    if v1_digest(tensors) != meta["sha256"]:
        raise SystemExit(f"{path}: its format-1 digest does not match; not converting a damaged file")
    return tensors, meta


def positions(levels: int, count: int = 12) -> tuple[np.ndarray, list[Tower]]:
    rng = np.random.default_rng(levels)
    towers = []
    t = Tower.initial(levels)
    while len(towers) < count:
        towers.append(t)
        safe = t.safe_moves()
        t = t.play(safe[rng.integers(len(safe))]) if safe else Tower.initial(levels)
    h = 3 * levels - 2
    pats = np.zeros((len(towers), h), dtype=np.uint8)
    for i, tw in enumerate(towers):
        pats[i, : tw.height] = tw.levels
    return pats, towers


def convert(path: Path, check_only: bool) -> str:
    tensors, meta = read_v1(path)
    cfg = NetConfig.from_json(meta["network"])
    net = QNetwork(cfg)
    net.load_state_dict(tensors)
    net.eval()
    new_meta = {k: v for k, v in meta.items() if k not in ("format_version", "sha256", "episode", "network",
                                                           "encodings", "levels", "h_max")}
    new_meta["games"] = meta.get("episode")
    new_meta["updates"] = meta.get("updates")
    new_meta["heights"] = [cfg.levels]
    new_meta["options"] = {"mode": "solo", **(meta.get("options") or {})}
    new_meta["validation"] = (f"moves of one greedy game from a fresh {cfg.levels}-level tower on the rules engine")
    new_meta["converted_from"] = {"format_version": 1, "sha256": meta["sha256"]}
    out = path.with_suffix(".v2.tmp")
    save_checkpoint(out, net, new_meta, kind="solo")
    new_net, loaded = load_checkpoint(out, kind="solo", levels=cfg.levels)
    for name, t in tensors.items():
        if not torch.equal(new_net.state_dict()[name], t):
            raise SystemExit(f"{path}: tensor {name} changed in the conversion")
    pats, _ = positions(cfg.levels)
    with torch.no_grad():
        if not torch.equal(net.q_patterns(pats), new_net.q_patterns(pats)):
            raise SystemExit(f"{path}: Q-values changed in the conversion")
    if check_only:
        out.unlink()
    else:
        out.replace(path)
    return (f"{path.name}: {len(tensors)} tensors identical, Q-values identical; step {loaded['step']}, "
            f"games {loaded['games']}, validation {loaded['validation_score']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--check", action="store_true", help="verify the conversion, do not replace the files")
    args = ap.parse_args(argv)
    for p in args.paths:
        print(convert(p, args.check))
    return 0


if __name__ == "__main__":
    sys.exit(main())
