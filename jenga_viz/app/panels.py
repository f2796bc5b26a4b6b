"""One browser tab's control panel (viser GUI): status, buttons, overlays, training.

Only layout lives here: :class:`Panels` builds the handles and shows what it is given;
the session wires the handles' callbacks and makes every decision. Every input is a
button, a choice from a fixed list, a bounded number, or layout text that the
rules engine validates; nothing typed in the page names a file or runs code.
"""

from __future__ import annotations

import numpy as np

from jenga_viz.app.backends import EXTRACT_MODES, PHYSICS, RULES
from jenga_viz.app.config import AGENT_CHOICES, MAX_LEVELS, MIN_LEVELS, MODES
from jenga_viz.app.players import STRENGTHS

__all__ = ["Panels", "q_colour", "legend_html", "risk_colour", "risk_legend_html", "MODES", "MIN_LEVELS",
           "MAX_LEVELS"]


def q_colour(t: float) -> tuple[int, int, int]:
    """0 (lowest Q) red -> 0.5 yellow -> 1 (highest Q) green."""
    t = float(min(1.0, max(0.0, t)))
    stops = np.array([(205, 45, 40), (240, 205, 60), (45, 170, 70)], dtype=float)
    seg = min(1, int(t * 2))
    local = t * 2 - seg
    c = stops[seg] + (stops[seg + 1] - stops[seg]) * local
    return tuple(int(round(v)) for v in c)


def legend_html(lo: float, hi: float) -> str:
    stops = ", ".join(f"rgb{q_colour(t)}" for t in (0.0, 0.5, 1.0))
    return (
        "<div style='font-size:0.8em'>"
        f"<div style='height:10px;border-radius:3px;background:linear-gradient(to right, {stops})'></div>"
        f"<div style='display:flex;justify-content:space-between'><span>Q {lo:.2f}</span><span>{hi:.2f}</span></div>"
        "<div><span style='display:inline-block;width:10px;height:10px;background:rgb(128,128,128)'></span>"
        " forbidden</div></div>"
    )


#: Risk overlay colours: stands (green, to yellow as the tower moves more), abandoned, falls, waiting.
RISK_STANDS, RISK_SHAKEN, RISK_ABANDONED, RISK_FALLS, RISK_PENDING = (
    (45, 170, 70), (240, 205, 60), (230, 140, 40), (205, 45, 40), (175, 190, 210))
#: A move that shifts the tower this far (mm) or more is painted fully yellow.
RISK_SHAKEN_MM = 3.0


def risk_colour(collapsed: bool, abandoned: bool, drift_mm: float) -> tuple[int, int, int]:
    """A previewed move's colour: red falls, orange abandoned, green to yellow by how far the tower moved."""
    if collapsed:
        return RISK_FALLS
    if abandoned:
        return RISK_ABANDONED
    t = min(1.0, max(0.0, drift_mm / RISK_SHAKEN_MM))
    return tuple(int(round(a + (b - a) * t)) for a, b in zip(RISK_STANDS, RISK_SHAKEN))


def risk_legend_html(push: bool) -> str:
    def swatch(colour: tuple[int, int, int], text: str) -> str:
        return (f"<div><span style='display:inline-block;width:10px;height:10px;background:rgb{colour}'></span>"
                f" {text}</div>")

    shade = ", ".join(f"rgb{c}" for c in (RISK_STANDS, RISK_SHAKEN))
    return ("<div style='font-size:0.8em'>"
            f"<div style='height:10px;border-radius:3px;background:linear-gradient(to right, {shade})'></div>"
            f"<div style='display:flex;justify-content:space-between'><span>stands, tower still</span>"
            f"<span>moved {RISK_SHAKEN_MM:.0f} mm</span></div>"
            + swatch(RISK_FALLS, "topples the tower")
            + (swatch(RISK_ABANDONED, "a careful push would stop (tight block)") if push else "")
            + swatch(RISK_PENDING, "being previewed")
            + swatch((128, 128, 128), "forbidden") + "</div>")


