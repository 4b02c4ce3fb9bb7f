"""Progress for the CLI: ``with progress_reporter(quiet) as report: ... report(stage, done, total)``.

On a terminal (stderr is a TTY) every stage gets a rich progress bar with done/total, elapsed time
and ETA; a stage reported again from 0 (the demo's sampling, once per expression) restarts its bar.
When stderr is not a terminal (a log file, a pipe) each stage prints plain lines instead: one when
it completes (with its time) and, for a long stage, one at most every 10 s while it runs (with
the ETA). ``quiet`` turns all of it off. Everything goes to stderr, so stdout keeps only the results.
"""
from __future__ import annotations

import contextlib
import sys
import time
from typing import Callable, Iterator

Report = Callable[[str, int, int], None]


def _quiet(stage: str, done: int, total: int) -> None:
    return None


def _fmt(seconds: float) -> str:
    seconds = max(0.0, seconds)
    return f"{seconds:.1f} s" if seconds < 60 else f"{int(seconds // 60)} min {int(seconds % 60):02d} s"


class PlainReporter:
    """The non-terminal form: plain lines on ``stream``."""

    def __init__(self, stream=None, every_s: float = 10.0, clock=time.perf_counter):
        self.stream = stream or sys.stderr
        self.every_s = float(every_s)
        self.clock = clock
        self.stages: dict[str, list] = {}  # stage -> [start time, last line time, last done]

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = self.clock()
        st = self.stages.get(stage)
        if st is None or done < st[2]:  # a new stage, or the same stage restarted
            st = self.stages[stage] = [now, now, 0]
        st[2] = done
        elapsed = now - st[0]
        if total and done >= total:
            print(f"{stage}: {done}/{total} done in {_fmt(elapsed)}", file=self.stream, flush=True)
            del self.stages[stage]  # a later report of this stage starts it again
        elif now - st[1] >= self.every_s and done > 0:
            st[1] = now
            eta = elapsed / done * (total - done) if total else float("nan")
            print(f"{stage}: {done}/{total or '?'} ({_fmt(elapsed)}, ETA {_fmt(eta)})", file=self.stream, flush=True)


@contextlib.contextmanager
def progress_reporter(quiet: bool = False, *, stream=None) -> Iterator[Report]:
    """Yield ``report(stage, done, total)``: rich bars on a terminal, plain lines otherwise, nothing
    with ``quiet``."""
    if quiet:
        yield _quiet
        return
    stream = stream or sys.stderr
    if not (hasattr(stream, "isatty") and stream.isatty()):
        yield PlainReporter(stream)
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
        TimeRemainingColumn

    tasks: dict[str, int] = {}
    with Progress(TextColumn("{task.description:<24}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("ETA"), TimeRemainingColumn(), console=Console(file=stream), transient=False) as bar:
        def report(stage: str, done: int, total: int) -> None:
            tid = tasks.get(stage)
            if tid is None:
                tid = tasks[stage] = bar.add_task(stage, total=total)
            elif done < bar.tasks[tid].completed:
                bar.reset(tid, total=total)
            bar.update(tid, completed=done, total=total)

        yield report
