"""Who chooses moves besides the person: the DQN agents, a random player, the solver.

The app knows nothing of how the agents were trained: it loads checkpoints through
``jenga_viz.agent.api.Agent`` (both kinds: solo and versus) and asks for Q-values and
greedy moves. When no trained agent is available, the "agent" is a random legal-move
player and every label in the page says so; it never shows Q-values it does not have.

With the background trainer the page keeps the *best* validated agent so far (shipped
or trained: a trainer checkpoint replaces it only when its validation score is higher,
or equal and validated on pybullet where the best was not) and shows the trainer's
*latest* checkpoint beside it; a tab can choose to play the latest.

In a pybullet game the shipped agent is the one trained on pybullet
(``dqn-pybullet-levels-NN``) where one is shipped, else the rules agent; every label
says which it is.
"""

from __future__ import annotations

import random
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import AbstractSet, Any

from jenga_viz.tower import Move, Tower

STRENGTHS = ("random", "DQN", "perfect")


@dataclass(frozen=True)
class AgentInfo:
    """An agent the page uses, and how to describe it."""

    agent: Any | None           #: a ``jenga_viz.agent.api.Agent``, or None for the random fallback
    label: str                  #: one line for the page
    metadata: dict = field(default_factory=dict)
    version: int = 0            #: bumps on every swap, so tabs can tell a new checkpoint arrived

    @property
    def is_fallback(self) -> bool:
        return self.agent is None

    @property
    def score(self) -> float | None:
        """The validation score its checkpoint records (None: none recorded)."""
        v = self.metadata.get("validation_score")
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def load_agent(path: str | Path, levels: int | None = None, kind: str | None = "solo") -> Any:
    """Load a checkpoint (for ``levels`` levels, if given); ``ValueError`` (the agent
    module's ``CheckpointError``) saying what is wrong. Loading runs no code (safetensors)."""
    from jenga_viz.agent.api import Agent  # torch is imported only when an agent is needed

    return Agent.load(Path(path), levels=levels, kind=kind)


def describe(agent: Any, source: str) -> str:
    """One line for the page: where the agent comes from, how it was trained, and how well it
    plays from random positions of its height (checked by the solver), from its checkpoint's metadata."""
    md = getattr(agent, "metadata", {}) or {}
    parts = [f"DQN from {source}"]
    trained, validated = md.get("trained_on"), md.get("validated_on")
    if trained:
        init = md.get("init")
        if init == "none":
            how = f"trained on {trained} from scratch"
        elif isinstance(init, dict) or md.get("fine_tuned_from"):
            how = f"fine-tuned on {trained}"
        else:
            how = f"trained on {trained}"
        parts.append(how + (f", validated on {validated}" if validated else ""))
    if md.get("step") is not None:
        parts.append(f"{md['step']:,} moves" if md.get("init") == "none" else f"step {md['step']}")
    if md.get("validation_score") is not None:
        parts.append(f"validation {md['validation_score']}")
    parts.extend(filter(None, [random_starts_line(md)]))
    return ", ".join(parts)


def random_starts_line(md: dict) -> str | None:
    """How the agent does from random positions of its height: the shipped evaluation (``eval
    --start random``) where its checkpoint records one, else its last validation's."""
    rs = md.get("random_starts")
    if isinstance(rs, dict) and isinstance(rs.get("optimal_share"), (int, float)):
        return (f"optimal from {100 * rs['optimal_share']:.1f} % of {rs.get('positions')} random positions "
                f"(checked by the solver)")
    share = (md.get("validation_details") or {}).get("random_optimal_share")
    if isinstance(share, (int, float)):
        return f"optimal from {100 * share:.1f} % of its random validation positions (checked by the solver)"
    return None


def _info(agent: Any, source: str, version: int) -> AgentInfo:
    return AgentInfo(agent, describe(agent, source), dict(getattr(agent, "metadata", {}) or {}), version)


