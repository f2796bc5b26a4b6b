"""The TD target, masks included: one rule for solo play and for the zero-sum (negamax) game.

``y = G + f * V(s')`` where ``G`` is the (n-step) return already collected, ``s'`` the
position the backup stops at and ``f`` the factor on its value
(:class:`~jenga_viz.agent.replay.NStepBackups`): ``gamma**k`` in solo play,
``(-gamma)**k`` in versus play, where every position is valued for the player about to
move (so the opponent's best is minus ours), and ``0`` when the game ended. ``V(s')`` is
the best Q-value over the legal moves of ``s'`` -- picked by the online network and
valued by the target network with Double DQN -- with illegal moves masked by a large
negative *finite* value, so a position with no legal move (an all-false mask) gives 0,
never ``-inf`` or NaN.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["MASK_VALUE", "masked", "masked_argmax", "masked_max", "td_targets", "greedy_actions"]

#: What a masked-out (illegal) action scores: large and negative, but finite.
MASK_VALUE = -1.0e9


def masked(q: torch.Tensor, mask: torch.Tensor | np.ndarray) -> torch.Tensor:
    """``q`` with illegal actions replaced by :data:`MASK_VALUE`."""
    m = torch.as_tensor(mask, dtype=torch.bool)
    return q.masked_fill(~m, MASK_VALUE)


def masked_argmax(q: torch.Tensor, mask: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Argmax over legal actions per row (a row with no legal action: 0, to be ignored)."""
    return masked(q, mask).argmax(dim=1)


def masked_max(q: torch.Tensor, mask: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Max over legal actions per row; 0 for a row with no legal action (never NaN or -inf)."""
    m = torch.as_tensor(mask, dtype=torch.bool)
    vals = masked(q, m).max(dim=1).values
    return torch.where(m.any(dim=1), vals, torch.zeros_like(vals))


def td_targets(returns: torch.Tensor, factors: torch.Tensor, next_mask: torch.Tensor,
               next_q_target: torch.Tensor, next_q_online: torch.Tensor | None = None,
               clip: float | None = None) -> torch.Tensor:
    """``y = returns + factors * V(s')`` (see the module docstring); ``clip`` bounds ``|y|``.

    With ``next_q_online`` (Double DQN) the online network picks the best legal ``a'`` and
    the target network values it; otherwise the target network's legal maximum is used.
    """
    if next_q_online is None:
        v = masked_max(next_q_target, next_mask)
    else:
        a = masked_argmax(next_q_online, next_mask)
        v = next_q_target.gather(1, a[:, None]).squeeze(1)
        v = torch.where(next_mask.any(dim=1), v, torch.zeros_like(v))
    y = returns + factors * v
    return y if clip is None else y.clamp(-clip, clip)


def greedy_actions(q: torch.Tensor, masks: np.ndarray) -> np.ndarray:
    """The legal action with the highest Q-value in each row, ``-1`` where nothing is legal."""
    m = torch.from_numpy(np.asarray(masks, dtype=bool))
    a = masked_argmax(q, m).numpy()
    return np.where(m.any(dim=1).numpy(), a, -1)
