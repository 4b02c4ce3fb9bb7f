"""Benchmark the export path: render ms/frame (5k-vertex face-like mesh, 256x256) and the wall time
of a 40-frame export (render + MP4 + GIF + GLB). Run: python benchmarks/bench_render.py"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from animateme.export.gltf import write_animated_glb
from animateme.export.render import camera_for, render_meshes, write_video

TARGET_MS = 30.0


def face_like_mesh(n_side: int = 71):
    """A closed-front, face-sized height field: [n_side², 3] metres (5041 vertices, 9800 faces)."""
    try:  # the real procedural face, when the data package provides it
        from animateme.data.synthetic import builtin_neutral

        v, f = builtin_neutral(subject=0, seed=0, vertices=5000)
        return np.asarray(v, np.float32), np.asarray(f, np.int64), "data.synthetic.builtin_neutral"
    except Exception:  # noqa: BLE001
        pass
    u = np.linspace(-1, 1, n_side)
    x, y = np.meshgrid(u, u)
    r2 = x**2 + (y / 1.25) ** 2
    z = 0.6 * np.sqrt(np.clip(1 - 0.8 * r2, 0, None)) + 0.12 * np.exp(-((x / 0.18) ** 2 + ((y + 0.05) / 0.35) ** 2))
    v = np.stack([x * 0.075, y * 0.1, z * 0.08], -1).reshape(-1, 3).astype(np.float32)
    i = np.arange(n_side - 1)
    ii, jj = np.meshgrid(i, i)
    a = (jj * n_side + ii).ravel()
    f = np.concatenate([np.stack([a, a + 1, a + n_side + 1], 1), np.stack([a, a + n_side + 1, a + n_side], 1)])
    return v, f.astype(np.int64), "height field"


def main() -> None:
    v, f, src = face_like_mesh()
    k = 40
    t = np.linspace(0, 1, k, dtype=np.float32)
    frames = v[None] + t[:, None, None] * np.array([0, 0.004, 0.006], np.float32) * np.sin(
        v[None, :, :1] * 40)
    print(f"mesh: {src}, {len(v)} vertices, {len(f)} faces; {k} frames")

    cam = camera_for(frames[0])
    render_meshes(frames[:2], f, size=256, camera=cam)  # warm-up
    reps = []
    for _ in range(3):
        t0 = time.perf_counter()
        imgs = render_meshes(frames, f, size=256, camera=cam)
        reps.append((time.perf_counter() - t0) / k * 1e3)
    ms = min(reps)
    cover = float(np.any(imgs[0] != 255, -1).mean())
    print(f"render 256x256: {ms:.1f} ms/frame (best of 3; runs {', '.join(f'{r:.1f}' for r in reps)}), "
          f"coverage {cover:.2f}; ratio to the {TARGET_MS:.0f} ms target: {ms / TARGET_MS:.2f}")
    t0 = time.perf_counter()
    render_meshes(frames[:10], f, size=256, camera=cam, supersample=2)
    print(f"render 256x256 supersample=2: {(time.perf_counter() - t0) / 10 * 1e3:.1f} ms/frame")
    # the previews' default since the 3D-viewer work: 448 px, 2x2 supersampled
    t0 = time.perf_counter()
    render_meshes(frames[:10], f, size=448, camera=cam)
    t1 = time.perf_counter()
    render_meshes(frames[:10], f, size=448, camera=cam, supersample=2)
    t2 = time.perf_counter()
    print(f"render 448x448: {(t1 - t0) / 10 * 1e3:.1f} ms/frame, supersample=2 (the preview default) "
          f"{(t2 - t1) / 10 * 1e3:.1f} ms/frame, ratio {(t2 - t1) / (t1 - t0):.2f}")

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        t0 = time.perf_counter()
        imgs = render_meshes(frames, f, size=256, camera=cam)
        t1 = time.perf_counter()
        write_video(d / "a.mp4", imgs, fps=25)
        t2 = time.perf_counter()
        write_video(d / "a.gif", imgs, fps=25)
        t3 = time.perf_counter()
        write_animated_glb(d / "a.glb", frames, f, fps=25)
        t4 = time.perf_counter()
        write_animated_glb(d / "a_quantized.glb", frames, f, fps=25, quantize=True)
        sizes = {p.name: p.stat().st_size / 1e6 for p in d.iterdir()}
    print(f"40-frame export: render {t1 - t0:.2f} s, mp4 {t2 - t1:.2f} s, gif {t3 - t2:.2f} s, "
          f"glb {t4 - t3:.2f} s; total {t4 - t0:.2f} s")
    print("sizes (MB): " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(sizes.items()))
          + f"; quantised / float GLB {sizes['a_quantized.glb'] / sizes['a.glb']:.2f}")


if __name__ == "__main__":
    main()
