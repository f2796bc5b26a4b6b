"""Gymnasium and PettingZoo environments over the rules engine :class:`~jenga_viz.tower.Tower`.

* :class:`JengaEnv` (id ``jenga_viz/Jenga-v0``): the seed's single-player game, build the
  tallest tower you can; optionally played out in pybullet.
* :func:`versus_env`: the two-player game as a PettingZoo AEC environment.

Both take every rule from :class:`Tower`; :class:`_Game` below is the one place that turns
a flat action into a move, keeps the board and mask in step, and decides what an illegal
action does (pgx style: the game logic apart from the wrappers).
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

from jenga_viz.extraction import Extraction
from jenga_viz.registration import ENV_ID, register
from jenga_viz.tower import (
    SLOT_BITS,
    SOLO_GOES_ON,
    STABILITY_MODELS,
    Move,
    SoloOutcome,
    Tower,
    direction_channel,
    h_max_for,
    move_from_action,
    pattern_to_digits,
    reward as seed_reward,
    reward_config,
    solo_outcome,
    versus_illegal,
    versus_outcome,
)

OBSERVATIONS: tuple[str, ...] = ("occupancy", "direction")
PHYSICS: tuple[str, ...] = ("rules", "pybullet")

#: pattern -> the board row it draws (digit ``s`` is slot ``s``), as bytes.
_ROW_BYTES = [bytes(row) for row in SLOT_BITS]
_EMPTY_ROW = bytes(3)


def register_envs() -> None:
    """Register ``jenga_viz/Jenga-v0`` with Gymnasium (idempotent; ``import jenga_viz`` already
    sees to it whatever the import order, :mod:`jenga_viz.registration`)."""
    register(gymnasium)


register_envs()  # gymnasium is loaded now: the registration is certain, whatever came first


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}: choose one of {', '.join(choices)}")
    return value



def _check_options(options: object) -> dict[str, Any]:
    """``reset``'s options: None or a dict (anything else is a ValueError, before anything changes)."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict such as {{'layout': '111 111 010'}} or None, "
                         f"got {type(options).__name__}")
    return options

#: What one action did to a :class:`_Game`: why it was not a legal move (None when it was: then the
#: board changed), and the rules' solo verdict (an illegal action scores as a fall, for its reason).
Step = tuple[str | None, SoloOutcome]
_STOOD: Step = (None, SOLO_GOES_ON)


def _illegal(reason: str) -> Step:
    return reason, SoloOutcome(True, True, False, reason)


