"""The seed's Table 1 and Figures 6/7, rerun: the four Dir/Heu settings x heights x seeds.

Each run trains from scratch for a budget of games (the seed's "episodes", about 250 in
Table 1) with the chosen preset (``seed``: the paper's algorithm -- plain DQN, squared
error, RMSprop 1e-4, one-step targets, fully connected head), playing a greedy
validation game every few games. Table 1's figure is the most moves made in any
validation game; we report its mean and spread over seeds, plus the final greedy game.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from jenga_viz.agent.train import Trainer, make_config

__all__ = ["SETTINGS", "PAPER_TABLE1", "run_ablation", "write_outputs"]

#: (label, dir, heu) in the paper's row order.
SETTINGS: list[tuple[str, bool, bool]] = [
    ("Dir, Heu", True, True),
    ("w/o Dir, Heu", False, True),
    ("Dir, w/o Heu", True, False),
    ("w/o Dir, w/o Heu", False, False),
]
#: The seed's Table 1: max moves after ~250 episodes, {levels: {setting: moves}}.
PAPER_TABLE1: dict[int, dict[str, int]] = {
    5: {"Dir, Heu": 20, "w/o Dir, Heu": 15, "Dir, w/o Heu": 17, "w/o Dir, w/o Heu": 13},
    10: {"Dir, Heu": 33, "w/o Dir, Heu": 24, "Dir, w/o Heu": 25, "w/o Dir, w/o Heu": 18},
}


def run_one(levels: int, dir_: bool, heu: bool, seed: int, episodes: int, preset: str,
            eval_every_episodes: int, updates_per_step: int = 4) -> dict[str, Any]:
    cfg = make_config(preset, levels=levels, dir=dir_, heu=heu, seed=seed, total_episodes=episodes,
                      total_steps=10 ** 9, eval_every_episodes=eval_every_episodes, learning_starts=300,
                      eps_decay_steps=max(1000, episodes * levels), num_envs=8, updates_per_step=updates_per_step)
    trainer = Trainer(cfg)
    summary = trainer.run()
    hist = trainer.history
    return {"levels": levels, "dir": dir_, "heu": heu, "seed": seed, "preset": preset,
            "max_moves": max(h["moves"] for h in hist), "final_moves": hist[-1]["moves"],
            "curve": [(h["games"], h["return"], h["moves"]) for h in hist], "wall_s": summary["wall_s"],
            "optimum": trainer.optimum}


def run_ablation(heights: list[int], seeds: int = 3, episodes: int = 250, preset: str = "seed",
                 eval_every_episodes: int = 10, log=print) -> dict[str, Any]:
    runs = []
    start = time.perf_counter()
    for levels in heights:
        for label, d, h in SETTINGS:
            for seed in range(seeds):
                r = run_one(levels, d, h, seed, episodes, preset, eval_every_episodes)
                r["setting"] = label
                runs.append(r)
                log(f"  {levels:2d} levels, {label:17s} seed {seed}: max {r['max_moves']:3d}, final "
                    f"{r['final_moves']:3d} / {r['optimum']} ({r['wall_s']:.1f} s)")
    return {"heights": heights, "seeds": seeds, "episodes": episodes, "preset": preset,
            "eval_every_episodes": eval_every_episodes, "runs": runs, "wall_s": time.perf_counter() - start}


def table_markdown(result: dict[str, Any]) -> str:
    heights = result["heights"]
    head = "| Setting | " + " | ".join(f"{n} levels: ours (max) | final | paper" for n in heights) + " |"
    sep = "|---|" + "---|---|---|" * len(heights)
    lines = [head, sep]
    for label, _, _ in SETTINGS:
        cells = [label]
        for n in heights:
            rs = [r for r in result["runs"] if r["levels"] == n and r["setting"] == label]
            paper = PAPER_TABLE1.get(n, {}).get(label)
            paper_cell = str(paper) if paper is not None else "–"
            if not rs:
                cells += ["–", "–", paper_cell]
                continue
            mx = np.array([r["max_moves"] for r in rs], dtype=float)
            fin = np.array([r["final_moves"] for r in rs], dtype=float)
            cells += [f"{mx.mean():.1f} ± {mx.std():.1f}", f"{fin.mean():.1f} ± {fin.std():.1f}", paper_cell]
        lines.append("| " + " | ".join(cells) + " |")
    optima = {r["levels"]: r["optimum"] for r in result["runs"]}
    lines.append("")
    lines.append(f"Preset `{result['preset']}`, {result['episodes']} games per run, {result['seeds']} seeds, "
                 f"mean ± standard deviation over seeds; 'max' = most moves in any greedy validation game "
                 f"(every {result['eval_every_episodes']} games, the paper's measure), 'final' = the last one. "
                 "Optimum: " + ", ".join(f"{n} levels {optima[n]}" for n in heights) + ".")
    return "\n".join(lines)


def plot(result: dict[str, Any], levels: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for label, _, _ in SETTINGS:
        rs = [r for r in result["runs"] if r["levels"] == levels and r["setting"] == label]
        if not rs:
            continue
        k = min(len(r["curve"]) for r in rs)
        eps = np.mean([[c[0] for c in r["curve"][:k]] for r in rs], axis=0)
        ret = np.array([[c[1] for c in r["curve"][:k]] for r in rs])
        ax.plot(eps, ret.mean(axis=0), label=label)
        ax.fill_between(eps, ret.min(axis=0), ret.max(axis=0), alpha=0.15)
    ax.set_xlabel("training episodes (games)")
    ax.set_ylabel("validation reward (greedy game)")
    ax.set_title(f"{levels}-level tower: average validation reward ({result['preset']} preset, "
                 f"{result['seeds']} seeds)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_outputs(result: dict[str, Any], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    tag = result["preset"]
    paths = []
    p = out / f"ablation-{tag}.json"
    p.write_text(json.dumps(result, indent=1))
    paths.append(p)
    p = out / f"ablation-{tag}.md"
    p.write_text(table_markdown(result) + "\n")
    paths.append(p)
    for n in result["heights"]:
        p = out / f"ablation-{tag}-{n}-levels.png"
        plot(result, n, p)
        paths.append(p)
    return paths
