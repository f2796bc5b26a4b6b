"""The agent as the web app (and ``eval``) sees it: position in, Q-values and a move out.

* :meth:`Agent.load` reads a checkpoint (refusing a damaged or mismatched one with
  :class:`~jenga_viz.agent.checkpoint.CheckpointError`);
* :meth:`Agent.q_values` gives the Q-value of every legal move of a :class:`Tower`,
  :meth:`Agent.best_move` the greedy one (never an illegal move);
* :func:`default_checkpoint` names the shipped checkpoint for a height;
* :class:`AgentHolder` lets one thread swap in a newer agent while others keep using
  the one they already got (an :class:`Agent` is never mutated after loading);
* :class:`Trainer` (re-exported from :mod:`jenga_viz.agent.dqn`) trains in a thread.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch

from jenga_viz.agent.checkpoint import CheckpointError, load_checkpoint
from jenga_viz.agent.dqn import NEG, DQNConfig, Trainer, make_config
from jenga_viz.agent.network import QNetwork
from jenga_viz.tower import Move, Tower, move_from_action

__all__ = ["Agent", "AgentHolder", "CheckpointError", "CHECKPOINT_DIR", "SHIPPED_LEVELS", "default_checkpoint",
           "Trainer", "DQNConfig", "make_config"]

#: Where the shipped checkpoints live (the repository's ``checkpoints/`` folder).
CHECKPOINT_DIR = Path(os.environ.get("JENGA_VIZ_CHECKPOINTS", Path(__file__).resolve().parents[2] / "checkpoints"))
#: Heights with a shipped checkpoint.
SHIPPED_LEVELS = range(3, 19)


def default_checkpoint(levels: int) -> Path:
    """The shipped checkpoint for ``levels`` starting levels (``checkpoints/dqn-levels-NN.safetensors``)."""
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)):
        raise ValueError(f"levels must be a whole number, got {levels!r}")
    if int(levels) not in SHIPPED_LEVELS:
        raise ValueError(f"no shipped agent for {levels} levels: shipped agents cover "
                         f"{SHIPPED_LEVELS.start} to {SHIPPED_LEVELS.stop - 1}; train one with "
                         f"jenga-viz train --levels {levels}")
    return CHECKPOINT_DIR / f"dqn-levels-{int(levels):02d}.safetensors"


class Agent:
    """A trained Q-network for one tower height. Thread-safe for concurrent reads."""

    def __init__(self, net: QNetwork, metadata: dict[str, Any], path: Path | None = None) -> None:
        self.net = net.eval()
        self._metadata = metadata
        self.path = path
        self.h_max = net.cfg.h_max
        self.levels = net.cfg.levels

    @classmethod
    def load(cls, path: str | os.PathLike, levels: int | None = None) -> "Agent":
        """Load a checkpoint; ``CheckpointError`` (a ``ValueError``) says what is wrong with it."""
        net, meta = load_checkpoint(path, levels=levels)
        return cls(net, meta, Path(path))

    @classmethod
    def default(cls, levels: int) -> "Agent":
        """The shipped agent for ``levels``."""
        return cls.load(default_checkpoint(levels), levels=levels)

    @property
    def metadata(self) -> dict[str, Any]:
        """format_version, levels, h_max, encodings, options, step, episode, validation_score, ..."""
        return dict(self._metadata)

    def _check(self, tower: Tower) -> None:
        if not isinstance(tower, Tower):
            raise ValueError(f"the agent reads a Tower, got {type(tower).__name__}")
        # Every move adds a level on top of a full one at most every two blocks.
        need = max(tower.height, tower.block_count - 2)
        if need > self.h_max:
            raise ValueError(f"this agent was trained for {self.levels} levels (board of {self.h_max} rows); "
                             f"tower {tower.layout()!r} needs {need}: load the agent for {tower.initial_levels} levels")

    def _encode(self, tower: Tower) -> tuple[np.ndarray, np.ndarray]:
        pats = np.zeros((1, self.h_max), dtype=np.uint8)
        pats[0, : tower.height] = tower.levels
        return pats, tower.action_mask(self.h_max)

    @torch.inference_mode()
    def _q(self, tower: Tower) -> tuple[np.ndarray, np.ndarray]:
        self._check(tower)
        pats, mask = self._encode(tower)
        return self.net.q_patterns(pats)[0].numpy(), mask

    def q_values(self, tower: Tower) -> dict[Move, float]:
        """The Q-value of every legal move (toppling ones included); empty when none is legal."""
        q, mask = self._q(tower)
        return {move_from_action(a, self.h_max): float(q[a]) for a in np.flatnonzero(mask)}

    def q_grid(self, tower: Tower) -> np.ndarray:
        """``(height, 3)`` float array of Q-values by ``[level, slot]``, NaN where the move is not legal."""
        q, mask = self._q(tower)
        grid = np.full((tower.height, 3), np.nan)
        for a in np.flatnonzero(mask):
            level, slot = move_from_action(a, self.h_max)
            grid[level, slot] = q[a]
        return grid

    def best_move(self, tower: Tower) -> Move:
        """The legal move with the highest Q-value; ``ValueError`` when the tower has no legal move."""
        q, mask = self._q(tower)
        if not mask.any():
            raise ValueError(f"no legal move in {tower}: the game is over")
        return move_from_action(int(np.where(mask, q, NEG).argmax()), self.h_max)

    def analyse(self, tower: Tower) -> tuple[dict[Move, float], Move | None]:
        """Q-values of the legal moves and the greedy move (None if none), from one forward pass."""
        q, mask = self._q(tower)
        values = {move_from_action(a, self.h_max): float(q[a]) for a in np.flatnonzero(mask)}
        best = move_from_action(int(np.where(mask, q, NEG).argmax()), self.h_max) if mask.any() else None
        return values, best

    def __repr__(self) -> str:
        m = self._metadata
        return (f"Agent(levels={self.levels}, step={m.get('step')}, validation_score={m.get('validation_score')}, "
                f"path={str(self.path) if self.path else None!r})")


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