class Panels:
    """The GUI handles of one tab (the session wires their callbacks)."""

    def __init__(self, gui, *, levels: int, physics: str, extract: str, training: bool,
                 train_physics: str = "rules") -> None:
        self.gui = gui
        gui.set_panel_label("jenga-viz")
        with gui.add_folder("Game"):
            self.status = gui.add_markdown("Loading the tower…")
            self.agent_move = gui.add_button("Agent move", hint="Play the agent's greedy move")
            self.hint = gui.add_button("Hint", hint="Show the solver's best moves beside the agent's choice")
            self.undo = gui.add_button("Undo", hint="Take back the last move (in Versus: yours and the agent's)")
            self.q_toggle = gui.add_checkbox("Q-values", False, hint="Paint every legal block by the agent's Q-value")
            self.q_legend = gui.add_html("", visible=False)
            self.q_top = gui.add_markdown("", visible=False)
            self.risk_toggle = gui.add_checkbox(
                "Risk", False, hint="Paint every legal block by what pulling it would do: each move is played "
                                    "first in a copy of the simulated tower")
            self.risk_legend = gui.add_html("", visible=False)
            self.risk_line = gui.add_markdown("", visible=False)
            self.force = gui.add_markdown("", visible=False)
            self.hint_text = gui.add_markdown("", visible=False)
        with gui.add_folder("Mode"):
            self.mode = gui.add_dropdown("Mode", MODES, initial_value="Solo",
                                         hint="Solo: the tallest tower. Versus: take turns; who topples loses. Watch: the agent plays")
            self.strength = gui.add_dropdown("Opponent", STRENGTHS, initial_value="DQN",
                                             hint="The agent's strength in Versus and Watch")
            self.speed = gui.add_slider("Speed", min=0.25, max=4.0, step=0.25, initial_value=1.0,
                                        hint="Animation speed (1 = real time)")
        with gui.add_folder("New game"):
            self.levels = gui.add_slider("Levels", min=MIN_LEVELS, max=MAX_LEVELS, step=1, initial_value=levels)
            self.physics = gui.add_dropdown("Physics", (PHYSICS, RULES), initial_value=physics,
                                            hint="pybullet simulates the tower; rules shows the rules engine's view. "
                                                 "Switching keeps the position (the tower is rebuilt)")
            self.extract = gui.add_dropdown("Extraction", EXTRACT_MODES, initial_value=extract,
                                            hint="teleport: the block leaves at once; push: a pusher slides it out "
                                                 "slowly (it can feel the tower); tap: a quick flick (2 m/s); "
                                                 "feel: a careful push, and a flick when it stops")
            self.careful = gui.add_checkbox("Careful push", True,
                                            hint="A push stops as soon as the tower answers (another block moves "
                                                 "or the force climbs), as a careful player does")
            self.new_game = gui.add_button("New game")
        with gui.add_folder("Position", expand_by_default=False):
            self.layout = gui.add_text("Layout", "", hint="Layout notation: groups of three 0/1 digits, top level first")
            self.export = gui.add_button("Export", hint="Put the current position in the Layout box")
            self.import_ = gui.add_button("Import", hint="Start a game from the position in the Layout box")
        with gui.add_folder("Agent"):
            self.agent_info = gui.add_markdown("")
            self.plot = None
            self.pause = self.resume = self.agent_choice = None
            if training:
                self.agent_choice = gui.add_dropdown(
                    "Play with", AGENT_CHOICES, initial_value="best",
                    hint="best: the best validated agent so far (shipped or trained); latest: the trainer's "
                         "newest checkpoint")
                self.train_info = gui.add_markdown("Training: starting…")
                self.plot = gui.add_uplot(
                    (np.zeros(0), np.zeros(0)),
                    ({"label": "games"}, {"label": f"validation moves ({train_physics})", "stroke": "#b5651d",
                                          "width": 2}),
                    title=f"Validation moves on {train_physics} vs games", aspect=1.6)
                self.pause = gui.add_button("Pause training")
                self.resume = gui.add_button("Resume training", disabled=True)

    def show_q(self, legend: str | None, top: str) -> None:
        if legend is None:
            self.q_legend.visible = False
        else:
            self.q_legend.content = legend
            self.q_legend.visible = True
        self.q_top.content = top
        self.q_top.visible = bool(top)

    def hide_q(self) -> None:
        self.q_legend.visible = False
        self.q_top.visible = False

    def show_risk(self, legend: str | None, line: str) -> None:
        self.risk_legend.content = legend or ""
        self.risk_legend.visible = legend is not None
        self.risk_line.content = line
        self.risk_line.visible = bool(line)

    def hide_risk(self) -> None:
        self.risk_legend.visible = False
        self.risk_line.visible = False

    def show_force(self, text: str) -> None:
        self.force.content = text
        self.force.visible = bool(text)

    def show_hint(self, text: str) -> None:
        self.hint_text.content = text
        self.hint_text.visible = bool(text)

    def set_training(self, text: str, games: list[float], scores: list[float], paused: bool) -> None:
        if self.plot is None:
            return
        self.train_info.content = text
        if len(games) >= 1:
            self.plot.data = (np.asarray(games, dtype=float), np.asarray(scores, dtype=float))
        self.pause.disabled = paused
        self.resume.disabled = not paused
