"""Torch CPU threads for the commands that compute (``--threads N``).

OpenMP (libgomp in the torch CPU wheels) reads ``OMP_NUM_THREADS``, ``OMP_WAIT_POLICY`` and
``GOMP_SPINCOUNT`` once, when torch is first imported, so :func:`early_configure` runs at CLI
start, before anything imports torch, and chooses them from what the machine is doing then
(:func:`other_load`, the cores' worth of CPU time other processes used over 0.1 s):

- **idle** (other processes use less than half a core): all cores (``default_threads``) with
  libgomp's spin-then-sleep wait and a short spin (``GOMP_SPINCOUNT``), the fastest on an idle
  machine (a 40-frame pass of the default model 85-91 ms with 2 threads against 148 ms with the
  passive policy, which is no faster than 1 thread; a training step 155 against 72 frames/s);
- **busy**: as many threads as the cores left free (1 on a 2-core machine) with
  ``OMP_WAIT_POLICY=PASSIVE``: spinning OpenMP threads would steal the cores the working ones need
  (beside one busy process 2 spinning threads were 2.5x slower than 1 thread; the passive policy
  is no faster than 1 thread either). ``benchmarks/bench_contention.py`` measures both;
- unknown (no ``/proc/stat``): the passive policy with all cores, the safe choice.

``--threads N`` fixes the count (the wait policy still follows the load); the user's own
``OMP_NUM_THREADS`` / ``OMP_WAIT_POLICY`` / ``GOMP_SPINCOUNT`` are kept. ``KMP_BLOCKTIME`` only
applies to Intel's OpenMP runtime, which torch's wheels do not use.

Each command then calls :func:`set_threads` with its validated ``--threads`` value.
"""
from __future__ import annotations

import os
import sys
from typing import Sequence

from .errors import AnimateMeError

# the default model's batches gain little beyond 8 threads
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


IDLE_BELOW = 0.5  # other processes' load (cores) under which the machine counts as idle
IDLE_SPINCOUNT = "10000"  # libgomp's spin before sleeping when idle (its default: 300,000)


def other_load(interval: float = 0.1) -> float | None:
    """The cores' worth of CPU time the machine's processes used over ``interval`` seconds, read
    from ``/proc/stat`` (this process sleeps meanwhile); None where it cannot be read."""
    import time

    def snap():
        with open("/proc/stat", encoding="ascii") as fh:
            vals = [int(v) for v in fh.readline().split()[1:]]
        idle = vals[3] + (vals[4] if len(vals) > 4 else 0)  # idle + iowait
        return sum(vals[:8]), idle

    try:
        t0, i0 = snap()
        time.sleep(interval)
        t1, i1 = snap()
    except (OSError, ValueError, IndexError):
        return None
    total = t1 - t0
    if total <= 0:
        return None
    return (1.0 - (i1 - i0) / total) * (os.cpu_count() or 1)


def openmp_env(argv: Sequence[str], environ, load: float | None = None) -> dict:
    """The OpenMP variables :func:`early_configure` sets for ``argv`` given the environment
    ``environ`` and the other processes' ``load`` (cores, :func:`other_load`; None = unknown):
    idle (``load < IDLE_BELOW``): no wait policy (libgomp's spin-then-sleep) with
    ``GOMP_SPINCOUNT = IDLE_SPINCOUNT``, all cores; busy: ``OMP_WAIT_POLICY=PASSIVE`` and the cores
    left free (at least 1); unknown: PASSIVE, all cores. ``--threads N`` -> OMP_NUM_THREADS =
    MKL_NUM_THREADS = N; the user's own variables are kept."""
    out = {}
    idle = load is not None and load < IDLE_BELOW
    if not environ.get("OMP_WAIT_POLICY"):
        if idle:
            if not environ.get("GOMP_SPINCOUNT"):
                out["GOMP_SPINCOUNT"] = IDLE_SPINCOUNT
        else:
            out["OMP_WAIT_POLICY"] = "PASSIVE"
    n = _threads_from_argv(argv)
    if n is None and environ.get("OMP_NUM_THREADS"):
        return out
    if n is None:
        n = default_threads()
        if load is not None and not idle:
            n = max(1, min(n, int(round((os.cpu_count() or 1) - load))))
    out.update({k: str(n) for k in _ENV})
    return out


def early_configure(argv: Sequence[str] | None = None) -> None:
    """Set OpenMP's environment (:func:`openmp_env`) from ``argv`` before torch is imported
    (no-op once it is)."""
    if "torch" in sys.modules:
        return
    argv = sys.argv[1:] if argv is None else argv
    fixed = bool(os.environ.get("OMP_WAIT_POLICY")) and (
        _threads_from_argv(argv) is not None or bool(os.environ.get("OMP_NUM_THREADS")))
    # the 0.1 s load probe only where its answer is used (policy and count both given: it is not)
    os.environ.update(openmp_env(argv, os.environ, None if fixed else other_load()))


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
