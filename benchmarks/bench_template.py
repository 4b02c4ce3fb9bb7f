"""Benchmark: Template.build on ~5,000-vertex face-sized meshes, plus PLY reading speed.

Run: python benchmarks/bench_template.py [--repeats 3]

Targets (measured in the same run, printed as ratios):
- Template.build of a ~5k-vertex mesh < 5 s.
- a binary PLY read (5k vertices) fast enough that 17,000 files take < 60 s (3.5 ms / file).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

BUILD_TARGET_S = 5.0
READ_TARGET_MS = 60.0 / 17000 * 1000.0  # 3.53 ms per file


def face_grid(n: int = 71, width: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """A 0.15 m wide open grid bent into a face-like surface (nose bump, curved cheeks)."""
    xs, ys = np.meshgrid(np.linspace(-width / 2, width / 2, n), np.linspace(-width / 2, width / 2, n))
    x, y = xs.ravel(), ys.ravel()
    z = -6.0 * (x**2 + 0.5 * y**2) + 0.025 * np.exp(-((x / 0.012) ** 2 + (y / 0.03) ** 2))
    v = np.stack([x, y, z], 1).astype(np.float32)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int64)
    return v, f


def sphere_cap() -> tuple[np.ndarray, np.ndarray]:
    """Front half of an icosphere (radius 0.075 m), ~5.1k vertices, with a boundary."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=5, radius=0.075)
    keep = m.vertices[:, 2] > -0.002
    fk = keep[m.faces].all(axis=1)
    sub = m.submesh([np.flatnonzero(fk)], append=True, only_watertight=False)
    return np.asarray(sub.vertices, np.float32), np.asarray(sub.faces, np.int64)


def synthetic_face():
    try:
        from animateme.data.synthetic_face import make_face_template
    except Exception:  # module not there (yet)
        return None
    try:
        t = make_face_template(5000)
        return np.asarray(t.vertices, np.float32), np.asarray(t.faces, np.int64)
    except Exception as exc:  # pragma: no cover - depends on another module
        print(f"  (synthetic face unavailable: {exc})")
        return None


def bench_build(name: str, v: np.ndarray, f: np.ndarray, repeats: int) -> float:
    from animateme.mesh import Template
    from animateme.mesh.hierarchy import build_hierarchy
    from animateme.mesh.spirals import compute_spirals

    times = []
    t = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        t = Template.build(v, f)
        times.append(time.perf_counter() - t0)
    best = min(times)
    t0 = time.perf_counter()
    lv, lf, _, _ = build_hierarchy(v, f, (4, 4, 4, 4))
    t_h = time.perf_counter() - t0
    t0 = time.perf_counter()
    compute_spirals(f, len(v), 9, vertices=v)
    t_s0 = time.perf_counter() - t0
    ext = v.max(0) - v.min(0)
    print(f"\n[{name}] N={len(v)} F={len(f)} extent={np.round(ext * 1000).astype(int).tolist()} mm")
    print(f"  Template.build: best {best:.3f} s of {repeats} (all: {', '.join(f'{x:.3f}' for x in times)})"
          f"  -> {best / BUILD_TARGET_S:.3f} x target {BUILD_TARGET_S:.0f} s")
    print(f"    hierarchy {t_h:.3f} s, level-0 spirals {t_s0 * 1000:.1f} ms")
    print(f"  level vertices: {t.level_sizes}  faces: {[len(x) for x in t.level_faces]}")
    for e in t.reconstruction_error():
        print(f"  level {e['level']} ({e['n_vertices']:5d} v): ||U D V - V|| mean {e['mean_mm']:.3f} mm,"
              f" max {e['max_mm']:.3f} mm")
    return best


def bench_read(v: np.ndarray, f: np.ndarray, n_files: int = 200) -> None:
    from animateme.mesh import read_mesh, write_mesh
    from animateme.mesh.io import read_ply_vertices

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as d:
        paths = []
        for i in range(n_files):
            p = Path(d) / f"f{i:04d}.ply"
            write_mesh(p, v + rng.normal(scale=1e-4, size=v.shape).astype(np.float32), f)
            paths.append(p)
        t0 = time.perf_counter()
        for p in paths:
            read_mesh(p)
        full = (time.perf_counter() - t0) / n_files * 1000
        t0 = time.perf_counter()
        for p in paths:
            read_ply_vertices(p, expected_n=len(v))
        fast = (time.perf_counter() - t0) / n_files * 1000
        import trimesh

        t0 = time.perf_counter()
        for p in paths[:50]:
            trimesh.load(p, process=False)
        tm = (time.perf_counter() - t0) / 50 * 1000
    print(f"\n[PLY read] binary, N={len(v)} F={len(f)}, {n_files} files (page cache warm)")
    print(f"  read_mesh:         {full:.3f} ms/file -> 17,000 files {full * 17:.1f} s"
          f" ({full / READ_TARGET_MS:.3f} x target {READ_TARGET_MS:.2f} ms)")
    print(f"  read_ply_vertices: {fast:.3f} ms/file -> 17,000 files {fast * 17:.1f} s"
          f" ({fast / READ_TARGET_MS:.3f} x target)")
    print(f"  (trimesh.load for comparison: {tm:.3f} ms/file)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    meshes = [("face-grid 71x71", *face_grid()), ("sphere cap", *sphere_cap())]
    sf = synthetic_face()
    if sf is not None:
        meshes.append(("synthetic face", *sf))
    worst = 0.0
    for name, v, f in meshes:
        worst = max(worst, bench_build(name, v, f, args.repeats))
    bench_read(*meshes[0][1:])
    print(f"\nworst Template.build: {worst:.3f} s = {worst / BUILD_TARGET_S:.3f} x target ({BUILD_TARGET_S:.0f} s)")


if __name__ == "__main__":
    main()
