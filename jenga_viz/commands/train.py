"""``jenga-viz train``: train a DQN agent headless, solo or versus, with the same flags in both modes.

A progress bar shows the live validation score (solo: greedy moves / the solver's optimum;
versus: the value kept on winning positions); metrics go to a CSV beside the checkpoint
(CleanRL's names: ``charts/episodic_return``, ``losses/td_loss``, ``eval/...``); every
``--eval-every`` moves the network is validated and the checkpoint written atomically. A
full disk or a read-only folder is a warning, and training goes on.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
from pathlib import Path
from jenga_viz.commands.args import EXTRACT_METAVAR, check_careful, extract_type, seed_type


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mode", choices=("solo", "versus"), default="solo",
                        help="solo: the tallest tower (default); versus: the two-player game by self-play "
                             "(one model for every height from 6, or LEVELS if lower, to LEVELS)")
    parser.add_argument("--levels", type=int, required=True,
                        help="starting tower height (solo: 3-30; versus: the tallest, 2-18)")
    parser.add_argument("--physics", choices=("rules", "pybullet"), default="rules",
                        help="environment: the batched rules engine (default) or pybullet (validated on pybullet "
                             "too; the best checkpoint is kept beside --out as NAME-best.safetensors)")
    parser.add_argument("--workers", type=str, default=None,
                        help="pybullet: worker processes stepping the towers, the learner stays in this process "
                             "(default: one per core)")
    parser.add_argument("--envs", type=int, default=None,
                        help="pybullet: towers played at once (default: 4 with the physics preset, else one per "
                             "worker, at least 2; never fewer than the workers); with 4 or more the trainer plays "
                             "them in two banks, one bank's moves in flight while it learns from the other's, so "
                             "the workers never wait for the learner")
    parser.add_argument("--ray", default=None, metavar="ADDRESS",
                        help="pybullet: run the workers as Ray actors on the cluster at ADDRESS (HOST:PORT, "
                             "ray://HOST:PORT, or local); needs pip install -e \".[cluster]\"")
    parser.add_argument("--extract", type=extract_type, metavar=EXTRACT_METAVAR, default=None,
                        help="pybullet: how blocks come out (default teleport; push: a slow push, careful unless "
                             "--no-careful; tap: a push at 2 m/s; feel: a careful push, and a tap when it stops); "
                             "validation games play the same way")
    parser.add_argument("--careful", action=argparse.BooleanOptionalAction, default=None,
                        help="pybullet, push: a push stops when the tower answers (no move is made, reward 0, and "
                             "the block is not offered again until another comes out; default on)")
    parser.add_argument("--dir", action=argparse.BooleanOptionalAction, default=True,
                        help="directional input channel (default on)")
    parser.add_argument("--heu", action=argparse.BooleanOptionalAction, default=True,
                        help="heuristic features (default on)")
    parser.add_argument("--preset", choices=("tuned", "physics", "seed", "fc"), default=None,
                        help="learning algorithm: tuned (the shipped rules agents'; the default on the rules), physics "
                             "(tuned for a budget of thousands of moves: the shipped pybullet agents'; the solo default "
                             "on pybullet), seed (the paper's) or fc (the first shipped agents': the seed's fully "
                             "connected head, fresh towers only)")
    parser.add_argument("--steps", type=int, default=None,
                        help="total environment moves to train for (default: the preset's)")
    parser.add_argument("--eval-every", type=int, default=None,
                        help="validate and write the checkpoint every this many moves")
    parser.add_argument("--seed", type=seed_type(), default=0)
    parser.add_argument("--lr", type=float, default=None, help="learning rate (default: the preset's)")
    parser.add_argument("--eps-start", type=float, default=None,
                        help="exploration rate when learning starts (default: the preset's; fine-tuning a good "
                             "agent wants a small one)")
    parser.add_argument("--eps-end", type=float, default=None,
                        help="exploration rate at the end of its decay (default: the preset's)")
    parser.add_argument("--out", type=Path, default=None,
                        help="checkpoint path (default runs/dqn-levels-NN.safetensors, or runs/versus.safetensors)")
    parser.add_argument("--metrics", type=Path, default=None, help="metrics CSV (default: beside the checkpoint)")
    parser.add_argument("--tensorboard", type=Path, default=None, metavar="DIR",
                        help="also write the metrics (the same CleanRL names) to TensorBoard in DIR; needs "
                             "pip install 'jenga-viz[tensorboard]'")
    parser.add_argument("--resume", action="store_true",
                        help="continue from --out: network, target network, optimizer, step and game counts")
    parser.add_argument("--init", type=Path, default=None,
                        help="start from this checkpoint's weights, counts at zero (e.g. fine-tune on pybullet)")
    parser.add_argument("--stop-at-optimum", action="store_true",
                        help="stop at the first validation with the best score there is (solo: the solver's optimum)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the machine is shared)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from jenga_viz.agent.api import TRAINABLE_LEVELS, checkpoint_dir
    from jenga_viz.agent.train import PRESETS, Trainer, make_config

    mode = args.mode
    lo, hi = (TRAINABLE_LEVELS.start, TRAINABLE_LEVELS.stop - 1) if mode == "solo" else (2, 18)
    if not lo <= args.levels <= hi:
        raise ValueError(f"--levels must lie in {lo}..{hi} in {mode} mode, got {args.levels}")
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    workers = _workers(args)
    if args.init is not None:
        _check_init(args.init, args.levels, mode)
    default_name = f"dqn-levels-{args.levels:02d}.safetensors" if mode == "solo" else "versus.safetensors"
    out = args.out or Path("runs") / default_name
    metrics = args.metrics or out.with_suffix(".csv")
    if args.resume and args.init:
        raise ValueError("--resume and --init both name a starting point: give one")
    if args.resume and not out.exists():
        raise ValueError(f"--resume: no checkpoint at {out}: train without --resume first, or pass --out")
    shipped = {checkpoint_dir().resolve()}
    if out.exists() and not args.resume and (out.resolve().parent in shipped or out.resolve().parent.name == "checkpoints"):
        raise ValueError(f"{out} is a shipped checkpoint: pass another --out, or --resume to continue it")
    overrides = dict(levels=args.levels, physics=args.physics, dir=args.dir, heu=args.heu, seed=args.seed,
                     out=str(out), metrics=str(metrics), stop_at_optimum=args.stop_at_optimum,
                     threads=args.threads, eval_every=args.eval_every, lr=args.lr, total_steps=args.steps,
                     eps_start=args.eps_start, eps_end=args.eps_end)
    preset = args.preset or ("physics" if args.physics == "pybullet" and mode == "solo" else "tuned")
    if (args.extract is not None or args.careful is not None) and args.physics != "pybullet":
        raise ValueError("--extract and --careful move blocks in the physics: add --physics pybullet")
    check_careful(args.extract, args.careful)
    if args.extract is not None:
        overrides.update(extract=args.extract, careful=args.extract == "push" and args.careful is not False)
    if args.physics == "pybullet":  # each move is a simulation: few towers, frequent checkpoints
        overrides.update(workers=workers, ray=args.ray, learning_starts=0 if args.init else None)
        if preset == "physics":  # the preset's own schedule, with a tower for every worker
            overrides.update(num_envs=_envs(args, workers, PRESETS["physics"]["solo"]["num_envs"]))
        else:
            overrides.update(num_envs=_envs(args, workers), eval_every=args.eval_every or 200,
                             learning_starts=0 if args.init else 500)
    try:
        cfg = make_config(preset, mode, **overrides)
    except ValueError as exc:  # the config's field names, said as the flags that set them
        raise ValueError(_as_flags(str(exc))) from None
    if args.tensorboard is not None:
        from jenga_viz.agent.train import tensorboard_writer

        tensorboard_writer()  # refused before training if the package is missing
        cfg.tensorboard = str(args.tensorboard)
    made = _check_outputs(out, metrics, default_name)
    try:
        trainer = Trainer(cfg, resume=out if args.resume else None, init=args.init, progress=not args.no_progress)
    except BaseException:
        for folder in made:  # refused after all: leave no empty folder behind
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    summary = trainer.run()
    summary["checkpoint"] = str(out)
    summary["metrics"] = str(metrics)
    written = out.is_file()
    if args.json:
        print(json.dumps(summary))
    elif not written:
        print(f"trained {mode} {summary['steps']} moves, but no checkpoint could be written to {out} "
              "(see the warnings above)")
    else:
        v = summary["validation"] or {}
        score = (f"greedy {v.get('score')}/{summary['optimum']} moves" if mode == "solo"
                 else f"validation value kept {v.get('score', float('nan')):.3f}")
        best = f" (best: {summary['best_checkpoint']})" if summary.get("best_checkpoint") else ""
        print(f"trained {mode} {summary['steps']} moves, {summary['games']} games, {summary['updates']} updates "
              f"in {summary['wall_s']:.1f} s on {args.physics}; {score} on {summary['validated_on']}; "
              f"checkpoint {out}{best}")
    return 0 if written else 1


#: TrainConfig field -> the flag that sets it (for messages).
_FLAGS = {"total_steps": "--steps", "eval_every": "--eval-every", "eps_start": "--eps-start",
          "eps_end": "--eps-end", "lr": "--lr", "num_envs": "--envs", "workers": "--workers"}


def _as_flags(message: str) -> str:
    return re.sub(r"\b(" + "|".join(_FLAGS) + r")\b", lambda m: _FLAGS[m.group(1)], message)


def _check_outputs(out: Path, metrics: Path, default_name: str) -> list[Path]:
    """``--out`` and ``--metrics`` name two different files whose folders exist or can be made;
    returns the folders it made, deepest first.

    Checked before training starts: a typo found after an hour of training loses it. (A
    folder that fills up or turns read-only later is a warning, and training goes on.)
    """
    for flag, path in (("--out", out), ("--metrics", metrics)):
        if path.is_dir():
            raise ValueError(f"{flag} {path} is a folder: name a file in it, e.g. {path / default_name}")
    if metrics.resolve() == out.resolve():
        raise ValueError(f"the metrics CSV would be written over the checkpoint {out}: give --out a "
                         f".safetensors name, or pass --metrics with another file")
    made: list[Path] = []
    for flag, path in (("--out", out), ("--metrics", metrics)):
        missing = [p for p in (path.parent, *path.parent.parents) if not p.exists()]
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"{flag} {path}: cannot make its folder {path.parent} ({exc.strerror or exc})") from None
        made.extend(missing)
    return made


#: More towers than this is a typo, not a training run.
MAX_ENVS = 1024


def _envs(args: argparse.Namespace, workers: int, default: int = 2) -> int:
    """``--envs`` (pybullet towers played at once; default ``default``, at least one per worker)."""
    if args.envs is None:
        return max(default, workers)
    if not 1 <= args.envs <= MAX_ENVS:
        raise ValueError(f"--envs must be a whole number of towers from 1 to {MAX_ENVS}, got {args.envs}")
    if args.envs < workers:
        raise ValueError(f"--envs {args.envs} is fewer towers than --workers {workers}: each worker needs a tower")
    return args.envs


def _workers(args: argparse.Namespace) -> int:
    """``--workers`` (default one per core) for pybullet; a count that is not one is refused."""
    import os

    from jenga_viz.rollouts import check_ray_address, check_workers

    if args.physics != "pybullet":
        if args.workers is not None or args.ray is not None or args.envs is not None:
            raise ValueError("--workers, --envs and --ray are for pybullet towers: add --physics pybullet")
        return 0
    if args.workers is None:
        workers = os.cpu_count() or 1
    else:
        try:
            workers = int(args.workers)
        except ValueError:
            raise ValueError(f"--workers must be a whole number, got {args.workers!r}") from None
        check_workers(workers)
    if args.ray is not None:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError('--ray needs Ray, the optional extra: pip install -e ".[cluster]"') from None
        check_ray_address(args.ray)
    return workers


def _check_init(path: Path, levels: int, mode: str) -> None:
    """``--init`` must be a checkpoint of this mode and height."""
    from jenga_viz.agent.checkpoint import read_metadata

    if not path.is_file():
        raise ValueError(f"--init {path}: no such file")
    meta = read_metadata(path)
    if meta.get("kind") != mode:
        raise ValueError(f"--init {path} is a {meta.get('kind')} checkpoint: pass a {mode} one")
    if mode == "solo" and meta.get("levels") != levels:
        raise ValueError(f"--init {path} was trained for {meta.get('levels')} levels, not {levels}: pass "
                         f"checkpoints/dqn-levels-{levels:02d}.safetensors or --levels {meta.get('levels')}")
