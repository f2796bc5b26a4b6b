"""Training metrics: a long-format CSV with CleanRL's names, and TensorBoard as an option."""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Any, Callable

__all__ = ["MetricsLog", "tensorboard_writer"]


class MetricsLog:
    """Long-format CSV (``step,games,wall_s,name,value``) with CleanRL's names; the same scalars to
    TensorBoard when ``tensorboard`` names a folder (the optional ``tensorboard`` extra).

    Names: ``charts/episodic_return``, ``charts/episodic_length``, ``charts/epsilon``,
    ``charts/SPS``, ``losses/td_loss``, ``losses/q_values``, the validator's ``eval/...``
    and, in versus play, ``charts/win_rate_vs_random`` and ``charts/win_rate_vs_pool``.
    A metrics file that cannot be opened or written (read-only folder, full disk) is
    reported once through ``warn`` and dropped: losing metrics never stops training.
    """

    def __init__(self, path: str | None, append: bool, warn: Callable[[str], None] = lambda _msg: None,
                 tensorboard: str | None = None) -> None:
        self._f = None
        self._tb = None
        self._warn = warn
        self._path = path
        self.start = time.perf_counter()
        if path:
            try:
                Path(path).parent.mkdir(parents=True, exist_ok=True)
                new = not (append and Path(path).exists())
                self._f = open(path, "a" if not new else "w", newline="")
                self._w = csv.writer(self._f)
                if new:
                    self._w.writerow(["step", "games", "wall_s", "name", "value"])
            except OSError as exc:
                self._drop(exc)
        if tensorboard:
            self._tb = tensorboard_writer(tensorboard)

    def _drop(self, exc: OSError) -> None:
        self._warn(f"metrics file {self._path} cannot be written ({exc.strerror or exc}); training goes on without it")
        if self._f is not None:
            try:
                self._f.close()
            except OSError:
                pass
        self._f = None

    def log(self, step: int, games: int, name: str, value: float) -> None:
        if self._f is not None:
            try:
                self._w.writerow([step, games, f"{time.perf_counter() - self.start:.3f}", name, f"{value:.6g}"])
            except OSError as exc:
                self._drop(exc)
        if self._tb is not None:
            self._tb.add_scalar(name, value, step)

    def _file_op(self, op: Callable[[Any], None]) -> None:
        """``op(file)``, dropping the file (with one warning) if the write fails."""
        if self._f is not None:
            try:
                op(self._f)
            except OSError as exc:
                self._drop(exc)

    def flush(self) -> None:
        self._file_op(lambda f: f.flush())

    def close(self) -> None:
        self._file_op(lambda f: f.close())
        self._f = None
        if self._tb is not None:
            self._tb.close()


def tensorboard_writer(folder: str | None = None) -> Any:
    """A TensorBoard ``SummaryWriter`` logging to ``folder`` (None: only check that one can be made);
    ``ValueError`` (one line) when the optional ``tensorboard`` package is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ValueError("TensorBoard logging needs the tensorboard package: pip install 'jenga-viz[tensorboard]'") \
            from None
    return SummaryWriter(folder) if folder is not None else None
