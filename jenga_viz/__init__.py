"""jenga-viz: a Jenga AI playground (rules, solver, physics, DQN, web app)."""

from jenga_viz.tower import Tower, action_index, move_from_action
from jenga_viz.envs import JengaEnv, register_envs, versus_env

register_envs()  # so gymnasium.make("jenga_viz/Jenga-v0") works after `import jenga_viz`

__all__ = ["Tower", "action_index", "move_from_action", "JengaEnv", "versus_env", "__version__"]
__version__ = "0.1.0"
