"""One browser tab's control panel (viser GUI): status, buttons, overlays, training.

Only layout lives here: :class:`Panels` builds the handles and shows what it is given;
the session wires the handles' callbacks and makes every decision. Every input is a
button, a choice from a fixed list, a bounded number, or layout text that the
rules engine validates; nothing typed in the page names a file or runs code.
"""

from __future__ import annotations

import numpy as np

from jenga_viz.app.backends import PHYSICS, RULES
from jenga_viz.app.config import AGENT_CHOICES, MAX_LEVELS, MIN_LEVELS, MODES
from jenga_viz.app.players import STRENGTHS
from jenga_viz.app.training import TRAIN_PHYSICS
from jenga_viz.extraction import EXTRACT_MODES

__all__ = ["Panels", "MODES", "MIN_LEVELS", "MAX_LEVELS", "NOT_TRAINING"]

#: The training line of a server that does not train (yet).
NOT_TRAINING = ("**Training**: not running. Choose what to train on and press Start training: a DQN learns "
                "this tab's height from scratch, and every tab plays each better checkpoint.")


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
            self.q_toggle = gui.add_checkbox("Q-values", False, hint="Paint every legal block by the agent's preference "
                                                                       "(its rank by Q) and mark its top three")
            self.q_legend = gui.add_html("", visible=False)
            self.q_top = gui.add_markdown("", visible=False)
            self.risk_toggle = gui.add_checkbox(
                "Risk", False, hint="Paint every legal block by what pulling it would do: each move is played "
                                    "first in a copy of the simulated tower")
            self.risk_legend = gui.add_html("", visible=False)
            self.risk_line = gui.add_markdown("", visible=False)
            self.inspect_toggle = gui.add_checkbox(
                "Inspect", False, hint="A click on a block shows its Q-value, its rank among the legal moves and "
                                       "(with Risk on) its preview, instead of pulling it")
            self.inspect_text = gui.add_markdown("", visible=False)
            self.force = gui.add_markdown("", visible=False)
            self.hint_text = gui.add_markdown("", visible=False)
        with gui.add_folder("Mode"):
            self.mode = gui.add_dropdown("Mode", MODES, initial_value=MODES[0],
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
            # The training controls are always there: a page started without --train can start
            # the trainer (Start training), and every tab then shows its curve.
            self.agent_choice = gui.add_dropdown(
                "Play with", AGENT_CHOICES, initial_value="best",
                hint="best: the best validated agent so far (shipped or trained); latest: the trainer's "
                     "newest checkpoint")
            self.train_info = gui.add_markdown("Training: starting…" if training else NOT_TRAINING)
            series, title = self._plot_labels(train_physics)
            self.plot = gui.add_uplot((np.zeros(0), np.zeros(0)), series, title=title, aspect=1.6)
            self.train_on = gui.add_dropdown("Train on", TRAIN_PHYSICS, initial_value=train_physics,
                                             disabled=training,
                                             hint="rules: the exact rules engine (fast); pybullet: the physics, "
                                                  "in a child process")
            self.start_training = gui.add_button("Start training", disabled=training,
                                                 hint="Train a DQN from scratch in the background at this "
                                                      "tab's height; the page plays each better checkpoint")
            self.pause = gui.add_button("Pause training", disabled=not training)
            self.resume = gui.add_button("Resume training", disabled=True)

    @staticmethod
    def _plot_labels(physics: str) -> tuple[tuple[dict, dict], str]:
        """The training plot's series and title for a trainer on ``physics``."""
        series = ({"label": "games"}, {"label": f"validation moves ({physics})", "stroke": "#b5651d", "width": 2})
        return series, f"Validation moves on {physics} vs games"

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

    def show_inspect(self, text: str) -> None:
        self.inspect_text.content = text
        self.inspect_text.visible = bool(text)

    def show_force(self, text: str) -> None:
        self.force.content = text
        self.force.visible = bool(text)

    def show_hint(self, text: str) -> None:
        self.hint_text.content = text
        self.hint_text.visible = bool(text)

    def set_training(self, text: str, games: list[float], scores: list[float], paused: bool,
                     physics: str) -> None:
        """A trainer runs (or ran): its line, its curve, Pause/Resume; Start is off for good."""
        self.train_info.content = text
        if self.plot.title != self._plot_labels(physics)[1]:
            self.plot.series, self.plot.title = self._plot_labels(physics)
        if len(games) >= 1:
            self.plot.data = (np.asarray(games, dtype=float), np.asarray(scores, dtype=float))
        self.train_on.value = physics
        self.train_on.disabled = self.start_training.disabled = True
        self.pause.disabled = paused
        self.resume.disabled = not paused
