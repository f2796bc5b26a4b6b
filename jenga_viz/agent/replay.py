"""Experience: n-step backups as games are played, and the replay buffer they go to.

:class:`NStepBackups` turns each game's one-step transitions into n-step ones, online
(a transition leaves as soon as its backup is known). A backup of move ``j`` collects the
rewards of moves ``j .. j+k-1`` and stops at position ``j+k`` with factor ``(sign*gamma)**k``
on its value (:func:`~jenga_viz.agent.targets.td_targets`): ``sign = +1`` in solo play,
``-1`` in the zero-sum game, where each ply is the other player's. It stops when

* ``k = n`` moves are collected;
* the game ends (factor 0, nothing to bootstrap); or
* with ``follow`` flags, a move does not follow (Watkins-style: a reply that was not the
  current network's greedy choice -- exploration, the random player, a past snapshot --
  is no sample of ``max Q``, so the chains before it bootstrap at the position it was
  made in).

:class:`ReplayBuffer` keeps the latest ``capacity`` transitions (the oldest are evicted)
and samples mini-batches uniformly, optionally as mirror images (:func:`mirror_patterns`).

The mirror: slot 0 <-> slot 2 on every level below the top is an exact symmetry of the
rules (stability, the reward and the placement on top do not see it), so a transition and
its mirror image are equally true samples; the top level is left alone because the
placement fills it in slot order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Transitions", "NStepBackups", "ReplayBuffer", "mirror_patterns", "mirror_masks", "mirror_actions"]

#: Pattern -> the pattern with slots 0 and 2 swapped.
_MIRROR = np.array([((p & 1) << 2) | (p & 2) | (p >> 2 & 1) for p in range(8)], dtype=np.uint8)


def mirror_patterns(patterns: np.ndarray) -> np.ndarray:
    """``(B, h)`` level patterns (bottom first, 0 above the top) with slots 0 and 2 swapped on
    every level below each tower's top."""
    pats = np.asarray(patterns, dtype=np.uint8)
    h = pats.shape[1]
    top = h - 1 - np.argmax(pats[:, ::-1] != 0, axis=1)
    below = np.arange(h)[None, :] < top[:, None]
    return np.where(below, _MIRROR[pats], pats)


