"""Gymnasium and PettingZoo environments (placeholder: registration only, filled in by the envs work)."""

from __future__ import annotations


def register_envs() -> None:
    """Register ``jenga_viz/Jenga-v0`` with Gymnasium (idempotent)."""
    import gymnasium

    if "jenga_viz/Jenga-v0" not in gymnasium.registry:
        gymnasium.register(id="jenga_viz/Jenga-v0", entry_point="jenga_viz.envs:JengaEnv")
