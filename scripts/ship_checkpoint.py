#!/usr/bin/env python
"""Copy a trained checkpoint into checkpoints/ as a shipped agent: the network's weights and metadata only.

The trainer's files also hold the target network and the optimizer state (for --resume);
a shipped agent needs neither. ``--from`` records the checkpoint it was fine-tuned from,
``--eval`` the held-out evaluation files (``jenga-viz eval --json`` output) and
``--random-starts`` an ``eval --start random --json`` result (the page's Agent panel says it) in its
metadata.

Usage: ``.venv/bin/python scripts/ship_checkpoint.py SRC DST [--from CKPT] [--eval JSON ...] [--random-starts JSON]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", type=Path)
    p.add_argument("dst", type=Path)
    p.add_argument("--from", dest="origin", type=Path, default=None, help="the checkpoint it was fine-tuned from")
    p.add_argument("--eval", nargs="*", type=Path, default=[], help="held-out evaluations to record")
    p.add_argument("--random-starts", type=Path, default=None,
                   help="`jenga-viz eval --start random --json` output to record (the page shows it)")
    args = p.parse_args()
    from jenga_viz.agent.checkpoint import read_checkpoint, save_checkpoint

    ck = read_checkpoint(args.src)
    meta = {k: v for k, v in ck.metadata.items() if k != "optimizer"}
    if args.origin is not None:
        meta["fine_tuned_from"] = args.origin.name
    if args.eval:
        meta["held_out_evaluation"] = [json.loads(path.read_text()) for path in args.eval]
    if args.random_starts is not None:
        rs = json.loads(args.random_starts.read_text())
        meta["random_starts"] = {k: rs[k] for k in ("positions", "seed", "optimal_share", "mean_shortfall",
                                                   "worst_shortfall", "collapse_rate")}
    save_checkpoint(args.dst, ck.net, meta, kind=ck.metadata["kind"])
    print(f"{args.dst}: {args.dst.stat().st_size} bytes, validation {meta.get('validation_score')} "
          f"on {meta.get('validated_on')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
