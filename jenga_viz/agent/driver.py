"""One game driver: a policy against a world, one callback per move.

Every single game the project plays from a position -- validation on pybullet, ``eval``,
versus matches on pybullet, SARSA's greedy game, the page's Watch -- is played by
:func:`play_game`, so "moves that stood", stuck, abandoned, tapped and overruled are
counted here and nowhere else. (Batched validation on the rules engine, many towers in one
numpy step, is :func:`~jenga_viz.agent.validate.greedy_games`.)

* A **world** says where the game stands (``tower``) and plays a move (``play``): the rules
  (:class:`RulesWorld`) or a pybullet tower with an extraction (:class:`PhysicsWorld`). It
  never decides what is legal.
* A **policy** picks the move for a position, given the moves already tried there (a careful
  push that stopped leaves the position unchanged, so the policy tries another):
  :func:`greedy` (an agent's best move), :func:`checked` (the physics-checked agent),
  or any callable returning a :class:`Choice`.
* The **rules end the game**: a solo game when the tower falls or no safe move is left; a
  versus game where :func:`~jenga_viz.tower.versus_outcome` says it is over.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Literal, Protocol

from jenga_viz.tower import Move, Tower, versus_outcome

if TYPE_CHECKING:
    from jenga_viz.agent.checked import Previews, RatesMoves
    from jenga_viz.physics import PhysicsTower

__all__ = ["Played", "World", "RulesWorld", "PhysicsWorld", "Choice", "Policy", "greedy", "checked",
           "GameRecord", "play_game"]


@dataclass(frozen=True)
class Played:
    """What one move did: the position after it (unchanged when ``abandoned``) and the verdict."""

    tower: Tower
    collapsed: bool
    #: A careful push stopped: the block is back in its slot, the position is unchanged.
    abandoned: bool = False
    #: A feel move whose push stopped, so the block was tapped out.
    tapped: bool = False
    #: The largest displacement of another block by the move (pybullet).
    max_displacement_mm: float = 0.0
    #: The world's own record of the move (pybullet: its ``ExtractResult``).
    detail: Any = None


class World(Protocol):
    """Where a game is played; it plays the moves the rules allow and says whether the tower stood."""

    @property
    def tower(self) -> Tower: ...

    def play(self, move: Move) -> Played: ...


class RulesWorld:
    """The rules engine: ``Tower.play`` decides everything."""

    def __init__(self, tower: Tower) -> None:
        self._tower = tower

    @property
    def tower(self) -> Tower:
        return self._tower

    def play(self, move: Move) -> Played:
        self._tower = self._tower.play(move)
        return Played(self._tower, self._tower.collapsed)


class PhysicsWorld:
    """A pybullet tower: the rules say what is legal, the physics whether the tower stood.

    ``mode`` and ``careful`` are :meth:`~jenga_viz.physics.PhysicsTower.extract`'s.
    """

    def __init__(self, physics: "PhysicsTower", mode: str = "teleport", careful: bool = False) -> None:
        self.physics, self.mode, self.careful = physics, mode, careful

    @property
    def tower(self) -> Tower:
        return self.physics.tower

    def play(self, move: Move) -> Played:
        res = self.physics.extract(move, mode=self.mode, careful=self.careful)  # type: ignore[arg-type]
        after = self.physics.tower
        return Played(after, bool(res.collapsed or after.collapsed), bool(res.abandoned and not res.collapsed),
                      bool(res.tapped), float(res.max_displacement_mm), res)


@dataclass(frozen=True)
class Choice:
    """A policy's answer: the move to try (None: nothing left to try, the player is stuck) and
    whether a check overruled its first choice."""

    move: Move | None
    overruled: bool = False


#: ``policy(position, moves tried and stopped in this position) -> Choice``.
Policy = Callable[[Tower, frozenset[Move]], Choice]


def greedy(agent: "RatesMoves") -> Policy:
    """The agent's highest-rated legal move that has not been tried here (ties: flat action order)."""

    def choose(tower: Tower, tried: frozenset[Move]) -> Choice:
        q = agent.q_values(tower)
        ranked = [m for m, _ in sorted(q.items(), key=lambda kv: -kv[1]) if m not in tried]
        return Choice(ranked[0] if ranked else None)

    return choose


