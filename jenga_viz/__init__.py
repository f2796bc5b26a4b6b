"""jenga-viz: a Jenga AI playground (rules, solver, physics, DQN, web app)."""

from jenga_viz.tower import Tower, action_index, move_from_action

__all__ = ["Tower", "action_index", "move_from_action", "__version__"]
__version__ = "0.1.0"
