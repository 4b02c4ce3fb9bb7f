"""Textured extension (paper §4.2), no diffusers needed: UV layout, rasterising into UV,
procedural textures following the geometry, texture files, metrics, the textured renderer."""
from __future__ import annotations

import numpy as np
import pytest

from _texture_fixtures import open_mouth as _open_mouth, raise_brows as _raise_brows
from animateme.errors import AnimateMeError
from animateme.texture.metrics import psnr, texture_metrics
from animateme.texture.synth import (SkinParams, TextureSynthesizer, read_texture_sequence, sample_skin,
                                     write_texture_sequence)
from animateme.texture.uv import UVLayout, UVRaster, planar_layout, texel_centers


# ----------------------------------------------------------------------------- UV layout
def test_uv_in_unit_square_fill_and_slit(tpl, layout):
    assert layout.method == "synthetic"
    uv = layout.all_uv()
    assert uv.shape == (tpl.n_vertices + layout.n_fill_vertices, 2)
    assert uv.min() >= 0.0 and uv.max() <= 1.0
    # the face lies above the atlas band, the fill inside the atlas rectangle
    assert layout.uv[:, 1].min() > layout.atlas[3]
    fu = layout.fill_uv()
    assert fu[:, 0].min() >= layout.atlas[0] - 1e-6 and fu[:, 0].max() <= layout.atlas[2] + 1e-6
    # the planar fallback finds the same slit chains (coincident boundary vertices)
    pl = planar_layout(tpl.vertices, tpl.faces)
    assert np.array_equal(pl.upper_chain, layout.upper_chain)
    assert np.array_equal(pl.lower_chain, layout.lower_chain)
    assert pl.uv.min() >= 0 and pl.uv.max() <= 1
    # closed mouth: the fill has zero area; open: it is front-facing (+z normals)
    for verts, open_ in ((tpl.vertices, False), (_open_mouth(tpl), True)):
        v, f, _ = layout.augment(verts)
        tri = v[f[len(layout.faces):]]
        nz = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
        if open_:
            assert (nz >= -1e-12).all() and (nz > 1e-9).mean() > 0.8
        else:
            assert np.abs(nz).max() < 1e-12
    # round trip through arrays
    back = UVLayout.from_arrays(layout.to_arrays())
    assert np.array_equal(back.uv, layout.uv) and np.array_equal(back.lower_chain, layout.lower_chain)
    with pytest.raises(AnimateMeError):
        layout.check_vertices(np.zeros((5, 3)))


def test_uv_raster_reproduces_linear_fields(layout):
    r = UVRaster(layout, 64)
    got = r.interpolate(layout.all_uv().astype(np.float64))
    want = texel_centers(64)
    cov = r.covered
    assert cov.mean() > 0.5
    # barycentric interpolation of the uv themselves gives the texel centre on covered texels
    assert np.abs(got[cov] - want[cov]).max() < 1e-6
    assert r.face_mask.sum() > 4 * r.fill_mask.sum() > 0


# ----------------------------------------------------------------------------- synthesis
@pytest.fixture(scope="module")
def synth(layout):
    return TextureSynthesizer(layout, 64)