class _Game:
    """One game position plus its seed encodings, kept in step incrementally.

    Only the two levels a move touches change, so the board (and with it the
    observation) is patched in place rather than rebuilt.
    """

    def __init__(self, levels: int, stability: str, observation: str) -> None:
        if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 2:
            raise ValueError(f"levels must be a whole number >= 2 (a 1-level tower has no move), got {levels!r}")
        self.levels = int(levels)
        self.stability = _check_choice("stability model", stability, STABILITY_MODELS)
        self.observation_kind = _check_choice("observation", observation, OBSERVATIONS)
        self.h_max = h_max_for(self.levels)
        channels = 1 if observation == "occupancy" else 2
        self.obs = np.zeros((channels, self.h_max, 3), dtype=np.uint8)
        if channels == 2:
            self.obs[1] = direction_channel(self.h_max)
        self.board = self.obs[0]  # a view: patching the board patches the observation
        self._cells = memoryview(self.obs).cast("B")  # byte view: channel 0 is the first 3*H_max bytes
        self.mask = np.zeros(3 * self.h_max, dtype=bool)
        self.tower = Tower.initial(self.levels, self.stability)
        self.moves = 0
        self.set_tower(self.tower)

    # A memoryview cannot be pickled or deep-copied: drop it and rebuild it over the copy's array.
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["_cells"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._cells = memoryview(self.obs).cast("B")

    # positions --------------------------------------------------------------------
    def start_tower(self, layout: str | None) -> Tower:
        """The starting tower: a fresh one, or ``layout`` (checked to fit and to be playable)."""
        if layout is None:
            return Tower.initial(self.levels, self.stability)
        tower = Tower.from_layout(layout, self.stability)
        if tower.block_count > 3 * self.levels:
            raise ValueError(f"layout {layout!r} has {tower.block_count} blocks; a {self.levels}-level "
                             f"environment holds at most {3 * self.levels}: pass levels={tower.initial_levels} or more")
        if tower.is_terminal():
            raise ValueError(f"layout {layout!r} is already over: no move keeps it standing")
        return tower

    def set_tower(self, tower: Tower, moves: int = 0) -> None:
        """Jump to ``tower`` (rebuilds board and mask from scratch)."""
        h = self.h_max
        if tower.height > h:
            raise ValueError(f"a tower of {tower.height} levels does not fit a board of H_max={h}")
        self.tower = tower
        self.moves = moves
        rows = b"".join([_ROW_BYTES[p] for p in reversed(tower.levels)])
        self._cells[:3 * h] = _EMPTY_ROW * (h - tower.height) + rows
        self._refresh_mask()

    def _refresh_mask(self) -> None:
        self.mask = self.tower.action_mask(self.h_max)  # the rules say what is legal

    def _patch(self, before: Tower, after: Tower, level: int) -> None:
        # A move changes the pulled level and the top (placing may open a new level).
        # Byte-slice writes through a memoryview cost far less than numpy row assignment.
        end = 3 * self.h_max
        levels = after.levels
        cells = self._cells
        i = end - 3 * level
        cells[i - 3:i] = _ROW_BYTES[levels[level]]
        for k in (before.top, after.top):
            i = end - 3 * k
            cells[i - 3:i] = _ROW_BYTES[levels[k]] if k < len(levels) else _EMPTY_ROW

    # moves ------------------------------------------------------------------------
    def action_of(self, action: Any) -> int | None:
        """``action`` as a flat index of this board, or None when it names none (a whole float counts)."""
        try:
            a = int(action)
        except (TypeError, ValueError):
            return None
        if not 0 <= a < 3 * self.h_max or a != action:
            return None
        return a

    def move_of(self, action: Any) -> Move | None:
        """The ``(level, slot)`` a flat action names, or None when it is outside the board."""
        a = self.action_of(action)
        return None if a is None else move_from_action(a, self.h_max)

    def illegal_reason(self, action: Any) -> str | None:
        """Why ``action`` is not a legal move now, or None if it is."""
        a = self.action_of(action)
        if a is None:
            return f"action {action!r} is not a whole number in 0..{3 * self.h_max - 1}"
        if self.mask[a]:
            return None
        return self.tower.forbidden_reason(move_from_action(a, self.h_max)) or f"action {action} is not legal here"

    def step_rules(self, action: Any) -> Step:
        """Play ``action`` under the rules model."""
        a = self.action_of(action)
        if a is None or not self.mask[a]:
            return _illegal(self.illegal_reason(action) or f"action {action!r} is not legal here")
        move = move_from_action(a, self.h_max)
        before = self.tower
        after = before.play(move)  # the mask said legal, so this validates once and cannot raise
        self.apply(before, after, move[0])
        verdict = solo_outcome(after)
        return _STOOD if verdict is SOLO_GOES_ON else (None, verdict)

    def apply(self, before: Tower, after: Tower, level: int) -> None:
        """Record the move ``before -> after`` that pulled from ``level``."""
        self.tower = after
        self.moves += 1
        self._patch(before, after, level)
        self._refresh_mask()

    def observe(self) -> np.ndarray:
        return self.obs.copy()

    # text -------------------------------------------------------------------------
    def render_text(self) -> str:
        """The tower as text, top level first, with level numbers and the rules' marks."""
        t = self.tower
        takeable = t.takeable_levels
        lines = [f"Jenga: {len(t.levels)} levels, {self.stability} model, {self.moves} "
                 f"move{'s' if self.moves != 1 else ''} made, {t.block_count} blocks"]
        for k in range(t.top, -1, -1):
            p = t.levels[k]
            # Even levels run across the slots, odd ones (rotated 90 degrees) along them.
            block = "[=====]" if k % 2 == 0 else "[|||||]"
            cells = "".join(block if p >> s & 1 else "[     ]" for s in range(3))
            note = ""
            if k == t.top:
                note = "top" + ("" if t.top_complete else " (filling)")
            elif k not in takeable:
                note = "not takeable yet"
            lines.append(f"{k:>4} {cells} {pattern_to_digits(p)}  {note}".rstrip())
        lines.append("      slot 0 slot 1 slot 2")
        if t.collapsed:
            lines.append(f"COLLAPSED: {t.failure}")
        return "\n".join(lines) + "\n"


class JengaEnv(gymnasium.Env):
    """Single-player Jenga: pull blocks and stack them on top for as long as the tower stands.

    ## Description
    The seed's game (its section 5): a tower of ``levels`` full levels of three blocks, odd
    levels rotated 90 degrees. Each step pulls one block from a level strictly below the
    highest completed level and places it on the unfinished top level (slots in order
    0, 1, 2; a new level when the top is full). The rules, stability models and reward all
    come from :class:`jenga_viz.tower.Tower`; this class only encodes them.

    ## Action Space
    ``Discrete(3 * H_max)`` with ``H_max = 3 * levels - 2``: the seed's flat index
    ``(H_max - 1 - level) * 3 + slot``. The legal actions are in ``info["action_mask"]``
    (``np.int8``, ready for ``env.action_space.sample(mask=...)``) and in
    :meth:`action_masks` (``bool``, the sb3-contrib ``MaskablePPO`` convention). Toppling
    moves are legal (the agent must learn to avoid them).

    ## Observation Space
    ``Box(0, 1, (C, H_max, 3), uint8)``. Channel 0 is the seed's occupancy board: row ``i``
    is level ``H_max - 1 - i`` (row 0 the highest possible level), column ``s`` is slot
    ``s``. With ``observation="direction"`` a second, constant channel is the seed's
    directional map (``tower.direction_channel``: 1 on rows of even levels).

    ## Rewards
    The seed's reward (section 5.3, ``tower.reward``) with the chosen preset:
    the tower fell: ``fell`` (-10 "local", -50 "ros"); no safe move left afterwards (the
    goal state): ``goal`` (+10 / +100); otherwise ``#moves + 2 * (#levels 010 - #levels 101)``,
    ``#moves`` counting this move. An illegal action scores as a fall.

    ## Starting State
    ``levels`` full levels, or ``reset(options={"layout": "001 111 ..."})`` for any
    position in the seed's layout notation (top level first). A layout that is malformed,
    could not stand, has more than ``3 * levels`` blocks, or has no safe move left raises
    ``ValueError`` (and leaves the environment as it was). ``options={"moves": n}`` says
    how many moves were already made (the seed's reward counts them; default 0). Other
    option keys are ignored.

    ## Episode End
    Terminated when the tower falls (a toppling move; with ``physics="pybullet"`` when the
    simulation says so), when the action is illegal (``info["illegal"]`` is True and
    ``info["reason"]`` says why; the board is left as it was), or when the tower stands
    and no legal move would keep it standing (``info["goal"]`` True; judged by the rules
    model ``stability``). Never truncated: at most ``3 * levels`` blocks means the game ends
    on its own (wrap with ``TimeLimit`` for a step budget). ``env.step`` never raises for a
    bad action.

    ## Arguments
    * ``levels`` (int >= 2, default 18): starting height.
    * ``stability`` ("zwick" | "com"): the rules' stability model (see ``jenga_viz.tower``).
    * ``physics`` ("rules" | "pybullet"): who decides whether a move topples. "pybullet"
      plays each move in :class:`jenga_viz.physics.PhysicsTower` (same observations,
      actions and mask; the simulation's ``ExtractResult.collapsed`` decides the fall, the
      rules still decide legality and the goal; a ``physics.PhysicsError`` from a broken
      simulation propagates, since it is not an outcome of the game).
    * ``reward`` ("local" | "ros", or a ``tower.RewardConfig``): the reward constants.
    * ``observation`` ("occupancy" | "direction"): see Observation Space.
    * ``render_mode`` (None | "ansi"): "ansi" makes :meth:`render` return the tower as text.
    * ``physics_seed_variation`` (bool, default True): pybullet only, per-block size and
      mass variation (seeded from ``reset(seed=...)``; friction is the same for every block).
    * ``extract`` ("teleport" | "push" | "tap" | "feel", default "teleport"): pybullet only, how a
      block comes out (:meth:`jenga_viz.physics.PhysicsTower.extract`): lifted out, pushed
      at 50 mm/s (tight blocks drag the tower), tapped out at 2 m/s, or felt (a careful
      push, and a tap when it stops).

    ``info`` always holds ``action_mask``, ``moves``, ``illegal``, ``goal``, ``fell`` and
    ``reason``; the position itself is ``env.unwrapped.tower`` (``.layout()`` for its notation).

    ## Version History
    * v0: initial version.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, levels: int = 18, stability: str = "zwick", physics: str = "rules",
                 reward: str | Any = "local", observation: str = "occupancy",
                 render_mode: str | None = None, physics_seed_variation: bool = True,
                 extract: str = "teleport") -> None:
        self._game = _Game(levels, stability, observation)
        self.physics = _check_choice("physics", physics, PHYSICS)
        #: How pybullet takes a block out (``extract`` is its name).
        self.extraction = Extraction.of(extract)
        self.extract = self.extraction.mode
        if physics == "rules" and self.extraction is not Extraction.TELEPORT:
            raise ValueError(f"extract={extract!r} is for physics='pybullet': the rules engine has no blocks to push")
        self._rules = physics == "rules"
        self.reward_config = reward_config(reward)
        if render_mode is not None:
            _check_choice("render_mode", render_mode, tuple(self.metadata["render_modes"]))
        self.render_mode = render_mode
        self._variation = bool(physics_seed_variation)
        self._sim: Any = None  # PhysicsTower while physics == "pybullet"
        self._fell_reward = float(self.reward_config.fell)
        self.h_max = self._game.h_max
        self.action_space = spaces.Discrete(3 * self.h_max)
        self.observation_space = spaces.Box(0, 1, self._game.obs.shape, dtype=np.uint8)
        self._over = False

    # views ------------------------------------------------------------------------
    @property
    def tower(self) -> Tower:
        """The current position (a :class:`Tower`)."""
        return self._game.tower

    def action_masks(self) -> np.ndarray:
        """Legal flat actions as ``bool`` (sb3-contrib convention); all False once the episode is over."""
        if self._over:
            return np.zeros_like(self._game.mask)
        return self._game.mask.copy()

    def _info(self, illegal: bool = False, fell: bool = False, goal: bool = False,
              reason: str | None = None) -> dict[str, Any]:
        mask = self._game.mask.view(np.int8).copy() if not self._over else np.zeros(3 * self.h_max, np.int8)
        return {"action_mask": mask, "moves": self._game.moves, "illegal": illegal, "fell": fell,
                "goal": goal, "reason": reason}

    # gymnasium API ----------------------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        options = _check_options(options)
        tower = self._game.start_tower(options.get("layout"))  # raises before anything changes
        moves = options.get("moves", 0)
        if isinstance(moves, bool) or not isinstance(moves, (int, np.integer)) or moves < 0:
            raise ValueError(f"options['moves'] must be a whole number >= 0 (moves already made), got {moves!r}")
        super().reset(seed=seed)
        if self.physics == "pybullet":
            self._start_physics(tower)
        self._game.set_tower(tower, int(moves))
        self._over = False
        return self._game.observe(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        game = self._game
        if self._over:
            # Gymnasium leaves this undefined; answer like an illegal action, changing nothing.
            return game.observe(), self._fell_reward, True, False, self._info(
                True, True, False, "the episode is over: call reset()")
        illegal, out = game.step_rules(action) if self._rules else self._step_physics(action)
        if out.fell:
            r = self._fell_reward
            self._over = True
        else:
            r = seed_reward(game.tower, game.moves, out.goal, self.reward_config)
            self._over = out.goal
        return game.observe(), r, self._over, False, self._info(illegal is not None, out.fell, out.goal, out.reason)

    def render(self) -> str | None:
        if self.render_mode == "ansi":
            return self._game.render_text()
        return None

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None

    # pybullet ---------------------------------------------------------------------
    def _start_physics(self, tower: Tower) -> None:
        try:
            from jenga_viz.physics import PhysicsTower
        except ImportError as exc:  # the physics module is optional at import time
            raise ValueError(f"physics='pybullet' needs jenga_viz.physics, which failed to import: {exc}") from exc
        self.close()
        seed = int(self.np_random.integers(0, 2**31 - 1))
        self._sim = PhysicsTower.from_tower(tower, seed=seed, variation=self._variation)

    def _step_physics(self, action: Any) -> Step:
        game = self._game
        reason = game.illegal_reason(action)
        if reason is not None:
            return _illegal(reason)
        move = game.move_of(action)
        before = game.tower
        result = self._sim.extract(move, mode=self.extraction.mode, careful=self.extraction.careful)
        # PhysicsTower keeps its rules state in step with the simulation's verdict: the
        # block is placed when the tower stood, and collapsed is the physics' call.
        after = self._sim.tower
        game.apply(before, after, move[0])
        verdict = solo_outcome(after, fell=result.collapsed)
        if verdict.fell:
            return None, verdict._replace(reason=f"the simulated tower fell: {result.reason or after.failure}")
        return _STOOD if verdict is SOLO_GOES_ON else (None, verdict)


# --- two players ---------------------------------------------------------------------

def versus_env(levels: int = 18, stability: str = "zwick", observation: str = "occupancy",
               render_mode: str | None = None) -> "VersusEnv":
    """The two-player game as a PettingZoo AEC environment (see :class:`VersusEnv`)."""
    return VersusEnv(levels=levels, stability=stability, observation=observation, render_mode=render_mode)


try:  # PettingZoo is a dependency, but keep the single-player env importable without it.
    from pettingzoo import AECEnv
    from pettingzoo.utils import AgentSelector
except ImportError:  # pragma: no cover
    AECEnv = object  # type: ignore[misc,assignment]
    AgentSelector = None  # type: ignore[assignment]


class VersusEnv(AECEnv):  # type: ignore[misc,valid-type]
    """Two-player Jenga (PettingZoo AEC): players take turns; whoever topples the tower loses.

    ## Description
    ``"player_0"`` moves first, then ``"player_1"``, alternating, on the rules model of
    :class:`jenga_viz.tower.Tower` (the game Zwick analysed; ``jenga_viz.solver.mover_wins``
    says who wins with perfect play).

    ## Observation Space
    ``Dict(observation=Box(0, 1, (C, H_max, 3), uint8), action_mask=Box(0, 1, (3*H_max,), int8))``,
    the same board (and optional direction channel) as :class:`JengaEnv`; the mask is the
    legal moves for the player to move and all zeros for the other player and after the end.

    ## Action Space
    ``Discrete(3 * H_max)``, the seed's flat indices, as in :class:`JengaEnv`.

    ## Rewards and Game End
    Zero until the end, then +1 to the winner and -1 to the loser:

    * a move that topples the tower: the mover loses;
    * a standing move after which the opponent has only toppling moves (no safe move): the
      game ends at once and the opponent loses, since every move left to them topples;
      ``infos[agent]["reason"]`` says "the opponent is left with only toppling moves";

    Both verdicts are :func:`jenga_viz.tower.versus_outcome`'s, the one place the
    two-player end of a game is decided.
    * an illegal action (not in the mask): the player who sent it loses, the board is
      unchanged and ``infos[agent]["illegal"]`` is True; a bad action never raises. (Stepping
      once the game is over raises ``ValueError``, as PettingZoo's API expects.)

    There are no draws and no truncation (the game is finite). ``reset(options={"layout": ...})``
    starts from any playable position, ``player_0`` to move; other option keys are ignored.
    ``render_mode="ansi"`` renders the tower as text.

    ## Version History
    * v0: initial version.
    """

    metadata = {"render_modes": ["ansi"], "name": "jenga_versus_v0", "is_parallelizable": False,
                "render_fps": 4}

    def __init__(self, levels: int = 18, stability: str = "zwick", observation: str = "occupancy",
                 render_mode: str | None = None) -> None:
        super().__init__()
        self._game = _Game(levels, stability, observation)
        if render_mode is not None:
            _check_choice("render_mode", render_mode, tuple(self.metadata["render_modes"]))
        self.render_mode = render_mode
        self.h_max = self._game.h_max
        self.possible_agents = ["player_0", "player_1"]
        n = 3 * self.h_max
        obs_space = spaces.Dict({
            "observation": spaces.Box(0, 1, self._game.obs.shape, dtype=np.uint8),
            "action_mask": spaces.Box(0, 1, (n,), dtype=np.int8),
        })
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(n) for a in self.possible_agents}
        self.winner: str | None = None
        self._selector = AgentSelector(self.possible_agents)
        self.reset()

    @property
    def tower(self) -> Tower:
        """The current position."""
        return self._game.tower

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def observe(self, agent: str) -> dict[str, np.ndarray]:
        if agent == self.agent_selection and self.winner is None:
            mask = self._game.mask.astype(np.int8)
        else:
            mask = np.zeros(3 * self.h_max, dtype=np.int8)
        return {"observation": self._game.observe(), "action_mask": mask}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        tower = self._game.start_tower(_check_options(options).get("layout"))
        self._game.set_tower(tower)
        self.agents = self.possible_agents[:]
        self.rewards = {a: 0 for a in self.agents}
        self._cumulative_rewards = {a: 0 for a in self.agents}
        self.terminations = {a: False for a in self.agents}
        self.truncations = {a: False for a in self.agents}
        self.infos = {a: {} for a in self.agents}
        self.winner = None
        self._selector.reinit(self.agents)
        self.agent_selection = self._selector.reset()

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        illegal, _ = self._game.step_rules(action)
        self._clear_rewards()
        other = self.possible_agents[1 - self.possible_agents.index(agent)]
        # An illegal action leaves the board unchanged and its sender loses; else the rules' verdict.
        verdict = versus_illegal(illegal) if illegal is not None else versus_outcome(self._game.tower)
        if verdict.over:
            loser = agent if verdict.mover_lost else other
            self.winner = other if loser == agent else agent
            mover_return, other_return = verdict.returns
            self.rewards[agent], self.rewards[other] = int(mover_return), int(other_return)
            self.terminations = {a: True for a in self.agents}
            for a in self.agents:
                self.infos[a] = {"winner": self.winner, "loser": loser, "reason": verdict.reason,
                                 "illegal": illegal is not None, "moves": self._game.moves}
        self.agent_selection = self._selector.next()
        self._accumulate_rewards()

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        if self.winner is not None:
            loser = self.possible_agents[1 - self.possible_agents.index(self.winner)]
            status = f"{self.winner} wins, {loser} loses"
        else:
            status = f"{self.agent_selection} to move"
        return self._game.render_text() + status + "\n"

    def close(self) -> None:
        pass
