"""Torch CPU threads for the commands that compute (``--threads N``).

OpenMP (libgomp in the torch CPU wheels) reads ``OMP_NUM_THREADS`` and ``OMP_WAIT_POLICY`` once,
when torch is first imported, so :func:`early_configure` runs at CLI start, before anything imports
torch: it takes ``--threads N`` from the command line (or :func:`default_threads`) into
``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` and sets ``OMP_WAIT_POLICY=PASSIVE`` unless the user's
environment says otherwise. With the default (active) policy every idle OpenMP thread spins
on each barrier before it sleeps; with another CPU-bound process on the machine those spinning
threads steal the cores the working ones need (benchmarks/bench_contention.py measures it).
``KMP_BLOCKTIME`` only applies to Intel's OpenMP runtime, which torch's wheels do not use.

Each command then calls :func:`set_threads` with its validated ``--threads`` value.
"""
from __future__ import annotations

import os
import sys
from typing import Sequence

from .errors import AnimateMeError

# all cores with the passive wait policy: the fastest both idle and beside another busy process
# (benchmarks/bench_contention.py; docs/NOTES.md "Measurements moved from code comments")
MAX_DEFAULT_THREADS = 8
_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
THREADS_HELP = "torch CPU threads, >= 1 (default: the cores, at most 8; OMP_NUM_THREADS if set)."


def default_threads() -> int:
    """The thread count used without ``--threads``: the cores this process may run on, at most
    ``MAX_DEFAULT_THREADS`` (the default model's batches gain little beyond)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(MAX_DEFAULT_THREADS, cores))


def check_threads(threads, flag: str = "--threads") -> int:
    """A thread count >= 1 as int, else a one-line user error naming ``flag``."""
    try:
        n = int(threads)
        ok = n == float(threads) and n >= 1
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise AnimateMeError(f"{flag}: expected an integer >= 1, found {threads!r}")
    return n


def _threads_from_argv(argv: Sequence[str]) -> int | None:
    args = list(argv)
    for i, a in enumerate(args):
        value = None
        if a == "--threads" and i + 1 < len(args):
            value = args[i + 1]
        elif a.startswith("--threads="):
            value = a.partition("=")[2]
        if value is not None:
            try:
                n = int(value)
            except ValueError:
                return None  # the command reports the bad value
            return n if n >= 1 else None
    return None


def openmp_env(argv: Sequence[str], environ) -> dict:
    """The OpenMP variables :func:`early_configure` sets for ``argv`` given the environment
    ``environ``: OMP_WAIT_POLICY=PASSIVE unless set; ``--threads N`` -> OMP_NUM_THREADS =
    MKL_NUM_THREADS = N, else the user's OMP_NUM_THREADS is kept, else :func:`default_threads`."""
    out = {}
    if not environ.get("OMP_WAIT_POLICY"):
        out["OMP_WAIT_POLICY"] = "PASSIVE"
    n = _threads_from_argv(argv)
    if n is None and environ.get("OMP_NUM_THREADS"):
        return out
    n = n or default_threads()
    out.update({k: str(n) for k in _ENV})
    return out


def early_configure(argv: Sequence[str] | None = None) -> None:
    """Set OpenMP's environment (:func:`openmp_env`) from ``argv`` before torch is imported
    (no-op once it is)."""
    if "torch" in sys.modules:
        return
    argv = sys.argv[1:] if argv is None else argv
    os.environ.update(openmp_env(argv, os.environ))


def _env_threads() -> int | None:
    try:
        n = int(os.environ.get("OMP_NUM_THREADS", ""))
    except ValueError:
        return None
    return n if n >= 1 else None


def set_threads(threads: int | None, flag: str = "--threads") -> int:
    """Validate ``threads`` and give torch that many intra-op threads; None = OMP_NUM_THREADS
    when set, else :func:`default_threads`. Returns the count."""
    n = (_env_threads() or default_threads()) if threads is None else check_threads(threads, flag)
    import torch

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
