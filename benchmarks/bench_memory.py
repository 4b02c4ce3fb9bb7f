"""Benchmark: resident memory over many ``animateme.generate`` calls in one Python process.

A notebook or a service calls the API again and again. The documented call loads the shipped
model each time (``checkpoint=None``) and writes outputs; this runs that ``--calls`` times (default
200) and prints the resident set size (RSS, from /proc/self/statm) after the 1st, 10th, ... call
and the growth from the 10th call to the last (target: within 50 MB). Every 2nd call writes the
per-frame meshes, animation.npz and animation.glb to a fresh folder (deleted afterwards); every
20th also renders the MP4/GIF previews.

    OMP_NUM_THREADS=1 python benchmarks/bench_memory.py            # ~2-3 min on a loaded 2-core box
    python benchmarks/bench_memory.py --calls 50 --frames 4
"""
from __future__ import annotations

import argparse
import gc
import os
import shutil
import tempfile
import time
from pathlib import Path


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2 ** 20


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--steps", type=int, default=3, help="DDIM steps per call")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    import animateme

    tmp = Path(tempfile.mkdtemp(prefix="bench_memory_"))
    marks: dict[int, float] = {}
    t0 = time.perf_counter()
    try:
        for i in range(1, args.calls + 1):
            out = tmp / f"o{i}" if i % 2 == 0 else None
            formats = ("ply", "npz", "glb") + (("mp4", "gif") if i % 20 == 0 else ())
            animateme.generate(None, "high_smile", 1.0, frames=args.frames, sampler="ddim", steps=args.steps,
                               seed=i, builtin_seed=i % 3, out=out, formats=formats, render_size=96)
            if out is not None:
                shutil.rmtree(out)
            if i in (1, 10) or i % 25 == 0 or i == args.calls:
                gc.collect()
                marks[i] = rss_mb()
                print(f"call {i:4d}: RSS {marks[i]:7.1f} MB  ({time.perf_counter() - t0:6.1f} s)", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base = marks.get(10, marks[min(marks)])
    last = marks[max(marks)]
    print(f"growth from call 10 to call {max(marks)}: {last - base:+.1f} MB "
          f"({(last - base) / max(max(marks) - 10, 1) * 1024:+.1f} KB per call); target within 50 MB")
    return 0 if last - base <= 50 else 1


if __name__ == "__main__":
    raise SystemExit(main())