class AgentSlot:
    """The agents all tabs share; swapped whole, under a lock, when a checkpoint lands.

    * the *best* solo agent (:meth:`get`): ``--checkpoint``, else the shipped one for
      ``--levels``, replaced by a trainer checkpoint only when it validates better;
    * the trainer's *latest* checkpoint (:meth:`latest`), shown beside it and played by
      tabs that choose "latest";
    * per other height, the shipped solo agent (loaded on first use);
    * the versus agent (:meth:`versus`, the shipped ``versus.safetensors``, loaded on first use).
    """

    FALLBACK_LABEL = "No trained agent loaded: the agent plays random legal moves (fallback)"

    def __init__(self, use_shipped: bool = True) -> None:
        self._lock = threading.Lock()
        self._info = AgentInfo(None, self.FALLBACK_LABEL)
        #: The best agent is the shipped default (not --checkpoint, not a trainer's).
        self._best_is_shipped = False
        self._latest: AgentInfo | None = None
        self._shipped: dict[tuple[int, str], AgentInfo | None] = {}
        self._use_shipped = use_shipped
        self._versus: tuple[AgentInfo | None, str] | None = None

    def get(self) -> AgentInfo:
        """The best agent."""
        with self._lock:
            return self._info

    def latest(self) -> AgentInfo | None:
        """The trainer's latest checkpoint (None before the first)."""
        with self._lock:
            return self._latest

    def for_levels(self, levels: int, choice: str = "best", physics: bool = False) -> AgentInfo:
        """The agent for a game that started with ``levels`` levels (``choice``: best or latest).

        ``physics``: the game is a pybullet one, so the shipped pybullet agent for ``levels``
        plays where one is shipped, unless the best agent came from ``--checkpoint`` or the trainer.
        """
        latest = self.latest()
        if choice == "latest" and latest is not None and latest.metadata.get("levels") == levels:
            return latest
        primary = self.get()
        with self._lock:
            shipped_best = self._best_is_shipped
        if physics and (shipped_best or primary.agent is None or primary.metadata.get("levels") != levels):
            shipped = self._shipped_agent(levels, "pybullet")
            if shipped is not None:
                return shipped
        if primary.agent is not None and primary.metadata.get("levels") == levels:
            return primary
        shipped = self._shipped_agent(levels, "rules")
        return shipped if shipped is not None else primary

    def _shipped_agent(self, levels: int, world: str) -> AgentInfo | None:
        """The shipped agent for ``levels`` trained on ``world`` (loaded on first use), or None."""
        with self._lock:
            key = (levels, world)
            if key not in self._shipped:
                self._shipped[key] = None
                path = default_checkpoint(levels, world) if self._use_shipped else None
                if path is not None:
                    try:
                        self._shipped[key] = _info(load_agent(path, levels), f"shipped {path.name}", 0)
                    except ValueError:
                        pass  # a damaged shipped file: fall back to the primary agent
            return self._shipped[key]

    def swap(self, agent: Any, source: str, shipped: bool = False) -> AgentInfo:
        """Put ``agent`` in place as the best one (``shipped``: it is the shipped default)."""
        with self._lock:
            self._info = _info(agent, source, self._info.version + 1)
            self._best_is_shipped = shipped
            return self._info

    def load(self, path: str | Path, source: str | None = None, levels: int | None = None,
             shipped: bool = False) -> AgentInfo:
        """Load and swap in ``path`` as the best agent; on failure keep the current one and raise ``ValueError``."""
        agent = load_agent(path, levels)
        return self.swap(agent, source or Path(path).name, shipped)

    def offer(self, path: str | Path, source: str, levels: int | None = None) -> tuple[AgentInfo, bool]:
        """A trainer checkpoint: it becomes the latest, and the best too when it validates better
        than the best so far (or there is none). Returns ``(latest, became_best)``; on failure
        nothing changes and ``ValueError`` says why."""
        agent = load_agent(path, levels)
        height = (getattr(agent, "metadata", {}) or {}).get("levels")
        # Another height's scores do not compare with the best's: there the rival is that height's
        # shipped agent, and only a shipped best gives way (a --checkpoint or trained best stays).
        shipped_there = self._shipped_agent(height, "rules") if isinstance(height, int) else None
        with self._lock:
            version = max(self._info.version, self._latest.version if self._latest else 0) + 1
            self._latest = _info(agent, source, version)
            best, new = self._info, self._latest
            if best.agent is not None and best.metadata.get("levels") != height:
                if not self._best_is_shipped:
                    return self._latest, False
                best = shipped_there or AgentInfo(None, self.FALLBACK_LABEL)
            # Equal scores: one validated on pybullet beats one that was not (it was judged in the world shown).
            physical = (new.metadata.get("validated_on") == "pybullet"
                        and best.metadata.get("validated_on") != "pybullet")
            better = best.agent is None or (new.score is not None and (
                best.score is None or new.score > best.score or (physical and new.score == best.score)))
            if better:
                self._info = _info(agent, source, version)
                self._best_is_shipped = False
            return self._latest, better

    def versus(self) -> tuple[AgentInfo | None, str]:
        """The two-player agent, or None and why it could not be loaded."""
        with self._lock:
            if self._versus is None:
                try:
                    agent = load_agent(versus_checkpoint(), kind="versus")
                    self._versus = (_info(agent, "shipped versus.safetensors", 0), "")
                except (ValueError, OSError) as exc:
                    self._versus = (None, f"no versus agent could be loaded ({exc})")
            return self._versus


