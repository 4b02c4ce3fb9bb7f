"""Renderer: framing, z-buffer, shading, culling, determinism, tiling, videos."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from animateme.errors import AnimateMeError
from animateme.export.render import (Camera, camera_for, colormap_values, render_meshes, tile,
                                     write_video)


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=3)  # 642 vertices, 1280 faces, CCW outward
    return (np.asarray(m.vertices) * 0.1).astype(np.float32), np.asarray(m.faces, dtype=np.int64)


def _mask(img, bg=255):
    return np.any(img != bg, axis=-1)


def test_shape_coverage_and_background(sphere):
    v, f = sphere
    img = render_meshes(v[None], f, size=128)
    assert img.shape == (1, 128, 128, 3) and img.dtype == np.uint8
    m = _mask(img[0])
    # disc of diameter (1 - 2*0.06) of the image: pi/4 * 0.88^2 = 0.608 of the pixels
    assert 0.57 < m.mean() < 0.65
    assert not m[:6].any() and not m[-6:].any() and not m[:, :6].any() and not m[:, -6:].any()
    assert m[64, 64]
    # the surface is not flat-coloured: shading varies and never reaches pure white
    vals = img[0][m].astype(int).sum(-1)
    assert vals.max() - vals.min() > 150 and vals.max() < 765


def test_non_square_size_and_background_colour(sphere):
    v, f = sphere
    img = render_meshes(v, f, size=(64, 48), background=(0, 0, 0))
    assert img.shape == (1, 48, 64, 3)
    assert np.all(img[0, :, :3] == 0)  # left columns are background (black)
    assert np.any(img[0, 24, 32] > 0)


def test_zbuffer_near_occludes_far_in_any_order():
    # two overlapping CCW triangles: red near the viewer (z=+0.5), blue behind (z=-0.5)
    v = np.array([[-1, -1, 0.5], [1, -1, 0.5], [0, 1, 0.5],
                  [-1, -0.8, -0.5], [1, -0.8, -0.5], [0, 1.2, -0.5]], np.float32)
    col = np.array([[1, 0, 0]] * 3 + [[0, 0, 1]] * 3, np.float32)
    cam = Camera(center=(0, 0, 0), extent=3.0)
    for faces in ([[0, 1, 2], [3, 4, 5]], [[3, 4, 5], [0, 1, 2]]):
        img = render_meshes(v, np.array(faces), size=64, camera=cam, vertex_colors=col)[0].astype(int)
        c = img[32, 32]
        assert c[0] > 100 and c[2] < 40, c
    # move the blue one in front: now blue wins
    v2 = v.copy()
    v2[3:, 2] = 0.9
    img = render_meshes(v2, np.array([[0, 1, 2], [3, 4, 5]]), size=64, camera=cam, vertex_colors=col)[0]
    assert img[32, 32, 2] > 100 and img[32, 32, 0] < 40


def _quad(normal):
    n = np.asarray(normal, float)
    n /= np.linalg.norm(n)
    a = np.cross(n, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    v = np.array([-a - b, a - b, a + b, -a + b]) * 0.5
    f = np.array([[0, 1, 2], [0, 2, 3]])
    # make faces CCW as seen from the normal side
    if np.dot(np.cross(v[1] - v[0], v[2] - v[0]), n) < 0:
        f = f[:, ::-1]
    return v.astype(np.float32), f


def test_shading_brighter_when_facing_the_light():
    cam = Camera(center=(0, 0, 0), extent=2.0)
    lum = {}
    for name, n in {"towards_key": (-0.35, 0.45, 1.0), "front": (0, 0, 1), "away": (0.8, -0.3, 0.5)}.items():
        v, f = _quad(n)
        img = render_meshes(v, f, size=32, camera=cam)[0].astype(float)
        assert _mask(img.astype(np.uint8))[16, 16]
        lum[name] = img[16, 16].mean()
    assert lum["towards_key"] > lum["front"] + 5 > lum["away"] + 10


def test_backface_culling():
    v = np.array([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], np.float32)
    cam = Camera(center=(0, 0, 0), extent=3.0)
    ccw = render_meshes(v, np.array([[0, 1, 2]]), size=32, camera=cam)[0]
    cw = render_meshes(v, np.array([[0, 2, 1]]), size=32, camera=cam)[0]
    assert _mask(ccw).mean() > 0.15
    assert not _mask(cw).any()
    two = render_meshes(v, np.array([[0, 2, 1]]), size=32, camera=cam, cull_backfaces=False)[0]
    assert np.array_equal(_mask(two), _mask(ccw))


def test_deterministic_and_fixed_camera_across_frames(sphere):
    v, f = sphere
    frames = np.stack([v, v + np.array([0.01, 0, 0], np.float32)])
    a = render_meshes(frames, f, size=128)
    b = render_meshes(frames, f, size=128)
    assert np.array_equal(a, b)
    # the camera is framed once from frame 0: the shifted frame moves by 0.01 m * scale pixels
    scale = 128 / camera_for(v).extent
    xs = [np.nonzero(_mask(im))[1].mean() for im in a]
    assert abs((xs[1] - xs[0]) - 0.01 * scale) < 0.5
    # an explicit camera gives the same image as the default one
    c = render_meshes(frames, f, size=128, camera=camera_for(v))
    assert np.array_equal(a, c)


def test_vertex_colors_heat_map(sphere):
    v, f = sphere
    cols = colormap_values(v[:, 1], vmin=-0.1, vmax=0.1, cmap="viridis")
    assert cols.shape == (len(v), 3) and cols.min() >= 0 and cols.max() <= 1
    img = render_meshes(v, f, size=64, vertex_colors=cols)[0].astype(int)
    top, bottom = img[12, 32], img[52, 32]
    assert top[1] > bottom[1] + 40  # viridis: yellow-green at the top, dark purple at the bottom
    per_frame = render_meshes(np.stack([v, v]), f, size=64, vertex_colors=np.stack([cols, cols * 0]))
    assert np.array_equal(per_frame[0], img.astype(np.uint8)) and per_frame[1][32, 32].max() < 80


def test_supersample_smooths_edges(sphere):
    v, f = sphere
    hard = render_meshes(v, f, size=64)[0]
    soft = render_meshes(v, f, size=64, supersample=2)[0]
    big = render_meshes(v, f, size=128)[0].astype(float)
    assert soft.shape == hard.shape
    # supersampling = box filter of the double-resolution render (up to rounding)
    box = big.reshape(64, 2, 64, 2, 3).mean(axis=(1, 3))
    assert np.abs(soft - box).max() <= 1.0
    # silhouette pixels get intermediate values between the surface and the white background
    assert np.abs(soft.astype(int) - hard.astype(int)).max() > 60


def test_errors(sphere):
    v, f = sphere
    with pytest.raises(AnimateMeError, match="faces"):
        render_meshes(v, f + len(v))
    with pytest.raises(AnimateMeError, match="vertices"):
        render_meshes(v[:, :2], f)
    with pytest.raises(AnimateMeError, match="size"):
        render_meshes(v, f, size=(0, 10))
    with pytest.raises(AnimateMeError, match="vertex_colors"):
        render_meshes(v, f, vertex_colors=np.zeros((3, 3)))


def test_tile_grid_and_labels():
    ims = np.zeros((5, 30, 40, 3), np.uint8) + np.arange(5, dtype=np.uint8)[:, None, None, None] * 40
    out = tile(ims, cols=3, pad=2)
    assert out.shape == (2 * 30 + 3 * 2, 3 * 40 + 4 * 2, 3)
    assert out[2, 2, 0] == 0 and out[2, 44, 0] == 40 and out[34, 2, 0] == 120
    assert np.all(out[-20:-2, -40:-2] == 255)  # empty sixth cell is background
    lab = tile(np.full((2, 64, 64, 3), 255, np.uint8), labels=["smile", "mouth_open"])
    assert lab.shape[0] > 64 + 8 and lab.shape[1] == 2 * 64 + 3 * 4
    strip = lab[4:lab.shape[0] - 64 - 4]
    assert (strip < 128).any()  # text drawn
    anim = tile(np.zeros((2, 3, 16, 16, 3), np.uint8))
    assert anim.shape == (3, 16 + 8, 2 * 16 + 12, 3)


def test_write_mp4_and_gif(tmp_path):
    k = 6
    frames = np.zeros((k, 33, 47, 3), np.uint8)
    for i in range(k):
        frames[i, :, : 5 + 7 * i] = (200, 40, 40)
    import imageio.v3 as iio
    from PIL import Image

    mp4 = write_video(tmp_path / "a.mp4", frames, fps=10)
    back = iio.imread(mp4)
    assert back.shape == (k, 34, 48, 3)
    assert abs(int(back[3, 16, 10, 0]) - 200) < 25 and back[3, 16, 40, 0] < 30

    gif = write_video(tmp_path / "a.gif", frames, fps=10)
    back = iio.imread(gif, index=None)
    assert back.shape[:3] == (k, 33, 47)
    with Image.open(gif) as im:
        assert im.n_frames == k and im.info.get("loop") == 0 and im.info.get("duration") == 100
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "a.mp4"]  # no temp files left
    with pytest.raises(AnimateMeError, match="suffix"):
        write_video(tmp_path / "a.avi", frames)


def test_enclosed_holes_render_as_cavity():
    # a flat annulus (a face with an open mouth): the hole shows hole_color, outside stays background
    ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    inner = np.stack([0.3 * np.cos(ang), 0.3 * np.sin(ang), np.zeros_like(ang)], 1)
    outer = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)
    v = np.concatenate([inner, outer]).astype(np.float32)
    i = np.arange(48)
    j = (i + 1) % 48
    f = np.concatenate([np.stack([i, 48 + j, j], 1), np.stack([i, 48 + i, 48 + j], 1)]).astype(np.int64)  # CCW
    cam = Camera(center=(0, 0, 0), extent=2.5)
    img = render_meshes(v, f, size=64, camera=cam, hole_color=(0, 0, 1))[0]
    assert tuple(img[32, 32]) == (0, 0, 255)          # the hole
    assert tuple(img[1, 1]) == (255, 255, 255)        # outside the silhouette
    assert tuple(img[32, 52]) not in ((255, 255, 255), (0, 0, 255))  # the ring is shaded surface
    plain = render_meshes(v, f, size=64, camera=cam, hole_color=None)[0]
    assert tuple(plain[32, 32]) == (255, 255, 255)