def checked(agent: "RatesMoves", previews: "Previews") -> Policy:
    """The physics-checked agent (:func:`~jenga_viz.agent.checked.checked_move`): its best move whose
    preview stands; when none does, a push that would only stop; stuck when only toppling moves, or
    none it has not tried, are left."""
    from jenga_viz.agent.checked import checked_move

    def choose(tower: Tower, tried: frozenset[Move]) -> Choice:
        if tried.issuperset(tower.legal_moves()):  # every push it could try has stopped: stuck
            return Choice(None)
        choice = checked_move(agent, previews, exclude=tried)
        return Choice(None) if choice.exhausted else Choice(choice.move, choice.overruled)

    return choose


@dataclass
class GameRecord:
    """How a game went, counted in one place."""

    #: Moves after which the tower stood.
    moves: int = 0
    collapsed: bool = False
    #: The player to move had nothing left to try (every remaining push stopped, or topples).
    stuck: bool = False
    #: ``stop()`` ended the game before the rules did.
    stopped: bool = False
    #: Careful pushes that stopped, feel moves that were tapped out, first choices overruled.
    abandoned: int = 0
    tapped: int = 0
    overruled: int = 0
    max_displacement_mm: float = 0.0
    #: Versus: the player who made the last move lost it (:func:`~jenga_viz.tower.versus_outcome`).
    mover_lost: bool = False
    #: The position the game ended in.
    tower: Tower | None = None
    history: list[Move] = field(default_factory=list)


#: ``on_move(move, played, record)``, after the record has counted the move.
OnMove = Callable[[Move, Played, GameRecord], None]


def play_game(world: World, policy: Policy | Callable[[int], Policy], game: Literal["solo", "versus"] = "solo",
              on_move: OnMove | None = None, stop: Callable[[], bool] | None = None) -> GameRecord:
    """Play ``world`` out with ``policy`` and return its :class:`GameRecord`.

    Solo: the game ends when the tower falls or no safe move is left. Versus: ``policy`` is
    ``policy_of(player)`` (player 0 moves first) and the game ends where
    :func:`~jenga_viz.tower.versus_outcome` says; ``record.mover_lost`` and the parity of
    ``record.moves`` (plus the toppling move, if any) say who won. A careful push that stops
    is counted in ``abandoned`` and the same player tries another move; when its policy has
    none left, the game ends ``stuck``. ``stop()``, asked before every move, ends it early.
    """
    record = GameRecord(tower=world.tower)
    tried: set[Move] = set()
    while True:
        tower = world.tower
        if game == "solo" and (tower.collapsed or not tower.has_safe_move()):
            break
        if stop is not None and stop():
            record.stopped = True
            break
        choose = policy(record.moves % 2) if game == "versus" else policy  # type: ignore[call-arg]
        choice = choose(tower, frozenset(tried))  # type: ignore[operator]
        if choice.move is None:
            record.stuck = True
            break
        record.overruled += choice.overruled
        played = world.play(choice.move)
        record.tapped += played.tapped
        record.max_displacement_mm = max(record.max_displacement_mm, played.max_displacement_mm)
        if played.abandoned:
            record.abandoned += 1
            tried.add(choice.move)
        else:
            tried.clear()
            record.history.append(choice.move)
            record.collapsed = played.collapsed
            record.moves += not played.collapsed
        record.tower = played.tower
        if on_move is not None:
            on_move(choice.move, played, record)
        if played.abandoned:
            continue
        if game == "versus":
            verdict = versus_outcome(played.tower, fell=played.collapsed)
            if verdict.over:
                record.mover_lost = verdict.mover_lost
                break
        elif played.collapsed:
            break
    return record