def default_checkpoint(levels: int, world: str = "rules") -> Path | None:
    """The shipped solo checkpoint for ``levels`` (``world``: trained on the rules, or trained
    on pybullet), if the agent module has one on disk."""
    from jenga_viz.agent.api import default_checkpoint as dc

    try:
        path = Path(dc(levels, physics=world))
    except (ValueError, OSError):
        return None
    return path if path.exists() else None


def versus_checkpoint() -> Path:
    """The shipped versus checkpoint's path."""
    from jenga_viz.agent.api import default_checkpoint as dc

    return Path(dc(kind="versus"))


def q_values(info: AgentInfo, tower: Tower) -> tuple[dict[Move, float] | None, str]:
    """The agent's Q-values for ``tower``'s legal moves, or ``None`` and why not."""
    if info.agent is None:
        return None, "no trained agent is loaded, so there are no Q-values to show"
    try:
        q = info.agent.q_values(tower)
    except ValueError as exc:
        return None, f"the agent cannot rate this position: {exc}"
    return {(int(k[0]), int(k[1])): float(v) for k, v in q.items()}, ""


#: Moves a player will not try again in this position (careful pushes that stopped at a tight block).
Tried = AbstractSet[Move]


def random_move(tower: Tower, rng: random.Random, exclude: Tried = frozenset()) -> Move | None:
    """A random legal move not in ``exclude`` (None when there is none)."""
    moves = [m for m in tower.legal_moves() if m not in exclude]
    return rng.choice(moves) if moves else None


def agent_move(info: AgentInfo, tower: Tower, rng: random.Random,
               exclude: Tried = frozenset()) -> tuple[Move | None, str]:
    """The agent's greedy move not in ``exclude`` (random legal move for the fallback) and who chose it."""
    if info.agent is None:
        return random_move(tower, rng, exclude), "random (no trained agent)"
    try:
        ranked = [m for m, _ in info.agent.ranked_moves(tower) if m not in exclude]
    except ValueError as exc:
        return random_move(tower, rng, exclude), f"random (the agent cannot play this position: {exc})"
    return ((int(ranked[0][0]), int(ranked[0][1])) if ranked else None), "DQN"


def solver_analysis(tower: Tower) -> tuple[Any | None, str]:
    """``jenga_viz.solver.analyse(tower)``, or ``None`` and why not."""
    from jenga_viz.solver import analyse

    try:
        return analyse(tower), ""
    except ValueError as exc:
        return None, f"the solver cannot analyse this position: {exc}"


