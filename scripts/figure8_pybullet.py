#!/usr/bin/env python
"""The seed's Figure 8, rerun: a DQN trained from scratch in pybullet on a 10-level tower.

For each preset (``seed``: the paper's algorithm; ``fc``: the first shipped agents' preset;
``physics``: today's default on pybullet) this trains from scratch on pybullet (teleport
moves, seeded block variation), as ``jenga-viz train --physics pybullet`` sets it up (the
``seed`` and ``fc`` presets: 2 towers per worker at least, learning after 500 moves; the
``physics`` preset: its own four towers and schedule), for ``--episodes`` games, validating
every ``--every`` games with greedy games on pybullet towers of fixed physics seeds
(``validate.VALIDATION_SEEDS``). It writes

* ``docs/figure8-pybullet-10-levels.png``: greedy moves on pybullet against episodes and
  against moves, every preset;
* ``docs/figure8-pybullet.json``: every validation, wall times, the command and the machine.

Validations before the first gradient update (the first 500 moves are random play) score
the untrained network: the plot marks where learning starts, and ``best_after_learning``
leaves those out. ``--replot`` redraws the figure and the derived figures from a recorded
JSON without training again.

Usage: ``.venv/bin/python scripts/figure8_pybullet.py [--episodes 300] [--every 10] [--workers 2]``
       ``.venv/bin/python scripts/figure8_pybullet.py --replot docs/figure8-pybullet.json``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def train(preset: str, levels: int, episodes: int, every: int, workers: int, seed: int, out_dir: Path) -> dict:
    from jenga_viz.agent.train import Trainer, make_config

    out = out_dir / f"figure8-{preset}.safetensors"
    towers = {} if preset == "physics" else dict(num_envs=max(2, workers), learning_starts=500)
    cfg = make_config(preset, levels=levels, physics="pybullet", workers=workers, **towers,
                      total_episodes=episodes, eval_every_episodes=every,
                      eval_every=10**9, total_steps=10**9, seed=seed, out=str(out),
                      metrics=str(out.with_suffix(".csv")))
    trainer = Trainer(cfg)
    start = time.perf_counter()
    summary = trainer.run()
    wall = time.perf_counter() - start
    history = [{"episodes": h["games"], "steps": h["step"], "greedy_moves": h["eval/greedy_moves"],
                "greedy_return": h["eval/greedy_return"], "min_moves": h.get("min_moves"),
                "random_optimal_share": h.get("random_optimal_share")}
               for h in trainer.history]
    run = {"preset": preset, "levels": levels, "episodes": summary["games"], "steps": summary["steps"],
           "updates": summary["updates"], "wall_s": wall, "optimum": summary["optimum"],
           "learning_starts": cfg.learning_starts, "validation_seeds": list(cfg.val_seeds), "history": history}
    return derive(run)


def derive(run: dict) -> dict:
    """Best and final greedy moves, over all validations and over those after learning began."""
    history = run["history"]
    moves = [h["greedy_moves"] for h in history]
    learnt = [h for h in history if h["steps"] > run.get("learning_starts", 500)]
    best_learnt = max((h["greedy_moves"] for h in learnt), default=None)
    at_optimum = [h for h in learnt if h["greedy_moves"] >= run["optimum"]]
    return dict(run, best_greedy_moves=max(moves), final_greedy_moves=moves[-1],
                first_episode_at_optimum=at_optimum[0]["episodes"] if at_optimum else None,
                first_move_at_optimum=at_optimum[0]["steps"] if at_optimum else None,
                validations_at_optimum_after_first=(sum(h["greedy_moves"] >= run["optimum"] for h in learnt
                                                        if h["steps"] >= at_optimum[0]["steps"])
                                                    if at_optimum else 0),
                validations_after_first=(sum(h["steps"] >= at_optimum[0]["steps"] for h in learnt)
                                         if at_optimum else 0),
                first_episode_at_best=next(h["episodes"] for h in history if h["greedy_moves"] == max(moves)),
                best_after_learning=best_learnt,
                first_episode_at_best_after_learning=next((h["episodes"] for h in learnt
                                                           if h["greedy_moves"] == best_learnt), None),
                first_learnt_episode=learnt[0]["episodes"] if learnt else None)


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_e, ax_s) = plt.subplots(1, 2, figsize=(11, 4))
    for run in runs:
        y = [h["greedy_moves"] for h in run["history"]]
        ax_e.plot([h["episodes"] for h in run["history"]], y, marker=".", label=f"{run['preset']} preset")
        ax_s.plot([h["steps"] for h in run["history"]], y, marker=".", label=f"{run['preset']} preset")
    opt = runs[0]["optimum"]
    for ax in (ax_e, ax_s):
        ax.axhline(opt, color="grey", ls="--", lw=1, label=f"optimum ({opt})")
    # Before move 500 every preset plays at random (the untrained network's greedy game is luck).
    ax_s.axvline(500, color="black", ls=":", lw=1, label="first update (move 500)")
    ax_e.set(xlabel="episodes (games)", ylabel="greedy moves before collapse", title="Greedy moves on pybullet, by games")
    ax_s.set(xlabel="pybullet moves", ylabel="greedy moves before collapse", title="... and by moves")
    seeds = ", ".join(map(str, runs[0]["validation_seeds"]))
    fig.suptitle(f"Figure 8 rerun: DQN trained from scratch in pybullet, {runs[0]['levels']} levels "
                 f"(mean of greedy games on physics seeds {seeds})", fontsize=10)
    for ax in (ax_e, ax_s):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--levels", type=int, default=10)
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--every", type=int, default=10, help="validate every this many episodes")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--presets", nargs="+", default=["seed", "fc", "physics"])
    p.add_argument("--out", type=Path, default=REPO / "docs")
    p.add_argument("--replot", type=Path, default=None, help="redraw from this recorded JSON (no training)")
    args = p.parse_args()
    if args.replot is not None:
        record = json.loads(args.replot.read_text())
        record["runs"] = [derive(dict(r, learning_starts=r.get("learning_starts", 500))) for r in record["runs"]]
        plot(record["runs"], args.out / f"figure8-pybullet-{record['runs'][0]['levels']}-levels.png")
        args.replot.write_text(json.dumps(record, indent=1) + "\n")
        return 0
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            run = train(preset, args.levels, args.episodes, args.every, args.workers, args.seed, Path(tmp))
            print(f"{preset}: {run['episodes']} episodes, {run['steps']} moves in {run['wall_s']:.0f} s; "
                  f"best {run['best_greedy_moves']}, final {run['final_greedy_moves']} of {run['optimum']}",
                  flush=True)
            runs.append(run)
    args.out.mkdir(parents=True, exist_ok=True)
    plot(runs, args.out / f"figure8-pybullet-{args.levels}-levels.png")
    record = {"command": "python scripts/figure8_pybullet.py " + " ".join(sys.argv[1:]),
              "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                          "load_avg_end": os.getloadavg()},
              "runs": runs}
    (args.out / "figure8-pybullet.json").write_text(json.dumps(record, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
