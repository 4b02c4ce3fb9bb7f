"""Benchmark of the data pipeline through preprocessing: synthesise -> read -> prepare -> save -> load.

Default: the 12-subject, 5,000-vertex synthetic dataset (12 expressions each), K = 40 frames.
Prints wall time and peak memory of every stage (tracemalloc peak of Python/numpy allocations
within the stage, and the process's peak RSS from resource.getrusage after it), throughput,
alignment accuracy figures, and ratios against targets. Everything is written to a temporary
directory that is removed at the end.

    python benchmarks/bench_data.py [--subjects 12] [--vertices 5000] [--frames 40]
"""
from __future__ import annotations

import argparse
import gc
import resource
import shutil
import sys
import tempfile
import time
import tracemalloc
import warnings
from pathlib import Path

PREPARE_TARGET_S = 60.0        # prepare of the default dataset on one CPU core
MEMORY_RATIO_TARGET = 2.0      # prepare's peak allocation / size of its output arrays


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # KiB on Linux


class Stage:
    rows: list[tuple[str, float, float, float]] = []

    def __init__(self, name: str):
        self.name = name

    def __enter__(self):
        gc.collect()
        tracemalloc.reset_peak()
        self.base = tracemalloc.get_traced_memory()[0]
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0
        self.peak_mb = (tracemalloc.get_traced_memory()[1] - self.base) / 2**20
        Stage.rows.append((self.name, self.seconds, self.peak_mb, rss_mb()))
        return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=12)
    ap.add_argument("--vertices", type=int, default=5000)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import numpy as np

    from animateme.data.coma import read_dataset
    from animateme.data.prepare import PrepareConfig, PreparedDataset, prepare_dataset
    from animateme.data.synthetic import synthesize_dataset

    tmp = Path(tempfile.mkdtemp(prefix="animateme_bench_prepare_"))
    tracemalloc.start()
    try:
        root = tmp / "coma"
        with Stage("synthesize"):
            meta = synthesize_dataset(root, subjects=args.subjects, seed=args.seed,
                                      vertices=args.vertices)
        disk_mb = sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 2**20
        with Stage("read (uncached)") as st_read:
            raw = read_dataset(root, cache=False)
        n_seq = len(raw.sequences)
        n_src = sum(int(s.frames.shape[0]) for s in raw.sequences)
        n_vert = int(raw.sequences[0].frames.shape[1])
        raw_mb = sum(s.frames.nbytes for s in raw.sequences) / 2**20
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UserWarning)
            with Stage("prepare") as st_prep:
                ds = prepare_dataset(raw, PrepareConfig(frames=args.frames, seed=args.seed))
        out_mb = (ds.deformations.nbytes + ds.neutral.nbytes) / 2**20
        del raw
        gc.collect()
        out = tmp / "prepared.npz"
        with Stage("save"):
            ds.save(out)
        file_mb = out.stat().st_size / 2**20
        with Stage("load"):
            back = PreparedDataset.load(out)
        assert np.array_equal(back.deformations, ds.deformations)
    finally:
        tracemalloc.stop()
        shutil.rmtree(tmp, ignore_errors=True)

    st = ds.stats
    rig = st["rigid"]
    truth = {(s["subject"], s["expression"]): s for s in meta["sequences"]}
    offs = np.array([a + 1 - truth[tuple(n.split("/"))]["apex_start"]
                     for n, a in zip(ds.names, ds.apex_frame)])
    applied = np.array([truth[tuple(n.split("/"))].get("head_rotation_deg_max", 0.0)
                        for n in ds.names])
    print(f"bench_prepare: {args.subjects} subjects, {n_vert} vertices, {n_seq} sequences, "
          f"{n_src} source frames ({n_src / n_seq:.1f}/sequence), K={args.frames}")
    print(f"{'stage':<18}{'wall s':>9}{'tracemalloc peak MiB':>22}{'peak RSS MiB':>14}")
    for name, sec, peak, rss in Stage.rows:
        print(f"{name:<18}{sec:>9.2f}{peak:>22.1f}{rss:>14.1f}")
    print(f"dataset on disk {disk_mb:.1f} MiB; raw frames in memory {raw_mb:.1f} MiB; "
          f"prepared arrays {out_mb:.1f} MiB; prepared file {file_mb:.1f} MiB")
    print(f"read: {n_src / st_read.seconds:.0f} frames/s")
    print(f"prepare: {ds.num_animations} animations ({len(st['skipped'])} skipped, "
          f"{len(caught)} warnings), {n_src / st_prep.seconds:.0f} source frames/s, "
          f"{st_prep.seconds / n_seq * 1e3:.1f} ms/sequence, template build "
          f"{st['template']['build_s']:.2f} s (levels {st['template']['levels']})")
    print(f"prepare time / target {PREPARE_TARGET_S:.0f} s = {st_prep.seconds / PREPARE_TARGET_S:.2f}")
    print(f"prepare peak / output size = {st_prep.peak_mb / out_mb:.2f} "
          f"(target <= {MEMORY_RATIO_TARGET}: ratio {st_prep.peak_mb / out_mb / MEMORY_RATIO_TARGET:.2f})")
    print(f"rigid motion removed: rotation mean {rig['rotation_deg_mean']:.3f} / max "
          f"{rig['rotation_deg_max']:.3f} deg (synthesiser applied max {applied.max():.3f}), "
          f"translation mean {rig['translation_mm_mean']:.3f} / max {rig['translation_mm_max']:.3f} mm;"
          f" alignment refits mean {rig['iterations_mean']:.2f}, max {rig['iterations_max']}")
    print(f"apex frame mean {st['apex_frame']['mean']:.1f} (min {st['apex_frame']['min']}, max "
          f"{st['apex_frame']['max']}); apex - synthetic apex_start: mean {offs.mean():+.1f}, "
          f"min {offs.min():+d}, max {offs.max():+d} frames; train/test subjects "
          f"{len(st['train_subjects'])}/{len(st['test_subjects'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
