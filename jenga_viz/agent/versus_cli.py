"""``jenga-viz train --mode versus`` and ``jenga-viz eval --mode versus``: thin wrappers.

The subcommands' own modules add ``--mode`` and hand the parsed arguments here, so the
versus options live beside the versus code. Bad values raise ``ValueError`` with a one-line
message (the CLI prints it and exits 2).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from jenga_viz.agent.versus import DEFAULT_LEVELS, OPPONENTS, STARTS


def versus_heights_for_train(levels: int) -> list[int]:
    """``--levels N`` in versus mode: one model for every height from 6 (or N if lower) to N."""
    if not 2 <= levels <= 18:
        raise ValueError(f"--levels {levels}: the versus model covers 2 to 18 levels (trained on 6-18)")
    return list(range(min(6, levels), levels + 1))


def run_train(args: argparse.Namespace) -> int:
    """Train the versus agent from the ``train`` subcommand's arguments."""
    from dataclasses import replace

    from jenga_viz.agent.versus import VersusTrainConfig, train_versus

    if getattr(args, "physics", "rules") != "rules":
        raise ValueError("--mode versus trains on the rules engine only: drop --physics pybullet")
    for name in ("init", "metrics"):
        if getattr(args, name, None) is not None:
            raise ValueError(f"--{name} is for single-player training; with --mode versus the metrics CSV "
                             f"goes beside --out and --resume continues a run")
    cfg = VersusTrainConfig()
    cfg = replace(cfg, net=replace(cfg.net, dir=getattr(args, "dir", True), heu=getattr(args, "heu", True)))
    if getattr(args, "lr", None) is not None:
        cfg = replace(cfg, lr=float(args.lr))
    heights = versus_heights_for_train(int(args.levels))
    out = Path(args.out) if getattr(args, "out", None) else Path("runs") / "versus.safetensors"
    if args.resume and not out.exists():
        raise ValueError(f"--resume: no checkpoint at {out}: train without --resume first, or pass --out")
    if out.exists() and not args.resume and out.resolve().parent.name == "checkpoints":
        raise ValueError(f"{out} is a shipped checkpoint: pass another --out, or --resume to continue it")
    steps = args.steps if getattr(args, "steps", None) is not None else 14000
    meta = train_versus(heights, steps=steps, seed=args.seed, out=out, resume=args.resume, config=cfg,
                        progress=not getattr(args, "no_progress", False))
    summary = {"mode": "versus", "levels": heights, "steps": meta["step"], "games": meta["games"],
               "validation_value_kept": meta["validation_score"], "checkpoint": str(out),
               "metrics": str(out.with_suffix(".csv"))}
    if getattr(args, "json", False):
        print(json.dumps(summary))
    else:
        print(f"trained the versus agent {summary['steps']} steps ({summary['games']} games) on "
              f"{heights[0]}-{heights[-1]} levels; validation value kept {summary['validation_value_kept']:.3f}; "
              f"checkpoint {out}")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    """Evaluate the versus agent from the ``eval`` subcommand's arguments."""
    from jenga_viz.agent.versus import evaluate_versus
    from jenga_viz.commands.solve import parse_levels

    if getattr(args, "physics", "rules") != "rules":
        raise ValueError("--mode versus evaluates on the rules engine only: drop --physics pybullet")
    opponent = getattr(args, "opponent", None) or "random"
    if opponent not in OPPONENTS:
        raise ValueError(f"--opponent {opponent!r}: choose one of {', '.join(OPPONENTS)}")
    games = getattr(args, "games", None) or 100
    heights = parse_levels(args.levels)
    res = evaluate_versus(heights, opponent, games=games, checkpoint=args.checkpoint, seed=args.seed,
                          start=getattr(args, "start", None))
    if getattr(args, "json", False):
        print(json.dumps(res))
    else:
        vk = res["value_kept_rate"]
        print(f"versus {opponent} ({res['start']} positions, levels {heights[0]}-{heights[-1]}): "
              f"won {res['wins']}/{res['games']} (agent first in {res['first_player_games']}); value kept "
              f"{'n/a' if vk is None else f'{100 * vk:.1f}%'} over {res['value_positions']} winning positions")
    return 0


__all__ = ["run_train", "run_eval", "versus_heights_for_train", "DEFAULT_LEVELS", "STARTS"]
