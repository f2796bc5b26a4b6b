"""The tab's two overlays, Q-values and Risk: what each block is painted, and when.

Both paint the same blocks, so one is on at a time. What a block shows is worked out by
pure functions (:func:`q_paint`, :func:`risk_paint`: colours per body, a legend, a line of
text); :class:`Overlays` keeps the state (which overlay is on, the position's previews) and
hands the paint to the scene and the panel. Risk previews run on a thread of their own and
are painted answer by answer; an answer for an earlier position is dropped, never painted.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import AbstractSet, Protocol

import numpy as np

from jenga_viz.app.game import TabGame, fmt_move
from jenga_viz.app.scene import GREY
from jenga_viz.physics_preview import MovePreview
from jenga_viz.tower import Move, Tower

Colour = tuple[int, int, int]
#: Risk overlay colours: stands (green, to yellow as the tower moves more), abandoned, falls, waiting.
RISK_STANDS, RISK_SHAKEN, RISK_ABANDONED, RISK_FALLS, RISK_PENDING = (
    (45, 170, 70), (240, 205, 60), (230, 140, 40), (205, 45, 40), (175, 190, 210))
#: A move that shifts the tower this far (mm) or more is painted fully yellow.
RISK_SHAKEN_MM = 3.0


#: The Q overlay's rank scale over the moves that stand: the agent's best green, through yellow,
#: to orange for its worst; a toppling move keeps the Risk overlay's red.
Q_BEST, Q_MIDDLE, Q_WORST = (45, 170, 70), (240, 205, 60), (235, 125, 35)
Q_TOPPLES = RISK_FALLS


def q_colour(t: float) -> Colour:
    """0 (the agent's worst move that stands) orange -> 0.5 yellow -> 1 (its best) green."""
    t = float(min(1.0, max(0.0, t)))
    stops = np.array([Q_WORST, Q_MIDDLE, Q_BEST], dtype=float)
    seg = min(1, int(t * 2))
    local = t * 2 - seg
    c = stops[seg] + (stops[seg + 1] - stops[seg]) * local
    return tuple(int(round(v)) for v in c)


def _swatch(colour: Colour, text: str) -> str:
    return (f"<div><span style='display:inline-block;width:10px;height:10px;background:rgb{colour}'></span>"
            f" {text}</div>")


def q_ranks(q: dict[Move, float]) -> dict[Move, int]:
    """Each move's rank by Q, 1 for the highest (equal values share a rank)."""
    values = sorted(q.values(), reverse=True)
    first = {}
    for i, v in enumerate(values):
        first.setdefault(v, i + 1)
    return {m: first[v] for m, v in q.items()}


def legend_html(standing: int, toppling: int, by_preview: bool) -> str:
    """The Q overlay's legend: the rank scale, the toppling colour, forbidden, and the labels."""
    stops = ", ".join(f"rgb{q_colour(t)}" for t in (1.0, 0.5, 0.0))
    judge = "by the rules or the physics preview" if by_preview else "by the rules"
    return (
        "<div style='font-size:0.8em'>"
        f"<div>Colour by rank among the {standing} moves that stand (not by the size of Q)</div>"
        f"<div style='height:10px;border-radius:3px;background:linear-gradient(to right, {stops})'></div>"
        f"<div style='display:flex;justify-content:space-between'><span>no. 1: the agent's choice</span>"
        f"<span>no. {standing}</span></div>"
        + _swatch(Q_TOPPLES, f"topples the tower ({judge}): {toppling}")
        + _swatch(GREY, "forbidden")
        + "<div><b>1 2 3</b> on the blocks: the agent's top three, as listed below</div></div>"
    )


def risk_colour(collapsed: bool, abandoned: bool, drift_mm: float) -> Colour:
    """A previewed move's colour: red falls, orange abandoned, green to yellow by how far the tower moved."""
    if collapsed:
        return RISK_FALLS
    if abandoned:
        return RISK_ABANDONED
    t = min(1.0, max(0.0, drift_mm / RISK_SHAKEN_MM))
    return tuple(int(round(a + (b - a) * t)) for a, b in zip(RISK_STANDS, RISK_SHAKEN))


def risk_legend_html(push: bool) -> str:
    shade = ", ".join(f"rgb{c}" for c in (RISK_STANDS, RISK_SHAKEN))
    return ("<div style='font-size:0.8em'>"
            f"<div style='height:10px;border-radius:3px;background:linear-gradient(to right, {shade})'></div>"
            f"<div style='display:flex;justify-content:space-between'><span>stands, tower still</span>"
            f"<span>moved {RISK_SHAKEN_MM:.0f} mm</span></div>"
            + _swatch(RISK_FALLS, "topples the tower")
            + (_swatch(RISK_ABANDONED, "a careful push would stop (tight block)") if push else "")
            + _swatch(RISK_PENDING, "being previewed")
            + _swatch(GREY, "forbidden") + "</div>")


@dataclass(frozen=True)
class Paint:
    """What an overlay shows: a colour per body (None: its wood tone), a legend, a line of text,
    and labels on bodies (body index, text)."""

    colours: list[Colour | None]
    legend: str | None
    text: str
    labels: list[tuple[int, str]] = field(default_factory=list)


def q_paint(q: dict[Move, float] | None, why: str, slots: Sequence[Move], toppling: AbstractSet[Move] = frozenset(),
            by_preview: bool = False) -> Paint:
    """The Q overlay: every legal block that stands by its rank among those that do (the agent's
    preference: best green, worst orange), toppling moves red, the rest grey; the top three by Q
    listed and labelled 1, 2, 3 on their blocks. Without Q-values, no paint and why not."""
    if q is None:
        return Paint([None] * len(slots), None, f"Q-values: {why}.")
    standing = {m: v for m, v in q.items() if m not in toppling}
    ranks = q_ranks(standing)
    worst = max(ranks.values(), default=1)
    colours: list[Colour | None] = []
    for move in map(tuple, slots):
        if move in ranks:
            colours.append(q_colour(1.0 if worst == 1 else 1.0 - (ranks[move] - 1) / (worst - 1)))
        else:
            colours.append(Q_TOPPLES if move in q else GREY)
    top = sorted(q.items(), key=lambda kv: -kv[1])[:3]
    lines = ["**Top moves (Q)**"] + [f"{i + 1}. {fmt_move(m)}: {v:.3f}" for i, (m, v) in enumerate(top)]
    if not q:
        lines = ["No legal move to rate."]
    bodies = [list(map(tuple, slots)).index(m) for m, _ in top]
    return Paint(colours, legend_html(len(standing), len(q) - len(standing), by_preview), "\n\n".join(lines),
                 [(body, str(i + 1)) for i, body in enumerate(bodies)])


def inspect_text(move: Move, tower: Tower, q: dict[Move, float] | None, why: str,
                 preview: MovePreview | None, risk_on: bool) -> str:
    """What Inspect says of a block: its Q-value and rank among the legal moves, and with Risk on
    its preview's verdict (or why it has none)."""
    head = f"**Inspect: {fmt_move(move)}**"
    forbidden = tower.forbidden_reason(move)
    if forbidden is not None:
        return f"{head}\n\nNot a legal move: {forbidden}."
    lines = [head]
    if q is None:
        lines.append(f"Q-value: none ({why}).")
    else:
        lines.append(f"Q-value {q[move]:.3f} · rank {q_ranks(q)[move]} of {len(q)} legal moves "
                     "(by Q; 1 is the agent's choice)")
    if risk_on:
        if preview is None:
            lines.append("Preview: not answered yet.")
        elif preview.error is not None:
            lines.append(f"Preview: failed ({preview.error}).")
        elif preview.collapsed:
            lines.append("Preview: topples the tower.")
        elif preview.abandoned:
            lines.append("Preview: a careful push would stop (a tight block).")
        else:
            lines.append(f"Preview: stands; the tower moves {preview.max_drift_mm:.1f} mm.")
    return "\n\n".join(lines)


def risk_paint(previews: dict[Move, MovePreview], legal: set[Move], slots: Sequence[Move], over: bool,
               can_stop: bool, physics: bool) -> Paint:
    """The Risk overlay for the previews so far: each legal block by its preview (pale blue while
    it is being previewed), the rest grey, and how many moves topple."""
    colours: list[Colour | None] = []
    for move in map(tuple, slots):
        got = previews.get(move)
        if got is not None and got.error is None:
            colours.append(risk_colour(got.collapsed, got.abandoned, got.max_drift_mm))
        else:
            colours.append(RISK_PENDING if move in legal and got is None else GREY)
    if over:
        line = "Preview: the game is over."
    else:
        n = len(legal)
        line = f"Preview: {sum(p.collapsed for p in previews.values())} of {n} moves topple"
        if can_stop:  # only a careful push can stop at a tight block
            line += f", {sum(p.abandoned and not p.collapsed for p in previews.values())} would stop (tight)"
        if len(previews) < n:
            line += f" (previewed {len(previews)} of {n}…)"
        if not physics:
            line += " (by the rules: the rules view has no simulation)"
    return Paint(colours, risk_legend_html(can_stop), line)


class Painter(Protocol):
    """Where the overlays are drawn (the scene's blocks; the panel's legend and lines)."""

    block_count: int

    def set_colours(self, colours: list[Colour | None]) -> int: ...
    def show_labels(self, labels: list[tuple[int, str]]) -> None: ...
    def hide_labels(self) -> None: ...


class OverlayPanels(Protocol):
    def show_q(self, legend: str | None, top: str) -> None: ...
    def hide_q(self) -> None: ...
    def show_risk(self, legend: str | None, line: str) -> None: ...
    def hide_risk(self) -> None: ...
    def show_inspect(self, text: str) -> None: ...


class Overlays:
    """Which overlay is on and what it has seen of this position; repaints on request.

    ``q_values()`` gives the agent's Q-values for the game's tower (or None and why not);
    ``alive()`` says the tab is still open; ``untick(name)`` puts a toggle the other overlay
    turned off back in the panel.
    """

    def __init__(self, game: TabGame, scene: Painter, panels: OverlayPanels,
                 q_values: Callable[[], tuple[dict[Move, float] | None, str]], alive: Callable[[], bool],
                 untick: Callable[[str], None], name: str) -> None:
        self.game, self.scene, self.panels = game, scene, panels
        self._q_values, self._alive, self._untick, self._name = q_values, alive, untick, name
        self.q_on = False
        self.risk_on = False
        #: A click on a block shows what the overlays know of it instead of pulling it.
        self.inspect_on = False
        #: Bumped on every new position: a preview answer for an older one is dropped, never shown.
        self.position = 0
        self.previews: dict[Move, MovePreview] = {}
        self._risk_moves: list[Move] = []

    def _clear(self) -> None:
        self.scene.set_colours([None] * self.scene.block_count)

    # switching -------------------------------------------------------------------
    def set_q(self, on: bool) -> None:
        self.q_on = on
        if not self._alive():
            return
        if on:
            if self.risk_on:  # one overlay at a time: they paint the same blocks
                self._untick("risk")
                self.risk_on = False
                self.panels.hide_risk()
            self.paint_q()
        else:
            self._clear()
            self.scene.hide_labels()
            self.panels.hide_q()

    def set_risk(self, on: bool) -> None:
        """The Risk overlay: every legal block painted by what the physics says pulling it does."""
        self.risk_on = on
        if not self._alive():
            return
        if on:
            if self.q_on:
                self._untick("q")
                self.q_on = False
                self.scene.hide_labels()
                self.panels.hide_q()
            self._start_preview()
            self.paint_risk()
        else:
            self.position += 1  # an answer still on its way is for an overlay that is off
            self._clear()
            self.panels.hide_risk()

    def new_position(self) -> None:
        """The position changed (a move, a nudge, a new game, another extraction): older previews are void."""
        self.position += 1
        self.previews = {}
        self._risk_moves = []
        if self.risk_on and self._alive():
            self._start_preview()

    def repaint(self) -> None:
        if self.q_on:
            self.paint_q()
        if self.risk_on:
            self.paint_risk()

    # painting --------------------------------------------------------------------
    def toppling(self) -> tuple[set[Move], bool]:
        """The legal moves that topple the tower, and whether the physics preview said so for any:
        the preview's verdict where this position has one (Risk), else the rules'."""
        tower, previews = self.game.tower, dict(self.previews)
        by_preview = self.game.physics and any(p.error is None for p in previews.values())
        fell = set()
        for move in tower.legal_moves():
            got = previews.get(move)
            if got.collapsed if got is not None and got.error is None else tower.play(move).collapsed:
                fell.add(move)
        return fell, by_preview

    def paint_q(self) -> None:
        q, why = self._q_values()
        paint = q_paint(q, why, self.game.tower_slots(), *self.toppling())
        self.scene.set_colours(paint.colours)
        self.scene.show_labels(paint.labels)
        self.panels.show_q(paint.legend, paint.text)

    def set_inspect(self, on: bool) -> None:
        self.inspect_on = on
        if not on:
            self.panels.show_inspect("")

    def inspected(self, body: int) -> bool:
        """With Inspect on, show what the agent and (with Risk on) the preview say of block ``body``
        and return True: the click pulls nothing. False when Inspect is off."""
        if not self.inspect_on:
            return False
        slots = self.game.tower_slots()
        if 0 <= body < len(slots):
            q, why = self._q_values()
            move = slots[body]
            self.panels.show_inspect(inspect_text(move, self.game.tower, q, why, self.previews.get(move),
                                                  self.risk_on))
        return True

    def paint_risk(self) -> None:
        if not self._alive() or not self.risk_on or self.game.backend is None:
            return
        game = self.game
        paint = risk_paint(dict(self.previews), set(self._risk_moves), game.tower_slots(), game.over is not None,
                           game.extraction.can_stop, game.physics)
        self.scene.set_colours(paint.colours)
        self.panels.show_risk(paint.legend, paint.text)

    def _start_preview(self) -> None:
        """Preview this position's legal moves in the background; answers are painted as they come."""
        backend, position = self.game.backend, self.position
        if backend is None or self.game.over or self.game.tower.collapsed:
            return
        self._risk_moves = self.game.tower.legal_moves()

        def answer(move: Move, preview: MovePreview) -> None:
            if position == self.position and self._alive():
                self.previews[move] = preview
                self.paint_risk()
                if self.q_on and preview.collapsed:  # the Q overlay paints the physics' topples too
                    self.paint_q()

        def run() -> None:
            try:
                backend.preview(None, on_result=answer, background=True)
            except Exception as exc:  # noqa: BLE001 - a preview must never take the tab down
                if position == self.position and self._alive() and self.risk_on:
                    self.panels.show_risk(None, f"Preview failed ({type(exc).__name__}: {exc}); it is tried "
                                                "again after the next move.")

        threading.Thread(target=run, name=f"risk-{self._name}", daemon=True).start()
