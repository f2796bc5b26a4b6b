"""The agent as the web app, ``eval`` and the physics see it: position in, Q-values and moves out.

One :class:`Agent` for both kinds of checkpoint: a *solo* agent (one height; Q-values
are the seed's returns) and a *versus* agent (every height up to its ``levels``;
Q-values are from the view of the player to move, +1 a win, -1 a loss).

* :meth:`Agent.load` reads a checkpoint (refusing a damaged or mismatched one with
  :class:`~jenga_viz.agent.checkpoint.CheckpointError`);
* :meth:`Agent.q_values` gives the Q-value of every legal move of a :class:`Tower`,
  :meth:`Agent.ranked_moves` the legal moves best first, :meth:`Agent.best_move` the
  greedy one (never an illegal move), :meth:`Agent.best_moves` many towers at once;
* :func:`default_checkpoint` names the shipped checkpoint (``$JENGA_VIZ_CHECKPOINTS``,
  else the package's ``checkpoints/``: :func:`jenga_viz.resources.shipped_dir`);
* :class:`AgentHolder` lets one thread swap in a newer agent while others keep using
  the one they already got (an :class:`Agent` is never mutated after loading).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from jenga_viz.agent.checkpoint import KINDS, CheckpointError, load_checkpoint
from jenga_viz.agent.encoding import towers_to_arrays
from jenga_viz.agent.network import QNetwork
from jenga_viz.agent.play import q_values as network_q_values
from jenga_viz.agent.targets import MASK_VALUE
from jenga_viz.resources import shipped_dir
from jenga_viz.tower import Move, Tower, move_from_action

__all__ = ["Agent", "AgentHolder", "CheckpointError", "SHIPPED_LEVELS", "checkpoint_dir", "default_checkpoint"]

#: Heights with a shipped solo checkpoint.
SHIPPED_LEVELS = range(3, 19)
#: Heights ``jenga-viz train`` trains a solo agent for.
TRAINABLE_LEVELS = range(3, 31)
#: The starting heights the shipped versus agent plays (trained on 6 to 18).
VERSUS_LEVELS = range(2, 19)


def checkpoint_dir() -> Path:
    """Where the shipped checkpoints are looked for: ``$JENGA_VIZ_CHECKPOINTS``, else the shipped
    ``checkpoints/`` (in the installed wheel, or the checkout's)."""
    env = os.environ.get("JENGA_VIZ_CHECKPOINTS")
    return Path(env) if env else shipped_dir("checkpoints")


def default_checkpoint(levels: int | None = None, kind: str = "solo", physics: str = "rules") -> Path:
    """The shipped checkpoint: ``dqn-levels-NN.safetensors`` for a solo height (``physics="pybullet"``:
    ``dqn-pybullet-levels-NN.safetensors``, trained or fine-tuned on pybullet; it may not exist), ``versus.safetensors``."""
    if physics not in ("rules", "pybullet"):
        raise ValueError(f"physics must be 'rules' or 'pybullet', got {physics!r}")
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if levels is not None and (isinstance(levels, bool) or not isinstance(levels, (int, np.integer))):
        raise ValueError(f"levels must be a whole number, got {levels!r}")
    if kind == "versus":
        if levels is not None and int(levels) not in VERSUS_LEVELS:
            raise ValueError(f"levels {levels} is outside what the versus agent plays: choose "
                             f"{VERSUS_LEVELS.start} to {VERSUS_LEVELS.stop - 1} (trained on 6 to 18)")
        return checkpoint_dir() / "versus.safetensors"
    if levels is None or int(levels) not in SHIPPED_LEVELS:
        # Suggest training only where `train` would accept the height (solo: 3 to 30).
        hint = (f"; train one with jenga-viz train --levels {levels}"
                if levels is not None and int(levels) in TRAINABLE_LEVELS else "")
        raise ValueError(f"no shipped agent for {levels} levels: shipped agents cover "
                         f"{SHIPPED_LEVELS.start} to {SHIPPED_LEVELS.stop - 1}{hint}")
    prefix = "dqn-pybullet-levels" if physics == "pybullet" else "dqn-levels"
    return checkpoint_dir() / f"{prefix}-{int(levels):02d}.safetensors"


class Agent:
    """A trained Q-network (solo or versus). Thread-safe for concurrent reads."""

    def __init__(self, net: QNetwork, metadata: dict[str, Any] | None = None, path: Path | None = None) -> None:
        self.net = net.eval()
        self._metadata = dict(metadata or {})
        self.path = path
        self.kind: str = self._metadata.get("kind") or ("versus" if net.cfg.head == "shared" else "solo")
        self.h_max = net.cfg.h_max
        self.levels = net.cfg.levels

    @classmethod
    def load(cls, path: str | os.PathLike | None = None, levels: int | None = None,
             kind: str | None = None) -> "Agent":
        """Load a checkpoint (``path`` None: the shipped one for ``levels`` and ``kind``); a
        ``CheckpointError`` (a ``ValueError``) says what is wrong with it."""
        if path is None:
            path = default_checkpoint(levels, kind or "solo")
        net, meta = load_checkpoint(path, kind=kind, levels=levels)
        return cls(net, meta, Path(path))

    @property
    def metadata(self) -> dict[str, Any]:
        """format_version, kind, levels, heights, h_max, encodings, options, step, games, validation_score, ..."""
        return dict(self._metadata)

    def plays(self, tower: Tower) -> str | None:
        """Why this agent cannot play ``tower`` to its end (its board is too small), or None."""
        if not isinstance(tower, Tower):
            return f"the agent reads a Tower, got {type(tower).__name__}"
        need = tower.max_levels
        if need <= self.h_max:
            return None
        if self.kind == "versus":
            return (f"a tower of {tower.block_count} blocks may grow past the agent's {self.h_max}-row board: "
                    f"this versus agent plays at most {self.levels} starting levels")
        return (f"this agent was trained for {self.levels} levels (board of {self.h_max} rows); tower "
                f"{tower.layout()!r} needs {need}: load the agent for {tower.initial_levels} levels")

    @torch.inference_mode()
    def q_batch(self, towers: Sequence[Tower]) -> tuple[np.ndarray, np.ndarray]:
        """``(Q (n, 3 h_max), legal masks (n, 3 h_max))`` for many towers (the masks are the rules')."""
        for t in towers:
            why = self.plays(t)
            if why is not None:
                raise ValueError(why)
        patterns, masks = towers_to_arrays(towers, self.h_max)
        return network_q_values(self.net, patterns, masks).numpy(), masks

    def q_values(self, tower: Tower) -> dict[Move, float]:
        """The Q-value of every legal move (toppling ones included); empty when none is legal."""
        q, mask = self.q_batch([tower])
        return {move_from_action(int(a), self.h_max): float(q[0, a]) for a in np.flatnonzero(mask[0])}

    def ranked_moves(self, tower: Tower) -> list[tuple[Move, float]]:
        """The legal moves with their Q-values, best first (ties: in flat action order)."""
        q, mask = self.q_batch([tower])
        legal = np.flatnonzero(mask[0])
        order = legal[np.argsort(-q[0, legal], kind="stable")]
        return [(move_from_action(int(a), self.h_max), float(q[0, a])) for a in order]

    def q_grid(self, tower: Tower) -> np.ndarray:
        """``(height, 3)`` float array of Q-values by ``[level, slot]``, NaN where the move is not legal."""
        grid = np.full((tower.height, 3), np.nan)
        for (level, slot), v in self.q_values(tower).items():
            grid[level, slot] = v
        return grid

    def best_moves(self, towers: Sequence[Tower]) -> list[Move | None]:
        """The greedy move of each tower (None where it has no legal move)."""
        if not towers:
            return []
        q, mask = self.q_batch(towers)
        best = np.where(mask, q, MASK_VALUE).argmax(axis=1)
        return [move_from_action(int(a), self.h_max) if mask[i].any() else None for i, a in enumerate(best)]

    def best_move(self, tower: Tower) -> Move:
        """The legal move with the highest Q-value; ``ValueError`` when the tower has no legal move."""
        move = self.best_moves([tower])[0]
        if move is None:
            raise ValueError(f"no legal move in {tower}: the game is over")
        return move

    def analyse(self, tower: Tower) -> tuple[dict[Move, float], Move | None]:
        """Q-values of the legal moves and the greedy move (None if none), from one forward pass."""
        ranked = self.ranked_moves(tower)
        return dict(ranked), (ranked[0][0] if ranked else None)

    def __repr__(self) -> str:
        m = self._metadata
        return (f"Agent(kind={self.kind!r}, levels={self.levels}, step={m.get('step')}, "
                f"validation_score={m.get('validation_score')}, path={str(self.path) if self.path else None!r})")


class AgentHolder:
    """The current agent, swappable from any thread.

    ``get()`` returns the agent in place at that moment; a caller keeps using it even if
    another thread ``swap``s in a new one meanwhile (agents are immutable once loaded, so
    the old one stays valid until its last user drops it).
    """

    def __init__(self, agent: Agent | None = None) -> None:
        self._lock = threading.Lock()
        self._agent = agent
        self.version = 0

    def get(self) -> Agent | None:
        with self._lock:
            return self._agent

    def swap(self, agent: Agent | None) -> Agent | None:
        """Put ``agent`` in place; returns the previous one."""
        if agent is not None and not isinstance(agent, Agent):
            raise ValueError(f"AgentHolder holds Agent objects, got {type(agent).__name__}")
        with self._lock:
            old, self._agent = self._agent, agent
            self.version += 1
            return old

    def load(self, path: str | os.PathLike, levels: int | None = None) -> Agent:
        """Load ``path`` and swap it in; on any error the current agent stays and the error is raised."""
        agent = Agent.load(path, levels=levels)
        self.swap(agent)
        return agent