def optimum(tower: Tower) -> int | None:
    """Most moves that can still be made from ``tower`` without toppling (the solver's answer)."""
    a, _ = solver_analysis(tower)
    return None if a is None else int(a.max_moves)


def perfect_move(tower: Tower, rng: random.Random, exclude: Tried = frozenset()) -> tuple[Move | None, str]:
    """The solver's move for a two-player game, not in ``exclude``: a winning move, else the longest safe one."""
    a, why = solver_analysis(tower)
    if a is None:
        return random_move(tower, rng, exclude), f"random ({why})"
    for pool in (a.winning_moves, a.longest_moves, a.safe_moves):
        left = [tuple(m) for m in pool if tuple(m) not in exclude]
        if left:
            return left[0], "perfect (solver)"
    return random_move(tower, rng, exclude), "perfect (solver: only toppling moves are left)"


def versus_dqn_move(versus: tuple[AgentInfo | None, str], info: AgentInfo, tower: Tower,
                    rng: random.Random, exclude: Tried = frozenset()) -> tuple[Move | None, str]:
    """The self-play versus agent's greedy move not in ``exclude`` (``versus``: :meth:`AgentSlot.versus`);
    the single-player agent where it cannot play."""
    agent_info, why = versus
    if agent_info is not None:
        move, who = agent_move(agent_info, tower, rng, exclude)
        if who == "DQN":
            return move, "versus DQN"
        why = who
    move, who = agent_move(info, tower, rng, exclude)
    return move, f"{who}; {why}"


def opponent_move(strength: str, info: AgentInfo, tower: Tower, rng: random.Random,
                  versus: tuple[AgentInfo | None, str] | None = None,
                  exclude: Tried = frozenset()) -> tuple[Move | None, str]:
    """A Versus opponent's move at ``strength`` (``random``, ``DQN`` or ``perfect``), not in ``exclude``.

    ``DQN`` is the self-play versus agent when ``versus`` is given, else the single-player one."""
    if strength == "random":
        return random_move(tower, rng, exclude), "random"
    if strength == "perfect":
        return perfect_move(tower, rng, exclude)
    if strength == "DQN":
        if versus is not None:
            return versus_dqn_move(versus, info, tower, rng, exclude)
        return agent_move(info, tower, rng, exclude)
    raise ValueError(f"unknown strength {strength!r}: choose one of {', '.join(STRENGTHS)}")


def value_kept_note(before: Tower, after: Tower) -> str:
    """By the solver (rules view): did the move from ``before`` keep a winning position?"""
    if after.collapsed:
        return "By the rules, this move toppled the tower."
    try:
        from jenga_viz.solver import mover_wins
        was_winning = mover_wins(before)
        kept = not mover_wins(after)
    except ValueError:
        return ""
    if was_winning:
        return ("By the solver, the agent kept its winning position." if kept
                else "By the solver, the agent gave away a winning position.")
    return "By the solver, the agent was in a losing position: perfect play beats it from here."


def agent_panel_text(info: AgentInfo, latest: AgentInfo | None, training: bool) -> str:
    """The Agent folder's text: the agent that plays (``info``) and, when the server trains, the
    trainer's ``latest`` checkpoint beside it."""
    text = f"**Agent:** {info.label}"
    if info.metadata:
        md = info.metadata
        text += f"\n\nversion {info.version} · levels {md.get('levels', '?')} · step {md.get('step', '?')}" \
                f" · validation score {md.get('validation_score', '?')}"
    if training:
        if latest is None:
            text += "\n\nLatest trainer checkpoint: none yet"
        else:
            md = latest.metadata
            text += (f"\n\nLatest trainer checkpoint: step {md.get('step', '?')} · validation score "
                     f"{md.get('validation_score', '?')}"
                     + (" (playing it)" if info is latest else " (not playing: the agent above plays)"))
    return text
