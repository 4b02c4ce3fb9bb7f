"""The training toolkit's run machinery (issue #14), beside ``animateme.optim`` (LR schedule, EMA):

- :func:`rng_state` / :func:`set_rng_state`: a run's generator (a ``torch.Generator`` or a numpy
  ``Generator``) and the global (torch, numpy, python, cuda) RNG states as tensors and JSON
  strings, so a checkpoint holding them loads with ``weights_only=True`` and a resumed run
  continues on the same random stream;
- :class:`InterruptGuard`: Ctrl-C / SIGTERM set a flag (the loop finishes its step, saves and
  stops); a second Ctrl-C stops at once;
- :class:`MetricsLog`: a CSV metrics log with a fixed header, truncated to the resumed step (of
  one stage, for a log whose stages count their own steps);
- :class:`TrainingInterrupted`: raised by a loop after an interrupt, once its checkpoint is saved.

Checkpoints themselves are written atomically by ``utils.save_torch_atomic``.
"""
from __future__ import annotations

import csv
import json
import random
import signal as _signal
import sys
import threading
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

__all__ = ["rng_state", "set_rng_state", "InterruptGuard", "MetricsLog", "TrainingInterrupted"]


class TrainingInterrupted(KeyboardInterrupt):
    """Raised by a training loop after Ctrl-C / SIGTERM, once the checkpoint has been saved."""

    def __init__(self, checkpoint: Path, step: int):
        super().__init__(f"interrupted at step {step}; saved {checkpoint}")
        self.checkpoint = checkpoint
        self.step = step


# --------------------------------------------------------------------------------------------
# RNG state (all as tensors / JSON strings: weights_only-loadable)
# --------------------------------------------------------------------------------------------
def rng_state(gen: torch.Generator | np.random.Generator | None) -> dict:
    """The state of ``gen`` (a torch.Generator: "sampler"; a numpy Generator: "sampler_numpy", its
    bit generator's state as JSON; None: neither) and of the global torch / numpy / python (/ cuda)
    RNGs."""
    np_state = np.random.get_state()
    st = {
        "torch": torch.get_rng_state(),
        "numpy_key": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
        "numpy_meta": json.dumps([np_state[0], int(np_state[2]), int(np_state[3]), float(np_state[4])]),
        "python": json.dumps(_py_state_to_json(random.getstate())),
    }
    if isinstance(gen, np.random.Generator):
        st["sampler_numpy"] = json.dumps(gen.bit_generator.state)
    elif gen is not None:
        st["sampler"] = gen.get_state()
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state()
    return st


def _py_state_to_json(s):
    return [s[0], list(s[1]), s[2]]


def set_rng_state(st: dict, gen: torch.Generator | np.random.Generator | None) -> None:
    """Restore what :func:`rng_state` captured into ``gen`` (of the kind it was captured from)
    and the global RNGs."""
    if isinstance(gen, np.random.Generator):
        gen.bit_generator.state = json.loads(st["sampler_numpy"])
    elif gen is not None:
        gen.set_state(st["sampler"])
    torch.set_rng_state(st["torch"])
    meta = json.loads(st["numpy_meta"])
    np.random.set_state((meta[0], st["numpy_key"].numpy().astype(np.uint32), meta[1], meta[2], meta[3]))
    py = json.loads(st["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state(st["cuda"])


# --------------------------------------------------------------------------------------------
# Interrupt guard
# --------------------------------------------------------------------------------------------
class InterruptGuard:
    """``with InterruptGuard(...) as guard:``: SIGINT / SIGTERM set ``guard.stop`` (the loop
    finishes its step, saves, stops); a second SIGINT prints ``second_message()`` and raises
    KeyboardInterrupt at once. ``verbose`` prints the first-signal message (rank 0 only).
    Handlers are installed only on the main thread and restored on exit."""

    def __init__(self, verbose: bool = True, second_message: Callable[[], str] | None = None,
                 first_message: str = "stopping after this step and saving the checkpoint (Ctrl-C again to "
                                      "stop at once without saving)"):
        self.stop = False
        self.verbose = verbose
        self.first_message = first_message
        self.second_message = second_message
        self._old: dict = {}

    def _handler(self, signum, frame):  # noqa: ARG002
        if self.stop and signum == _signal.SIGINT:
            if self.second_message is not None:
                print(self.second_message(), file=sys.stderr, flush=True)
            raise KeyboardInterrupt
        self.stop = True
        if self.verbose:
            print(self.first_message, file=sys.stderr, flush=True)

    def __enter__(self) -> "InterruptGuard":
        if threading.current_thread() is threading.main_thread():
            for s in (_signal.SIGINT, _signal.SIGTERM):
                self._old[s] = _signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            _signal.signal(s, h)
        self._old = {}


# --------------------------------------------------------------------------------------------
# Metrics log
# --------------------------------------------------------------------------------------------
class MetricsLog:
    """A CSV log of rows under ``header`` (its first column the step, its ``time_column`` the
    elapsed seconds). :meth:`resume` drops the rows after a resumed step (a run killed after its
    last checkpoint) and returns the last elapsed time; :meth:`start` writes a fresh header.
    A log whose stages count their own steps names the stage column (``stage_column``): then
    ``resume(step, stage=...)`` drops only that stage's rows after ``step``."""

    def __init__(self, path: str | Path, header: Sequence[str], time_column: int = 4,
                 stage_column: int | None = None):
        self.path = Path(path)
        self.header = list(header)
        self.time_column = time_column
        self.stage_column = stage_column

    def resume(self, step: int, stage: str | None = None) -> float:
        """Drop the rows after ``step`` (of ``stage`` alone, when given; ``step=0``: all of that
        stage's rows) and return the elapsed time of the last row kept (of ``stage``)."""
        if not self.path.is_file():
            return 0.0
        with open(self.path, newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows or rows[0] != self.header:
            return 0.0
        if stage is not None and self.stage_column is None:
            raise ValueError("MetricsLog.resume(stage=...): this log has no stage column")

        def mine(r):
            return stage is None or r[self.stage_column] == stage

        kept = [r for r in rows[1:] if r and (not mine(r) or int(r[0]) <= step)]
        with open(self.path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(self.header)
            w.writerows(kept)
        own = [r for r in kept if mine(r)]
        return float(own[-1][self.time_column]) if own else 0.0

    def start(self) -> None:
        with open(self.path, "w", newline="") as fh:
            csv.writer(fh).writerow(self.header)

    def append(self, row: Sequence) -> None:
        with open(self.path, "a", newline="") as fh:
            csv.writer(fh).writerow(list(row))