def mirror_masks(masks: np.ndarray) -> np.ndarray:
    """``(B, 3h)`` flat-action masks with slots 0 and 2 swapped (the top is never legal)."""
    b, n = masks.shape
    return np.ascontiguousarray(masks.reshape(b, n // 3, 3)[:, :, ::-1].reshape(b, n))


def mirror_actions(actions: np.ndarray) -> np.ndarray:
    """Flat action indices with slot ``s`` replaced by ``2 - s``."""
    a = np.asarray(actions, dtype=np.int64)
    return a + 2 - 2 * (a % 3)


@dataclass
class Transitions:
    """A batch of backed-up transitions (arrays of equal length)."""

    obs: np.ndarray          #: (k, h) uint8: the position the move was made in
    obs_mask: np.ndarray     #: (k, 3h) bool: its legal moves
    actions: np.ndarray      #: (k,) int64
    returns: np.ndarray      #: (k,) float: the rewards collected, discounted (and signed)
    factors: np.ndarray      #: (k,) float: the factor on the value of ``next_obs`` (0: the game ended)
    next_obs: np.ndarray     #: (k, h) uint8: where the backup stops
    next_mask: np.ndarray    #: (k, 3h) bool

    def __len__(self) -> int:
        return len(self.actions)

    @staticmethod
    def concat(parts: list["Transitions"]) -> "Transitions":
        return Transitions(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                             ("obs", "obs_mask", "actions", "returns", "factors", "next_obs", "next_mask")))


class NStepBackups:
    """Per-game chains of pending transitions, backed up ``n`` moves (see the module docstring)."""

    def __init__(self, n_envs: int, n: int, gamma: float, h_max: int, sign: float = 1.0) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        self.n, self.per_ply = n, float(sign) * float(gamma)
        self.obs = np.zeros((n_envs, n, h_max), dtype=np.uint8)
        self.obs_mask = np.zeros((n_envs, n, 3 * h_max), dtype=bool)
        self.act = np.zeros((n_envs, n), dtype=np.int64)
        self.ret = np.zeros((n_envs, n), dtype=np.float64)
        self.length = np.zeros((n_envs, n), dtype=np.int64)   # moves collected by each pending backup
        self.count = np.zeros(n_envs, dtype=np.int64)
        self._slots = np.arange(n)
        self._pows = self.per_ply ** np.arange(n + 1)          # (sign * gamma) ** k

    def _flush(self, envs: np.ndarray, bootstrap: bool, boot_obs: np.ndarray, boot_mask: np.ndarray) -> Transitions:
        """Every pending transition of ``envs`` leaves: bootstrapping at ``boot_*[env]`` with
        its factor, or (``bootstrap`` False: the game ended) with factor 0."""
        # Oldest pending move of every game first, then the next ones (slot-major order).
        live = (self._slots[:, None] < self.count[None, envs])
        slot, which = np.nonzero(live)
        e = envs[which]
        pow_ = self._pows[self.length[e, slot]]
        return Transitions(self.obs[e, slot], self.obs_mask[e, slot], self.act[e, slot], self.ret[e, slot],
                           pow_ if bootstrap else np.zeros_like(pow_), boot_obs[e], boot_mask[e])

    def push(self, obs: np.ndarray, obs_mask: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
             next_obs: np.ndarray, next_mask: np.ndarray, dones: np.ndarray,
             follow: np.ndarray | None = None) -> Transitions | None:
        """Record one move of every game; returns the transitions whose backups are complete."""
        out: list[Transitions] = []
        dones = np.asarray(dones, dtype=bool)
        if follow is not None:
            cut = np.flatnonzero(~np.asarray(follow, dtype=bool) & (self.count > 0))
            if cut.size:
                out.append(self._flush(cut, True, obs, obs_mask))
                self.count[cut] = 0
        e = np.arange(len(actions))
        c = self.count
        self.obs[e, c], self.obs_mask[e, c], self.act[e, c] = obs, obs_mask, actions
        self.ret[e, c], self.length[e, c] = 0.0, 0
        c += 1
        live = self._slots[None, :] < c[:, None]
        self.ret += np.where(live, self._pows[self.length] * np.asarray(rewards, dtype=np.float64)[:, None], 0.0)
        self.length += live
        full = np.flatnonzero(~dones & (c == self.n))
        if full.size:  # the oldest move of these games has its n rewards: it leaves
            out.append(Transitions(self.obs[full, 0], self.obs_mask[full, 0], self.act[full, 0],
                                   self.ret[full, 0], self._pows[self.length[full, 0]], next_obs[full],
                                   next_mask[full]))
            for arr in (self.obs, self.obs_mask, self.act, self.ret, self.length):
                arr[full, :-1] = arr[full, 1:]
            c[full] -= 1
        ended = np.flatnonzero(dones)
        if ended.size:
            out.append(self._flush(ended, False, next_obs, next_mask))
            c[ended] = 0
        if not out:
            return None
        return out[0] if len(out) == 1 else Transitions.concat(out)


class ReplayBuffer:
    """Fixed-capacity circular buffer of transitions; the oldest are evicted first.

    ``obs_masks``: keep the legal moves of the positions moved from as well (networks
    whose encoding reads them need them).
    """

    def __init__(self, capacity: int, h_max: int, seed: int = 0, obs_masks: bool = False) -> None:
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.obs = np.zeros((capacity, h_max), dtype=np.uint8)
        self.obs_mask = np.zeros((capacity, 3 * h_max), dtype=bool) if obs_masks else None
        self.next_obs = np.zeros((capacity, h_max), dtype=np.uint8)
        self.next_mask = np.zeros((capacity, 3 * h_max), dtype=bool)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.returns = np.zeros(capacity, dtype=np.float32)
        self.factors = np.zeros(capacity, dtype=np.float32)
        self.rng = np.random.default_rng(seed)

    def add(self, t: Transitions) -> None:
        k = len(t)
        if k == 0:
            return
        idx = (self.pos + np.arange(k)) % self.capacity
        self.obs[idx], self.actions[idx], self.returns[idx] = t.obs, t.actions, t.returns
        self.next_obs[idx], self.next_mask[idx], self.factors[idx] = t.next_obs, t.next_mask, t.factors
        if self.obs_mask is not None:
            self.obs_mask[idx] = t.obs_mask
        self.pos = (self.pos + k) % self.capacity
        self.size = min(self.capacity, self.size + k)

    def sample(self, batch: int, mirror: bool = False) -> dict[str, np.ndarray | None]:
        """``batch`` transitions drawn uniformly; ``mirror``: each one as its mirror image with
        probability 1/2."""
        idx = self.rng.integers(0, self.size, size=batch)
        out = {"obs": self.obs[idx], "obs_mask": None if self.obs_mask is None else self.obs_mask[idx],
               "actions": self.actions[idx], "returns": self.returns[idx], "factors": self.factors[idx],
               "next_obs": self.next_obs[idx], "next_mask": self.next_mask[idx]}
        if mirror:
            flip = self.rng.random(batch) < 0.5
            for key, fn in (("obs", mirror_patterns), ("next_obs", mirror_patterns), ("obs_mask", mirror_masks),
                            ("next_mask", mirror_masks), ("actions", mirror_actions)):
                if out[key] is not None:
                    out[key] = np.where(flip.reshape(-1, *[1] * (out[key].ndim - 1)), fn(out[key]), out[key])
        return out
