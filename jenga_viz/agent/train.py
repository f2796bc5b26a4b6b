"""Deep Q-learning for Jenga, solo or versus: the seed's Appendix II, plus what the seed lacked.

Read top to bottom: :class:`Trainer` (its network, optimizer and checkpoints), its
:meth:`Trainer.run` loop (act -> step -> store -> learn -> log, in one screen, as CleanRL's
``dqn.py``), then the pieces the loop names: :class:`Schedule` (when to validate, snapshot and
stop), the learner (gradient updates as moves come in) and the progress output. Elsewhere:
the configuration and presets (:mod:`~jenga_viz.agent.config`), the metrics log
(:mod:`~jenga_viz.agent.metrics`, CleanRL's names), the games in banks
(:mod:`~jenga_viz.agent.collect`, :mod:`~jenga_viz.agent.play`), the network
(:mod:`~jenga_viz.agent.network`), the TD target (:mod:`~jenga_viz.agent.targets`), n-step
backups and replay (:mod:`~jenga_viz.agent.replay`), the validation score
(:mod:`~jenga_viz.agent.validate`) and checkpoints (:mod:`~jenga_viz.agent.checkpoint`).

The seed's framework: random moves until ``learning_starts``, then epsilon-greedy;
transitions go to a replay buffer of fixed capacity that evicts the oldest; mini-batches
are sampled from it; a target network is copied from the online one every
``target_update`` updates; invalid actions are masked with a large negative finite value.

The two modes are one loop with other parameters, not two copies:

* ``mode="solo"``: the seed's game (build the tallest tower); the reward is the seed's
  (section 5.3); a backup's factor is ``+gamma`` per move; validation is one greedy game
  (with the ``tuned`` and ``physics`` presets, also fixed random positions).
* ``mode="versus"``: the two-player game (who topples, or is left with only toppling
  moves, loses), by self-play; the reward is the outcome from the mover's view, every
  position is valued for the player to move, so a backup's factor is ``-gamma`` per ply
  (negamax); the learner's opponent is drawn per game from itself, the random player and
  past snapshots; backups are cut at moves that were not the current network's greedy
  choice; validation is the value kept on winning positions (scored by the solver).

Every count is in environment moves (``total_steps``, ``learning_starts``,
``eps_decay_steps``, ``eval_every``, ``snapshot_every``), in both modes.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from jenga_viz.agent.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from jenga_viz.agent.collect import Collector
from jenga_viz.agent.config import (DEFAULT_PRESET, MODE_DEFAULTS, MODES, PRESETS, SHARED_SOLO, VERSUS_MIN_LEVELS,
                                    TrainConfig, make_config)
from jenga_viz.agent.encoding import encode
from jenga_viz.agent.metrics import MetricsLog, tensorboard_writer
from jenga_viz.agent.network import QNetwork
from jenga_viz.agent.play import Games, PhysicsGames, RulesGames, Seats
from jenga_viz.agent.replay import ReplayBuffer
from jenga_viz.agent.targets import td_targets
from jenga_viz.agent.validate import GreedyGame, PhysicsGreedyGames, Validator, ValueKept

__all__ = ["TrainConfig", "MODES", "MODE_DEFAULTS", "PRESETS", "DEFAULT_PRESET", "SHARED_SOLO", "make_config",
           "MetricsLog", "tensorboard_writer", "Trainer", "VERSUS_MIN_LEVELS", "best_path"]


def _set_nice(n: int) -> None:
    if n > 0 and hasattr(os, "setpriority"):
        try:  # Linux: a thread id names just this thread
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, 0) + n)
        except OSError:
            pass


def make_games(cfg: TrainConfig) -> Games:
    """The games ``cfg`` trains on: the batched rules engine, or pybullet towers (in ``cfg.workers``
    worker processes, or Ray actors with ``cfg.ray``)."""
    kw = dict(game=cfg.mode, reward_preset=cfg.reward_preset, p_random_start=cfg.p_random_start, seed=cfg.seed)
    if cfg.physics == "rules":
        return RulesGames(cfg.num_envs, cfg.heights, cfg.h_max, cfg.stability, **kw)
    workers = cfg.workers or (1 if cfg.ray else 0)
    return PhysicsGames(cfg.num_envs, cfg.heights, cfg.h_max, cfg.stability, **kw, workers=workers,
                        backend="ray" if cfg.ray else "process", ray_address=cfg.ray, extract=cfg.extract,
                        careful=cfg.careful)


def make_validator(cfg: TrainConfig) -> Validator:
    """How ``cfg``'s network is scored: greedy games in the world it trains on (solo: the rules
    engine, or pybullet towers with fixed seeds), or the value kept (versus, by the solver)."""
    if cfg.mode == "solo":
        if cfg.physics == "pybullet":
            return PhysicsGreedyGames(cfg.levels, cfg.val_seeds, cfg.stability, cfg.reward_preset, cfg.val_positions,
                                      cfg.extract, cfg.careful)
        return GreedyGame(cfg.levels, cfg.stability, cfg.reward_preset, cfg.val_positions)
    return ValueKept(cfg.heights, cfg.val_per_height)


def best_path(out: str | os.PathLike) -> Path:
    """Where a pybullet run keeps its best-validated checkpoint beside ``out`` (the latest)."""
    out = Path(out)
    return out.with_name(f"{out.stem}-best{out.suffix}")


#: Options a resumed run must share with its checkpoint (they change what the values mean).
_RESUME_SAME = ("mode", "double", "n_step", "nstep_cut", "huber", "gamma", "reward_preset", "reward_scale",
                "stability", "target_clip")


def _rank(v: dict[str, Any]) -> tuple[float, float]:
    """How validations are ordered: the score, then the share of random positions played to the optimum."""
    return float(v["score"]), float(v.get("random_optimal_share", 0.0))


class Trainer:
    """A DQN training run, solo or versus; usable from a background thread.

    ``Trainer(config).run(stop_event, on_checkpoint=callable(path, metadata))`` trains until
    ``total_steps`` moves, the stop event, or (with ``stop_at_optimum``) a validation at
    the best score there is. Every ``eval_every`` moves it validates and writes a
    checkpoint to ``config.out`` atomically. ``resume``: continue from a checkpoint (its
    network, target network and optimizer state when it has them, its step, game and
    update counts, so the epsilon schedule, a function of the step, carries on; the
    replay buffer and the opponent pool restart, the pool from the resumed network).
    ``init``: start from a checkpoint's weights only, all counts at zero. ``games`` and
    ``validator`` replace what the config would build (the rules engine or pybullet; the
    mode's validation).
    """

    def __init__(self, config: TrainConfig, resume: str | os.PathLike | None = None, progress: bool = False,
                 init: str | os.PathLike | None = None, games: Games | None = None,
                 validator: Validator | None = None) -> None:
        config.validate()
        if resume is not None and init is not None:
            raise ValueError("resume and init both name a starting point: give one")
        self.cfg = config
        self.progress = progress
        self.step = 0
        self.games_played = 0
        self.updates = 0
        self.best_score: float | None = None
        self.best_rank: tuple[float, float] | None = None  #: the best validation's :func:`_rank`
        self.last_validation: dict[str, Any] | None = None
        self.history: list[dict[str, Any]] = []
        self._games = games
        torch.manual_seed(config.seed)
        self.net = QNetwork(config.net_config())
        self.target = QNetwork(self.net.cfg)
        params = list(self.net.parameters())
        # fused (Adam) / foreach (RMSprop): the same update rule in fewer, larger CPU kernels.
        self.opt: torch.optim.Optimizer = (torch.optim.Adam(params, lr=config.lr, fused=True)
                                           if config.optimizer == "adam"
                                           else torch.optim.RMSprop(params, lr=config.lr, foreach=True))
        start = resume if resume is not None else init
        #: Where the weights started: ``"none"`` (from scratch) or the ``--init`` checkpoint (a resumed
        #: run keeps its checkpoint's record).
        self.init: Any = "none"
        restored_target = False
        if start is not None:
            restored_target = self._restore(start, counts=resume is not None)
        if not restored_target:
            self.target.load_state_dict(self.net.state_dict())
        self.target.eval()
        self.validator = validator or make_validator(config)
        self.optimum = self.validator.optimum

    def _restore(self, path: str | os.PathLike, counts: bool) -> bool:
        """Load ``path`` into this run; returns whether it held a target network."""
        ck = read_checkpoint(path, kind=self.cfg.mode)
        if ck.net.cfg != self.net.cfg:
            theirs, ours = ck.metadata["network"], self.net.cfg.to_json()
            flag = "--resume" if counts else "--init"
            if self.cfg.mode == "solo" and theirs.get("levels") != ours.get("levels"):
                raise CheckpointError(f"checkpoint {path} was trained for {theirs.get('levels')} levels, not "
                                      f"{ours.get('levels')}: pass --levels {theirs.get('levels')}, or drop {flag}")
            differ = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
            raise CheckpointError(f"checkpoint {path} has another architecture than this run (differs in "
                                  f"{', '.join(f'{k}: {theirs.get(k)} vs {ours.get(k)}' for k in differ)}): use the "
                                  f"same --dir/--heu/--preset, or drop {flag}")
        self.net.load_state_dict(ck.net.state_dict())
        if not counts:
            self.init = {"checkpoint": Path(path).name, "trained_on": ck.metadata.get("trained_on"),
                         "step": ck.metadata.get("step"), "init": ck.metadata.get("init")}
            return False
        self.init = ck.metadata.get("init", "none")
        mine, theirs = self.cfg.options(), ck.metadata.get("options") or {}
        differ = [k for k in _RESUME_SAME if k in theirs and theirs[k] != mine[k]]
        if differ:
            raise CheckpointError(f"checkpoint {path} was trained with other options ({', '.join(differ)}): "
                                  "resume with the same preset and options")
        self.step = int(ck.metadata.get("step") or 0)
        self.games_played = int(ck.metadata.get("games") or 0)
        self.updates = int(ck.metadata.get("updates") or 0)
        self.best_score = ck.metadata.get("validation_score")
        if self.best_score is not None:
            self.best_rank = _rank({"score": self.best_score, **(ck.metadata.get("validation_details") or {})})
        if ck.optimizer is not None and ck.optimizer.get("class") == type(self.opt).__name__:
            try:
                state = {"state": ck.optimizer["state"], "param_groups": ck.optimizer["param_groups"]}
                self.opt.load_state_dict(state)
                for group in self.opt.param_groups:  # the run's learning rate, not the checkpoint's
                    group["lr"] = self.cfg.lr
            except (ValueError, KeyError, TypeError, RuntimeError) as exc:
                raise CheckpointError(f"checkpoint {path} has an optimizer state that does not fit ({exc})") from None
        if ck.target is not None:
            self.target.load_state_dict(ck.target)
            return True
        return False

    # -- pieces ---------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        """What a checkpoint of this run records beside the weights."""
        v = self.last_validation or {}
        return {"heights": self.cfg.heights, "options": self.cfg.options(), "step": self.step,
                "games": self.games_played, "updates": self.updates, "epsilon": self.cfg.epsilon(self.step),
                "validation_score": v.get("score"), "validation": self.validator.description,
                "validation_details": {k: val for k, val in v.items() if k != "score" and isinstance(val, (int, float))},
                "optimum": self.optimum, "stability": self.cfg.stability, "trained_on": self.cfg.physics,
                "init": self.init,
                "validated_on": getattr(self.validator, "world", "rules"),
                **({"validation_seeds": list(self.validator.seeds)}  # type: ignore[attr-defined]
                   if getattr(self.validator, "world", "rules") == "pybullet" else {})}

    def save(self, path: str | os.PathLike | None = None) -> Path:
        """Write the checkpoint (weights, target network, optimizer state, metadata) to ``path`` (``config.out``)."""
        assert self.cfg.out is not None
        return save_checkpoint(path or self.cfg.out, self.net, self.metadata(), kind=self.cfg.mode, target=self.target,
                               optimizer=self.opt)

    def update(self, batch: dict[str, np.ndarray | None]) -> tuple[float, float]:
        """One gradient step on a sampled mini-batch; returns (loss, mean Q of the actions taken)."""
        cfg, ncfg = self.cfg, self.net.cfg
        obs, nxt = batch["obs"], batch["next_obs"]
        n = len(batch["actions"])
        masks = np.concatenate([batch["obs_mask"], batch["next_mask"]]) if ncfg.needs_masks else None
        enc = encode(np.concatenate([obs, nxt]), ncfg, masks)
        # Gradients flow through the positions moved from only: the next positions' values
        # (the target network's, and the online network's choice for Double DQN) are constants.
        q = self.net(enc.take(slice(None, n))).gather(1, torch.from_numpy(batch["actions"])[:, None]).squeeze(1)
        with torch.no_grad():
            nxt_enc = enc.take(slice(n, None))
            next_q_target = self.target(nxt_enc)
            y = td_targets(torch.from_numpy(batch["returns"]), torch.from_numpy(batch["factors"]),
                           torch.from_numpy(batch["next_mask"]), next_q_target,
                           self.net(nxt_enc) if cfg.double else None, cfg.target_clip or None)
        loss = F.smooth_l1_loss(q, y) if cfg.huber else 0.5 * F.mse_loss(q, y)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), cfg.grad_clip)
        self.opt.step()
        self.updates += 1
        if self.updates % cfg.target_update == 0:
            self.target.load_state_dict(self.net.state_dict())
        return float(loss.detach()), float(q.detach().mean())

    def validate(self) -> dict[str, Any]:
        result = self.validator.validate(self.net)
        self.last_validation = result
        return result

    # -- the loop -------------------------------------------------------------------
    def run(self, stop_event: threading.Event | None = None,
            on_checkpoint: Callable[[Path, dict[str, Any]], None] | None = None,
            on_warning: Callable[[str], None] | None = None) -> dict[str, Any]:
        """Train; returns a summary (steps, games, updates, last validation, best score, wall seconds, warnings).

        act -> step -> store -> learn -> log, one bank's step at a time (:class:`Collector`); the
        :class:`Schedule` says when to validate, snapshot and stop. A checkpoint or metrics write that
        fails (full disk, read-only folder) is a warning (``on_warning``, else stderr): the previous
        checkpoint stays intact and training goes on.
        """
        cfg, stop_event = self.cfg, stop_event or threading.Event()
        old_threads = torch.get_num_threads()
        torch.set_num_threads(cfg.threads)
        _set_nice(cfg.nice)
        rng = np.random.default_rng(cfg.seed + 1 + 7919 * self.step)
        collector = Collector(self._games or make_games(cfg), cfg, self.net, rng)
        buf = ReplayBuffer(cfg.buffer_size, collector.games.h_max, seed=cfg.seed + 2, obs_masks=self.net.cfg.needs_masks)
        # The clock starts once the towers are built (pybullet workers take a while to start).
        out = _RunOutput(self.step, cfg.total_steps, self.progress, on_warning, f"train {cfg.mode} {cfg.levels} levels")
        log = MetricsLog(cfg.metrics, append=self.step > 0, warn=out.warn, tensorboard=cfg.tensorboard)
        schedule = Schedule(cfg, self.step, self.games_played)
        learner = _Learner(self, buf, log, len(collector.banks))
        start_step, reached = self.step, False
        self.net.train()
        try:
            for got in collector.collect(lambda: schedule.moves_left(self.step, self.games_played, stop_event),
                                         lambda: cfg.epsilon(self.step)):
                if got.transitions is not None:                                   # store
                    buf.add(got.transitions)
                self.step += got.moves
                for _i, moves, ret, _fell in got.finished:                        # log
                    self.games_played += 1
                    log.log(self.step, self.games_played, "charts/episodic_return", ret)
                    log.log(self.step, self.games_played, "charts/episodic_length", moves)
                learner.learn(got.eps, start_step, out.started)                   # learn
                if schedule.snapshot_due(self.step):
                    collector.snapshot()
                out.advance(got.moves)
                if schedule.eval_due(self.step, self.games_played, stop_event):
                    reached = self._validate_and_save(log, out, got.eps, learner.loss, collector.seats[0],
                                                      on_checkpoint)
                    if reached or schedule.stops(self.games_played, stop_event):  # the step in flight is dropped
                        break
        finally:
            out.close()
            log.close()
            collector.close()
            torch.set_num_threads(old_threads)
        return {"mode": cfg.mode, "steps": self.step, "games": self.games_played, "updates": self.updates,
                "validation": self.last_validation, "best_score": self.best_score, "optimum": self.optimum,
                "reached_optimum": reached, "wall_s": time.perf_counter() - out.started, "warnings": out.warnings,
                "validated_on": getattr(self.validator, "world", "rules"),
                **({"best_checkpoint": str(best_path(cfg.out))} if cfg.out and cfg.physics == "pybullet" else {})}

    def _validate_and_save(self, log: MetricsLog, out: "_RunOutput", eps: float, loss: float, seats: Seats,
                           on_checkpoint: Callable[[Path, dict[str, Any]], None] | None) -> bool:
        """Validate, log, checkpoint; returns whether the run may stop at the optimum."""
        cfg = self.cfg
        v = self.validate()
        self.history.append({"step": self.step, "games": self.games_played, **v})
        for name, value in v.items():
            if name.startswith("eval/"):
                log.log(self.step, self.games_played, name, float(value))
        if cfg.mode == "versus":
            log.log(self.step, self.games_played, "charts/win_rate_vs_random", seats.win_rate(Seats.RANDOM))
            log.log(self.step, self.games_played, "charts/win_rate_vs_pool", seats.win_rate(2))
        log.flush()
        score = v["score"]
        out.show(f"{score}/{self.optimum}" if cfg.mode == "solo" else f"{score:.3f}", eps, loss)
        rank = _rank(v)
        better = self.best_rank is None or rank >= self.best_rank
        if better:
            self.best_score, self.best_rank = score, rank
        if cfg.out:
            try:
                path = self.save()
                if better and cfg.physics == "pybullet":  # keep the best by the pybullet score
                    self.save(best_path(cfg.out))
            except OSError as exc:
                out.warn(f"checkpoint {cfg.out} could not be written ({exc.strerror or exc}); "
                         f"the previous one is intact and training goes on")
            else:
                if on_checkpoint is not None:
                    on_checkpoint(path, self.metadata())
        return cfg.stop_at_optimum and self.at_optimum(v) and self.updates >= cfg.min_updates

    def at_optimum(self, v: dict[str, Any]) -> bool:
        """Whether validation ``v`` is at the best score there is (solo with ``val_positions``:
        and played at least ``val_bar`` of the random positions to the optimum)."""
        if self.optimum is None or v["score"] < self.optimum:
            return False
        return v.get("random_optimal_share", 1.0) >= self.cfg.val_bar


class Schedule:
    """When a run validates (every ``eval_every`` moves, or ``eval_every_episodes`` games), adds a
    snapshot to the opponent pool, and stops (``total_steps``, ``total_episodes``, the stop event)."""

    def __init__(self, cfg: TrainConfig, step: int, games: int) -> None:
        self.cfg = cfg
        self.next_eval = (step // cfg.eval_every + 1) * cfg.eval_every
        self.next_snapshot = (step // cfg.snapshot_every + 1) * cfg.snapshot_every
        self.by_games = cfg.eval_every_episodes > 0
        self.next_eval_games = (games // max(cfg.eval_every_episodes, 1) + 1) * cfg.eval_every_episodes

    def out_of_games(self, games: int) -> bool:
        return bool(self.cfg.total_episodes) and games >= self.cfg.total_episodes

    def moves_left(self, step: int, games: int, stop_event: threading.Event) -> int:
        """Moves the run may still start (0 once it must stop)."""
        if stop_event.is_set() or self.out_of_games(games):
            return 0
        return self.cfg.total_steps - step

    def snapshot_due(self, step: int) -> bool:
        if step < self.next_snapshot:
            return False
        self.next_snapshot += self.cfg.snapshot_every
        return True

    def eval_due(self, step: int, games: int, stop_event: threading.Event) -> bool:
        """A validation is due (it also is when the run is about to stop); advances the schedule."""
        due = games >= self.next_eval_games if self.by_games else step >= self.next_eval
        if not (due or self.stops(games, stop_event) or step >= self.cfg.total_steps):
            return False
        while self.next_eval <= step:
            self.next_eval += self.cfg.eval_every
        while self.by_games and self.next_eval_games <= games:
            self.next_eval_games += self.cfg.eval_every_episodes
        return True

    def stops(self, games: int, stop_event: threading.Event) -> bool:
        """The run stops after this validation (the episode limit or the stop event)."""
        return self.out_of_games(games) or stop_event.is_set()


class _Learner:
    """Gradient updates as moves come in: ``updates_per_step`` per ``num_envs`` moves, shared by the
    banks, once ``learning_starts`` moves are made and the buffer holds enough; logs their losses."""

    def __init__(self, trainer: Trainer, buf: ReplayBuffer, log: MetricsLog, banks: int) -> None:
        cfg = trainer.cfg
        self.trainer, self.buf, self.log, self.banks = trainer, buf, log, banks
        self.min_fill = max(cfg.batch_size, min(cfg.learning_starts, cfg.buffer_size // 2))
        self.owed = 0.0
        self.loss = float("nan")
        self.losses: list[float] = []
        self.qs: list[float] = []

    def learn(self, eps: float, start_step: int, started: float) -> None:
        t, cfg = self.trainer, self.trainer.cfg
        if t.step < cfg.learning_starts or self.buf.size < self.min_fill:
            return
        self.owed += cfg.updates_per_step / self.banks
        due = int(self.owed)
        self.owed -= due
        for _ in range(due):
            self.loss, qmean = t.update(self.buf.sample(cfg.batch_size, cfg.mirror))
            self.losses.append(self.loss)
            self.qs.append(qmean)
        if due and t.updates % 100 < due:
            for name, value in (("losses/td_loss", float(np.mean(self.losses))),
                                ("losses/q_values", float(np.mean(self.qs))), ("charts/epsilon", eps),
                                ("charts/SPS", (t.step - start_step) / max(time.perf_counter() - started, 1e-9))):
                self.log.log(t.step, t.games_played, name, value)
            self.losses.clear()
            self.qs.clear()


class _RunOutput:
    """A run's progress bar and warnings (each warning once: a full disk stays full)."""

    def __init__(self, step: int, total: int, progress: bool, on_warning: Callable[[str], None] | None,
                 desc: str) -> None:
        self.warnings: list[str] = []
        self.on_warning = on_warning
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=min(step, total), unit="move", dynamic_ncols=True, desc=desc)
        self.started = time.perf_counter()

    def warn(self, message: str) -> None:
        if message in self.warnings:
            return
        self.warnings.append(message)
        if self.on_warning is not None:
            self.on_warning(message)
        elif self.bar is not None:
            self.bar.write(f"warning: {message}", file=sys.stderr)
        else:
            print(f"warning: {message}", file=sys.stderr, flush=True)

    def advance(self, moves: int) -> None:
        if self.bar is not None:
            self.bar.update(min(moves, self.bar.total - self.bar.n))

    def show(self, score: str, eps: float, loss: float) -> None:
        if self.bar is not None:
            self.bar.set_postfix(score=score, eps=f"{eps:.2f}", loss=f"{loss:.3g}", refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
