"""Argument types shared by the subcommands, so every command refuses bad values alike."""

from __future__ import annotations

import argparse
from typing import Callable


def bounded_int(name: str, lo: int, hi: int) -> Callable[[str], int]:
    """An argparse ``type`` accepting whole numbers in ``lo..hi`` with a message naming the range."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a whole number from {lo} to {hi}, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be from {lo} to {hi}, got {value}")
        return value

    parse.__name__ = name  # argparse names the type in its messages
    return parse


def levels_type(lo: int, hi: int) -> Callable[[str], int]:
    """``--levels`` as a whole number of levels in ``lo..hi``."""
    return bounded_int("levels", lo, hi)


#: Seeds numpy's generators accept (a negative one is refused naming ``--seed``, not by numpy).
MAX_SEED = 2**32 - 1


def seed_type() -> Callable[[str], int]:
    """``--seed`` as a whole number in ``0..MAX_SEED``."""
    return bounded_int("seed", 0, MAX_SEED)


def extract_type(text: str) -> str:
    """``--extract``: a way a block comes out, refused with :meth:`Extraction.of`'s one message."""
    from jenga_viz.extraction import Extraction

    try:
        return Extraction.of(text).mode
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


#: ``--extract``'s choices as its help shows them.
EXTRACT_METAVAR = "{teleport,push,tap,feel}"


def check_careful(extract: str | None, careful: bool | None) -> None:
    """``--careful``/``--no-careful`` only mean something for ``--extract push``: else one message."""
    if careful is not None and extract != "push":
        raise ValueError(f"--{'' if careful else 'no-'}careful is for --extract push (a teleport cannot feel the "
                         "tower, a tap is over before it answers, and feel is careful already): leave it out")
