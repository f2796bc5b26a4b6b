"""What the tab's controls may be set to: every value checked here before it changes anything.

The page only offers valid values, but anyone can hand-craft a websocket message, and viser
then coerces it to the control's type or hands over whatever it holds. Each parser below
returns the value the game uses, or raises :class:`Refused` with the words the page's
notification says; the session then puts the control back (``tests/test_hardening_gui_values.py``).
"""

from __future__ import annotations

import math
from typing import TypeGuard

import numpy as np

from jenga_viz.app.backends import PHYSICS, RULES
from jenga_viz.app.config import AGENT_CHOICES, MAX_LEVELS, MIN_LEVELS
from jenga_viz.app.game import MODES, Mode
from jenga_viz.app.players import STRENGTHS
from jenga_viz.extraction import Extraction
from jenga_viz.tower import Tower

SPEED_MIN, SPEED_MAX = 0.25, 4.0
#: The longest layout text Import reads (a tower of 18 levels is 71 characters).
MAX_LAYOUT_CHARS = 400


class Refused(ValueError):
    """A value the page never offers: ``title`` and ``body`` are the notification's."""

    def __init__(self, title: str, body: str, seconds: float = 6.0) -> None:
        super().__init__(body)
        self.title, self.body, self.seconds = title, body, seconds


def is_real(value: object) -> bool:
    """A finite int or float (not a bool, not a string that looks like one)."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, (int, np.integer)):
        return True
    return isinstance(value, (float, np.floating)) and math.isfinite(value)


def is_choice(value: object, options: tuple[str, ...]) -> TypeGuard[str]:
    """``value`` is one of ``options`` (and a string: an array or a list is never "in" them)."""
    return isinstance(value, str) and value in options


def short_repr(value: object, limit: int = 40) -> str:
    """``repr`` cut to ``limit`` characters, for messages about values nobody should send."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _not_changed(label: str, value: object, allowed: str) -> Refused:
    return Refused(f"{label} not changed", f"{short_repr(value)} is not {allowed}.")


def _choice(label: str, value: object, options: tuple[str, ...]) -> str:
    if not is_choice(value, options):
        raise _not_changed(label, value, f"one of {', '.join(options)}")
    return value


def valid_levels(value: object) -> bool:
    return is_real(value) and value == int(value) and MIN_LEVELS <= value <= MAX_LEVELS


def speed(value: object) -> float:
    if not (is_real(value) and SPEED_MIN <= value <= SPEED_MAX):
        raise _not_changed("Speed", value, f"a speed from {SPEED_MIN} to {SPEED_MAX}")
    return float(value)


def levels(value: object) -> int:
    """The Levels control: the height of the next new game (Watch's restarts too)."""
    if not valid_levels(value):
        raise _not_changed("Levels", value, f"a whole number of levels from {MIN_LEVELS} to {MAX_LEVELS}")
    return int(value)


def mode(value: object) -> Mode:
    return Mode(_choice("Mode", value, MODES))


def strength(value: object) -> str:
    return _choice("Opponent", value, STRENGTHS)


def agent_choice(value: object) -> str:
    return _choice("Play with", value, AGENT_CHOICES)


def train_physics(value: object) -> str:
    """The Train on control: what Start training learns on."""
    from jenga_viz.app.training import TRAIN_PHYSICS

    return _choice("Train on", value, TRAIN_PHYSICS)


def engine(value: object) -> str:
    if not is_choice(value, (PHYSICS, RULES)):
        raise _not_changed("Physics", value, f"{PHYSICS} or {RULES}")
    return value


def extract_mode(value: object) -> str:
    """The Extraction control: a mode name (:meth:`Extraction.of` says what is wrong with any other)."""
    try:
        return Extraction.of(value).mode
    except ValueError as exc:
        raise Refused("Extraction not changed", f"{exc}.") from None


def careful(value: object) -> bool:
    if not isinstance(value, bool):
        raise _not_changed("Careful push", value, "on or off")
    return value


def new_game(levels_value: object, physics: object, extract: object) -> tuple[int, str, str]:
    """New game's levels, engine and extraction mode, or why not."""
    if not valid_levels(levels_value):
        raise Refused("Bad level count", f"{short_repr(levels_value)}: choose {MIN_LEVELS} to {MAX_LEVELS} levels.")
    try:
        mode_name = Extraction.of(extract).mode
    except ValueError as exc:
        raise Refused("No new game", f"{exc}.") from None
    if not is_choice(physics, (PHYSICS, RULES)):
        raise Refused("No new game", f"Physics {short_repr(physics)}: choose {PHYSICS} or {RULES}.")
    return int(levels_value), physics, mode_name


def layout(text: object, stability: str) -> Tower:
    """Import's layout text, as a tower this app shows."""
    if not isinstance(text, str):
        raise Refused("Layout not imported", f"{short_repr(text)} is not layout text.")
    if len(text) > MAX_LAYOUT_CHARS:
        raise Refused("Layout not imported", "That text is too long for a tower.")
    try:
        tower = Tower.from_layout(text, stability)
    except ValueError as exc:
        raise Refused("Layout not imported", str(exc), seconds=10) from None
    if tower.height > 3 * MAX_LEVELS:
        raise Refused("Layout not imported", f"A tower of {tower.height} levels is taller than this app shows.")
    return tower