def test_synthesis_mouth_interior_darker_when_open(tpl, synth):
    skin = SkinParams(tone=0.2, seed=3)
    closed = tpl.vertices
    frames = np.stack([closed, _open_mouth(tpl, 0.004), _open_mouth(tpl, 0.012)])
    tex = synth.synthesize(frames, closed, skin).astype(np.float64) / 255
    lum = tex.mean(-1)
    # the oral cavity (middle rows of the mouth-interior atlas) and the inner lip band
    cavity = synth.fill & (np.abs(synth.atlas_t - 0.6) < 0.1) & (np.abs(synth.atlas_a - 0.5) < 0.3)
    m = [lum[k][cavity].mean() for k in range(3)]
    assert m[0] > m[1] > m[2] and m[0] - m[2] > 0.15
    band = synth.lip_inner > 0.5
    assert lum[0][band].mean() - lum[2][band].mean() > 0.03
    # the opening follows the geometry: per-column openness 0 closed, ~0.8 at 12 mm
    op = synth.mouth_opening(frames, closed)
    assert op[0].max() == 0 and 0.6 < op[2].max() <= 1.0
    # the rest of the face is unchanged by a mouth opening far from it (forehead)
    fore = synth.face & (synth.Y > 0.05)
    assert np.abs(tex[2][fore] - tex[0][fore]).max() < 2 / 255
    # deterministic; frame 0 == the neutral texture
    again = synth.synthesize(frames[:1], closed, skin)
    assert np.array_equal(again[0], np.rint(tex[0] * 255).astype(np.uint8))


def test_synthesis_forehead_wrinkles_follow_strain(tpl, synth):
    skin = sample_skin(5)
    frames = np.stack([tpl.vertices, _raise_brows(tpl)])
    st = synth.strain_maps(frames, tpl.vertices)
    fore = synth.face & (synth.Y > 0.058) & (synth.Y < 0.08) & (np.abs(synth.X) < 0.03)
    assert st["cv"][0][fore].max() < 1e-6            # neutral vs itself: no strain
    assert st["cv"][1][fore].mean() > 0.05           # the forehead is compressed vertically
    tex = synth.synthesize(frames, tpl.vertices, skin).astype(np.float64) / 255
    lines = fore & (synth.p_forehead > 0.5)
    darker = tex[0][lines].mean() - tex[1][lines].mean()
    assert darker > 0.1
    # skin between the lines changes much less
    between = fore & (synth.p_forehead < 0.15)
    assert abs(tex[0][between].mean() - tex[1][between].mean()) < darker / 4


def test_texture_files_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    paths = write_texture_sequence(tmp_path / "s" / "e", "e", tex, frame_numbers=[2, 10, 1])
    assert [p.name for p in paths] == ["e.000002.png", "e.000010.png", "e.000001.png"]
    back = read_texture_sequence(tmp_path / "s" / "e")          # numeric frame order: 1, 2, 10
    assert np.array_equal(back, tex[[2, 0, 1]])
    with pytest.raises(AnimateMeError, match="frame 7"):
        read_texture_sequence(tmp_path / "s" / "e", frame_numbers=[1, 7])


def test_texture_metrics_numbers():
    gt = np.full((3, 8, 8, 3), 100, np.uint8)
    gt[1] += 10
    gt[2] += 20
    m = texture_metrics(gt, gt)
    assert m["psnr"] == 100.0 and m["flicker"] == pytest.approx(m["flicker_gt"])
    assert m["flicker_gt"] == pytest.approx(10 / 255)
    pred = gt.astype(np.float64) / 255 + 0.1
    m = texture_metrics(pred, gt)
    assert m["psnr_per_frame"] == pytest.approx([20.0] * 3, abs=1e-6)
    assert m["flicker_ratio"] == pytest.approx(1.0)
    assert psnr(gt[0], gt[1]) == pytest.approx(10 * np.log10(255 ** 2 / 100))


def test_render_texture_lookup():
    from animateme.export.render import render_meshes

    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32) * 0.05
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    tex = np.zeros((4, 4, 3), np.uint8)
    tex[:, :2] = (255, 0, 0)          # left half red
    tex[:, 2:] = (0, 0, 255)          # right half blue
    tex[0, :] = (0, 255, 0)           # top row (v = 1) green
    img = render_meshes(v, f, size=64, uv=uv, texture=tex)[0].astype(int)
    left, right, top = img[40, 12], img[40, 52], img[5, 32]
    assert left[0] > 3 * left[2] and right[2] > 3 * right[0] and top[1] > 2 * max(top[0], top[2])
    with pytest.raises(AnimateMeError):
        render_meshes(v, f, size=16, uv=uv)
