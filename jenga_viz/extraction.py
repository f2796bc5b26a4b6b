"""How a block comes out of the simulated tower: one value, validated here and nowhere else.

Five ways, as :class:`Extraction` names them:

* ``TELEPORT``: lifted out at once (the seed's method: nothing in the tower feels the pull);
* ``PUSH``: a fingertip pushes it out at 50 mm/s, through whatever the tower does;
* ``CAREFUL_PUSH``: the same push, which stops when the tower answers (another block moves,
  or the force climbs); the block then stays in its slot and no move is made;
* ``TAP``: the fingertip flicks it out at 2 m/s, too quick to drag the blocks above along;
* ``FEEL``: a careful push, and when it stops the block is put back and tapped out.

The physics (``PhysicsTower.extract``) takes a mode name and a ``careful`` flag, which
:attr:`Extraction.mode` and :attr:`Extraction.careful` give; every other part (the page, the
environments, evaluation) holds an :class:`Extraction` and reads its properties instead of
re-deciding what a mode name means. Imports nothing of the package.
"""

from __future__ import annotations

from enum import Enum
from typing import Literal

#: The physics' names for the ways a block comes out (``--extract`` on the command line).
ExtractMode = Literal["teleport", "push", "tap", "feel"]
EXTRACT_MODES: tuple[str, ...] = ("teleport", "push", "tap", "feel")
#: Why a mode cannot be careful (only a steady push can stop halfway).
_NOT_CAREFUL = {"teleport": "a teleport cannot feel the tower", "tap": "a tap is over before the tower answers",
                "feel": "a feel move is careful already (its push stops, then it taps)"}


class Extraction(Enum):
    """One way a block comes out; see the module docstring. Build one with :meth:`of` or :meth:`chosen`."""

    TELEPORT = ("teleport", False)
    PUSH = ("push", False)
    CAREFUL_PUSH = ("push", True)
    TAP = ("tap", False)
    FEEL = ("feel", False)

    def __init__(self, mode: str, careful: bool) -> None:
        #: The physics' name for it (``PhysicsTower.extract(mode=...)``).
        self.mode: str = mode
        #: A push that stops when the tower answers (``PhysicsTower.extract(careful=...)``).
        self.careful: bool = careful

    @classmethod
    def of(cls, mode: object, careful: bool = False) -> "Extraction":
        """The extraction called ``mode`` (``careful``: a push that stops); ``ValueError`` naming the
        problem for a name that is not one of :data:`EXTRACT_MODES`, or ``careful`` where it cannot be."""
        if not isinstance(mode, str) or mode not in EXTRACT_MODES:
            raise ValueError(f"unknown extract mode {mode!r}: choose {', '.join(map(repr, EXTRACT_MODES))}")
        if careful and mode != "push":
            raise ValueError(f"careful=True is for push moves: {_NOT_CAREFUL[mode]}")
        return cls((mode, bool(careful) and mode == "push"))

    @classmethod
    def chosen(cls, mode: object, careful: bool) -> "Extraction":
        """What a person who picked ``mode`` with the *Careful push* box at ``careful`` gets: the box
        counts only for a push (it is greyed out for the rest). ``ValueError`` as :meth:`of`."""
        return cls.of(mode, careful and mode == "push")

    @property
    def pushed(self) -> bool:
        """The fingertip drives the block out (push, tap, feel): there is a force to show."""
        return self.mode != "teleport"

    @property
    def can_stop(self) -> bool:
        """A move can end with the block still in its slot (a careful push that the tower answered)."""
        return self.careful

    @property
    def can_be_careful(self) -> bool:
        """The *Careful push* choice applies (a steady push can stop halfway; nothing else can)."""
        return self.mode == "push"

    @property
    def label(self) -> str:
        """The mode's name as the page shows it (``pybullet (push)``)."""
        return self.mode


#: The modes where the pusher drives the block out (kept for imports that name them).
PUSHED_MODES: tuple[str, ...] = tuple(m for m in EXTRACT_MODES if Extraction.of(m).pushed)


def check_extract_mode(mode: object, careful: bool) -> None:
    """Raise ``ValueError`` unless ``mode`` names an extraction and ``careful`` fits it (:meth:`Extraction.of`)."""
    Extraction.of(mode, careful)
