"""The synthetic face, identities, expressions and sequences (animateme.data.synthetic)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from animateme.data import EXPRESSIONS
from animateme.data import synthetic as S
from animateme.data.synthetic_expressions import intensity_profile
from animateme.data.synthetic_face import MOUTH_Y
from animateme.errors import AnimateMeError

N_SMALL = 300


@pytest.fixture(scope="module")
def tpl():
    return S.make_face_template(N_SMALL)


@pytest.fixture(scope="module")
def apexes(tpl):
    """Apex displacement [N,3] (m) of every expression for subject 0 (no noise/head motion)."""
    ident = S.sample_identities(1, seed=0, variation="easy")[0]
    out = {}
    for e in EXPRESSIONS:
        x, info = S.synthesize_sequence(ident, e, template=tpl, head_motion=False, noise_mm=0.0,
                                        extremeness=1.0)
        out[e] = x[info["apex_frame"]].astype(np.float64) - x[0]
    return out


def _edge_counts(faces):
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def test_expressions_in_coma_order():
    assert EXPRESSIONS == ["bareteeth", "cheeks_in", "eyebrow", "high_smile", "lips_back", "lips_up",
                           "mouth_down", "mouth_extreme", "mouth_middle", "mouth_open", "mouth_side",
                           "mouth_up"]


@pytest.mark.parametrize("n", [300, 500, 5000])
def test_template_is_manifold_oriented_face_sized(n):
    import trimesh

    t = S.make_face_template(n)
    v, f = t.vertices, t.faces
    assert v.dtype == np.float32 and f.dtype == np.int64
    assert abs(t.n_vertices - n) <= 0.03 * n
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_winding_consistent
    edges, cnt = _edge_counts(f)
    assert cnt.max() == 2  # no non-manifold edges
    # no non-manifold vertices: each boundary vertex touches exactly two boundary edges
    b = edges[cnt == 1].ravel()
    assert set(np.bincount(b)[np.unique(b)]) == {2}
    assert m.euler_number == 0  # a disc with one hole: the mouth
    assert len(np.unique(f)) == t.n_vertices  # no unused vertices
    # area-weighted normals point toward the viewer (+z); real scale in metres
    assert (m.area_faces * m.face_normals[:, 2]).sum() / m.area > 0.5
    width, height, depth = np.ptp(v, axis=0)
    assert 0.13 < width < 0.16 and 0.16 < height < 0.21 and 0.07 < depth < 0.11
    # the nose tip is the most forward point, near the midline
    tip = v[np.argmax(v[:, 2])]
    assert abs(tip[0]) < 0.005 and -0.02 < tip[1] < 0.02


@pytest.mark.parametrize("n", [300, 5000])
def test_mouth_slit_vertices_are_separate(n):
    t = S.make_face_template(n)
    su, sl = t.slit_upper, t.slit_lower
    assert len(su) == len(sl) >= 3
    assert not set(su.tolist()) & set(sl.tolist())
    np.testing.assert_array_equal(t.vertices[su], t.vertices[sl])  # closed in the neutral
    f = t.faces
    uses_up = np.isin(f, su).any(axis=1)
    uses_lo = np.isin(f, sl).any(axis=1)
    assert not (uses_up & uses_lo).any()
    # faces on the upper copies lie above the slit, faces on the lower copies below
    y_up = t.coords[f[uses_up]][..., 1]
    y_lo = t.coords[f[uses_lo]][..., 1]
    assert (y_up >= MOUTH_Y - 1e-9).all() and (y_lo <= MOUTH_Y + 1e-9).all()
    # the slit edges are boundary edges (the mouth can open)
    edges, cnt = _edge_counts(f)
    slit_edges = np.isin(edges, np.r_[su, sl, t.mouth_corners]).all(axis=1)
    assert (cnt[slit_edges] == 1).all()
    assert t.vertices[t.mouth_corners[0], 0] < 0 < t.vertices[t.mouth_corners[1], 0]


@pytest.mark.parametrize("n", [300, 5000])
def test_68_landmarks(n):
    t = S.make_face_template(n)
    lm = t.landmarks
    assert lm.shape == (68,) and lm.dtype == np.int64
    assert lm.min() >= 0 and lm.max() < t.n_vertices
    p = t.vertices[lm]
    if n >= 5000:
        assert len(np.unique(lm)) == 68
    assert p[0, 0] < -0.05 and p[16, 0] > 0.05 and abs(p[8, 0]) < 0.01  # jaw: right ear, chin, left
    assert p[8, 1] == pytest.approx(p[:17, 1].min(), abs=0.006)
    assert np.argmax(p[27:36, 2]) + 27 == 30  # nose tip is the most forward nose landmark
    assert p[36, 0] < p[39, 0] < 0 < p[42, 0] < p[45, 0]  # eye corners
    assert p[48, 0] < 0 < p[54, 0] and p[51, 1] > p[57, 1]  # mouth corners, upper above lower lip
    assert set(lm[61:64]) <= set(t.slit_upper) and set(lm[65:68]) <= set(t.slit_lower)
    assert lm[60] == t.mouth_corners[0] and lm[64] == t.mouth_corners[1]


def test_template_rejects_bad_sizes():
    with pytest.raises(AnimateMeError, match="vertices"):
        S.make_face_template(10)


def test_identities_differ_and_are_deterministic(tpl):
    a = S.sample_identities(4, seed=3, variation="easy")
    b = S.sample_identities(6, seed=3, variation="easy")
    c = S.sample_identities(4, seed=4, variation="easy")
    names = [i.name for i in a]
    assert len(set(names)) == 4 and all(n.startswith("Synth_00") for n in names)
    assert names == [i.name for i in b[:4]]  # prefix-stable
    na = np.stack([S.identity_neutral(tpl, i) for i in a])
    nb = np.stack([S.identity_neutral(tpl, i) for i in b[:4]])
    nc = np.stack([S.identity_neutral(tpl, i) for i in c])
    np.testing.assert_array_equal(na, nb)
    # pairwise differences: mm-level, smooth shape changes (not noise)
    for i in range(4):
        for j in range(i + 1, 4):
            d = np.linalg.norm(na[i] - na[j], axis=1) * 1e3
            assert 1.0 < d.mean() < 12.0 and d.max() < 25.0
    assert np.linalg.norm(na - nc, axis=2).mean() * 1e3 > 1.0
    # widths stay in a realistic range over many identities
    many = S.sample_identities(120, seed=0, variation="easy")
    widths = [np.ptp(S.identity_neutral(tpl, i)[:, 0]) for i in many[::10]]
    assert 0.12 < min(widths) and max(widths) < 0.17
    assert len({i.name for i in many}) == 120


def test_builtin_neutral_is_deterministic_and_held_out():
    v1, f1 = S.builtin_neutral(0, seed=0, vertices=N_SMALL)
    v2, f2 = S.builtin_neutral(0, seed=0, vertices=N_SMALL)
    v3, _ = S.builtin_neutral(1, seed=0, vertices=N_SMALL)
    assert v1.dtype == np.float32 and f1.dtype == np.int64 and v1.shape[1] == 3
    np.testing.assert_array_equal(v1, v2)
    np.testing.assert_array_equal(f1, f2)
    assert np.linalg.norm(v1 - v3, axis=1).mean() > 5e-4
    tpl = S.make_face_template(N_SMALL)
    for ident in S.sample_identities(12, seed=0, variation="easy"):
        assert np.linalg.norm(S.identity_neutral(tpl, ident) - v1, axis=1).mean() > 5e-4


# ----------------------------------------------------------------------------- expressions
# max apex displacement bounds (mm) at extremeness 1: jaw ~1.5-2.5 cm, others mm to ~1.3 cm
BOUNDS_MM = {e: (4.0, 14.0) for e in EXPRESSIONS}
BOUNDS_MM.update({"mouth_extreme": (17.0, 30.0), "mouth_open": (11.0, 20.0)})


def test_expression_magnitudes_within_bounds(apexes):
    for e, d in apexes.items():
        mag = np.linalg.norm(d, axis=1) * 1e3
        lo, hi = BOUNDS_MM[e]
        assert lo <= mag.max() <= hi, (e, mag.max())
        assert mag.mean() > 0.2, e
    # the jaw moves the chin much more in mouth_extreme than in mouth_open
    tpl = S.make_face_template(N_SMALL)
    chin = tpl.landmarks[8]
    ext = np.linalg.norm(apexes["mouth_extreme"][chin]) * 1e3
    opn = np.linalg.norm(apexes["mouth_open"][chin]) * 1e3
    assert 15 < ext < 30 and 9 < opn < 20 and ext > opn * 1.3


def test_expressions_are_distinct(apexes):
    names = list(apexes)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            diff = np.linalg.norm(apexes[a] - apexes[b], axis=1).mean() * 1e3
            assert diff > 0.4, (a, b, diff)


def test_expression_regions(apexes, tpl):
    y = tpl.coords[:, 1]
    mag = {e: np.linalg.norm(d, axis=1) for e, d in apexes.items()}
    forehead = y > 0.055
    lower = y < MOUTH_Y - 0.01
    assert mag["eyebrow"][forehead].mean() > 3 * mag["eyebrow"][lower].mean()
    assert mag["mouth_open"][lower].mean() > 3 * mag["mouth_open"][forehead].mean()
    # the lower lip follows the jaw: lower slit copies move down, upper ones barely
    d = apexes["mouth_open"]
    mid = len(tpl.slit_upper) // 2
    assert d[tpl.slit_lower[mid], 1] < -0.006
    assert abs(d[tpl.slit_upper[mid], 1]) < 0.003
    # smile: mouth corners up and outward; mouth_side: the mouth moves toward +x
    sm = apexes["high_smile"]
    cr, cl = tpl.mouth_corners
    assert sm[cr, 1] > 0.003 and sm[cl, 1] > 0.003 and sm[cr, 0] < 0 < sm[cl, 0]
    assert apexes["mouth_side"][tpl.slit_upper[mid], 0] > 0.005
    # lips never cross: upper slit vertices stay at or above their lower copies
    for e, dd in apexes.items():
        up = tpl.vertices[tpl.slit_upper, 1] + dd[tpl.slit_upper, 1]
        lo = tpl.vertices[tpl.slit_lower, 1] + dd[tpl.slit_lower, 1]
        assert (up >= lo - 1e-7).all(), e


def test_deformation_is_not_linear_in_intensity(tpl):
    from animateme.data.synthetic_expressions import ExpressionModel, ExpressionStyle

    model = ExpressionModel(tpl)
    neutral = tpl.vertices.astype(np.float64)
    for e in ("mouth_extreme", "high_smile", "eyebrow"):
        x = model.deform(neutral, e, np.array([0.0, 0.5, 1.0]), ExpressionStyle())
        half, full = x[1] - x[0], x[2] - x[0]
        rel = np.linalg.norm(half - 0.5 * full) / np.linalg.norm(0.5 * full)
        assert rel > 0.05, (e, rel)


def test_subject_style_changes_amplitude(tpl):
    ids = S.sample_identities(12, seed=0, variation="easy")
    ext = [i.style.extremeness for i in ids]
    assert 0.6 <= min(ext) and max(ext) <= 1.0 and max(ext) - min(ext) > 0.15
    asym = [i.style.asymmetry for i in ids]
    assert max(np.abs(asym)) <= 0.12 and np.std(asym) > 0.01


# ----------------------------------------------------------------------------- sequences
def test_sequence_shape_neutral_onset_apex_release(tpl):
    ident = S.sample_identities(2, seed=0, variation="easy")[1]
    lengths = []
    for e in EXPRESSIONS:
        x, info = S.synthesize_sequence(ident, e, template=tpl, head_motion=False, noise_mm=0.0)
        T = x.shape[0]
        lengths.append(T)
        assert x.dtype == np.float32 and x.shape[1:] == (tpl.n_vertices, 3)
        mag = np.linalg.norm(x - x[0], axis=2).mean(axis=1)
        n0, a0, a1 = info["neutral_end"], info["apex_start"], info["apex_end"]
        assert 0 < n0 < a0 <= info["apex_frame"] <= a1 < T - 1
        hold = n0 - 2  # AUs may lead the intensity curve by up to 1.5 frames
        np.testing.assert_allclose(x[:hold], np.broadcast_to(x[0], x[:hold].shape), atol=1e-7)
        assert np.argmax(mag) in range(a0 - 2, a1 + 6)  # AU lags shift the peak a few frames
        assert (np.diff(mag[n0:a0 + 1]) >= -1e-6).all()  # monotone onset
        assert mag[a0:a1 + 1].min() > 0.9 * mag.max()  # apex hold
        assert mag[-1] < 0.35 * mag.max()  # release back toward neutral
        assert 0.55 <= info["extremeness"] <= 1.0
    assert all(60 <= t <= 140 for t in lengths) and len(set(lengths)) > 3


def test_intensity_profile_fixed_length_and_extremeness():
    s, info = intensity_profile(np.random.default_rng(0), 0.7, 1.0, n_frames=24)
    assert len(s) == 24 and info["frames"] == 24
    assert s[0] == 0 and s.max() == pytest.approx(0.7)


def test_sequence_noise_and_head_motion(tpl):
    ident = S.sample_identities(1, seed=0, variation="easy")[0]
    x0, _ = S.synthesize_sequence(ident, "eyebrow", template=tpl, head_motion=False, noise_mm=0.0)
    xn, _ = S.synthesize_sequence(ident, "eyebrow", template=tpl, head_motion=False, noise_mm=0.15)
    noise = (xn - x0) * 1e3
    assert noise.std() == pytest.approx(0.15, rel=0.1)
    tpl_su, tpl_sl = tpl.slit_upper, tpl.slit_lower
    np.testing.assert_array_equal(noise[:, tpl_su], noise[:, tpl_sl])  # closed lips stay closed
    # spatially correlated (registration-like), not independent per vertex
    e = tpl.faces[:, :2]
    corr = np.corrcoef(noise[:, e[:, 0]].ravel(), noise[:, e[:, 1]].ravel())[0, 1]
    assert corr > 0.2
    xh, info = S.synthesize_sequence(ident, "eyebrow", template=tpl, head_motion=True, noise_mm=0.0)
    assert 0.05 < info["head_rotation_deg_max"] <= 1.8
    assert 0.3 < info["head_translation_mm_max"] <= 6.0
    # rigid: pairwise distances between vertices are preserved by the head motion
    i, j = tpl.landmarks[36], tpl.landmarks[45]  # eye corners (not deformed by eyebrow much)
    k = int(np.argmax(np.linalg.norm(xh - x0, axis=2).max(axis=1)))
    assert np.linalg.norm(xh[k] - x0[k], axis=1).max() > 2e-4
    d_h = np.linalg.norm(xh[k, i] - xh[k, j])
    d_0 = np.linalg.norm(x0[k, i] - x0[k, j])
    assert d_h == pytest.approx(d_0, abs=1e-6)


def test_sequence_is_deterministic(tpl):
    ident = S.sample_identities(1, seed=5, variation="easy")[0]
    a, ia = S.synthesize_sequence(ident, "mouth_up", template=tpl, seed=5)
    b, ib = S.synthesize_sequence(ident, "mouth_up", template=tpl, seed=5)
    c, _ = S.synthesize_sequence(ident, "mouth_up", template=tpl, seed=6)
    np.testing.assert_array_equal(a, b)
    assert ia == ib
    assert a.shape != c.shape or not np.array_equal(a, c)
    with pytest.raises(AnimateMeError, match="expression"):
        S.synthesize_sequence(ident, "yawn", template=tpl)


def test_expressions_are_classifiable_across_subjects(tpl):
    """Nearest-centroid on apex displacements: trained on 6 subjects, tested on 4 others."""
    ids = S.sample_identities(10, seed=1, variation="easy")
    feats, labels, subj = [], [], []
    for ident in ids:
        for k, e in enumerate(EXPRESSIONS):
            x, info = S.synthesize_sequence(ident, e, template=tpl, seed=1, head_motion=False)
            feats.append((x[info["apex_frame"]] - x[0]).ravel())
            labels.append(k)
            subj.append(ident.index)
    feats, labels, subj = np.array(feats), np.array(labels), np.array(subj)
    train, test = subj < 6, subj >= 6
    cent = np.stack([feats[train & (labels == k)].mean(0) for k in range(12)])
    cent_n = cent / np.linalg.norm(cent, axis=1, keepdims=True)
    pred = np.argmax(feats[test] @ cent_n.T, axis=1)
    assert (pred == labels[test]).mean() >= 0.95


# ----------------------------------------------------------------------------- dataset
def test_synthesize_dataset_layout_and_meta(tmp_path):
    root = tmp_path / "ds"
    meta = S.synthesize_dataset(root, subjects=2, seed=0, vertices=N_SMALL,
                                expressions=["mouth_open", "eyebrow"], frames=12)
    subs = sorted(p.name for p in root.iterdir() if p.is_dir())
    assert len(subs) == 2 and all(s.startswith("Synth_") for s in subs)
    files = sorted((root / subs[0] / "mouth_open").iterdir())
    assert [f.name for f in files][:2] == ["mouth_open.000001.ply", "mouth_open.000002.ply"]
    assert len(files) == 12
    assert not list(root.rglob("*.partial"))
    m = json.loads((root / "meta.json").read_text())
    assert m == json.loads(json.dumps(meta))
    assert m["seed"] == 0 and m["config"]["vertices"] == N_SMALL and m["files"] == 48
    assert len(m["landmarks"]) == 68 and len(m["sequences"]) == 4
    for s in m["sequences"]:
        assert 1 <= s["apex_frame"] <= s["frames"] == 12 and 0.35 <= s["extremeness"] <= 1.0
        assert "lean" in s and "secondary" in s   # the varied default records what it mixed in
    assert m["config"]["variation"] == "varied" and m["version"] == 2
    # rewriting with fewer frames leaves no stale frames behind
    S.synthesize_dataset(root, subjects=2, seed=0, vertices=N_SMALL, expressions=["mouth_open"], frames=9)
    assert len(list((root / subs[0] / "mouth_open").iterdir())) == 9


def test_synthesize_dataset_rejects_bad_config(tmp_path):
    with pytest.raises(AnimateMeError, match="subjects"):
        S.synthesize_dataset(tmp_path / "a", subjects=0, vertices=N_SMALL)
    with pytest.raises(AnimateMeError, match="expressions"):
        S.synthesize_dataset(tmp_path / "b", subjects=1, vertices=N_SMALL, expressions=["smile"])
    (tmp_path / "file").write_text("x")
    with pytest.raises(AnimateMeError, match="file"):
        S.synthesize_dataset(tmp_path / "file", subjects=1, vertices=N_SMALL)


# ----------------------------------------------------------------------------- varied performances
def _apex_spread(tpl, variation, expression="high_smile", n=6):
    """Spread of the subjects' apex deformations around their mean, relative to the mean's size."""
    ids = S.sample_identities(n, seed=0, variation=variation)
    apex = []
    for ident in ids:
        x, info = S.synthesize_sequence(ident, expression, template=tpl, head_motion=False, noise_mm=0.0)
        apex.append(x[info["apex_frame"]] - x[0])
    apex = np.stack(apex)
    mean = apex.mean(0)
    spread = np.linalg.norm(apex - mean, axis=-1).mean()
    return spread / np.linalg.norm(mean, axis=-1).mean(), apex


def test_varied_performances_differ_more_between_subjects_than_easy(tpl):
    for e in ("high_smile", "eyebrow", "mouth_open"):
        easy, _ = _apex_spread(tpl, "easy", e)
        varied, _ = _apex_spread(tpl, "varied", e)
        assert varied > 1.8 * easy, (e, easy, varied)
        assert varied < 1.5, (e, varied)   # still the same expression, not noise


def test_varied_keeps_the_mouth_physical(tpl):
    ids = S.sample_identities(4, seed=0)
    for ident in ids:
        for e in ("mouth_up", "lips_back", "mouth_open"):
            x, _ = S.synthesize_sequence(ident, e, template=tpl, head_motion=False, noise_mm=0.0)
            gap = x[:, tpl.slit_upper, 1] - x[:, tpl.slit_lower, 1]
            assert gap.min() >= -1e-7, (ident.name, e)       # the lips never cross
            assert np.isfinite(x).all()
    # mouth_open still opens the mouth, by centimetres at most
    x, info = S.synthesize_sequence(ids[0], "mouth_open", template=tpl, head_motion=False, noise_mm=0.0)
    gap = x[info["apex_frame"], tpl.slit_upper, 1] - x[info["apex_frame"], tpl.slit_lower, 1]
    assert 0.004 < gap.max() < 0.04


def test_varied_identities_keep_names_and_differ_from_easy(tpl):
    easy = S.sample_identities(5, seed=0, variation="easy")
    varied = S.sample_identities(5, seed=0)
    assert [i.name for i in easy] == [i.name for i in varied]
    assert all(i.variation is None for i in easy) and all(i.variation is not None for i in varied)
    # shapes spread wider than the easy set's (held-out faces are not near-copies)
    ne = np.stack([S.identity_neutral(tpl, i) for i in easy])
    nv = np.stack([S.identity_neutral(tpl, i) for i in varied])
    se = np.linalg.norm(ne - ne.mean(0), axis=-1).mean()
    sv = np.linalg.norm(nv - nv.mean(0), axis=-1).mean()
    assert 1.25 < sv / se < 1.6
    with pytest.raises(AnimateMeError, match="variation"):
        S.sample_identities(2, seed=0, variation="wild")


def test_varied_leaning_and_secondary_movements():
    from animateme.data.synthetic_styles import NEIGHBOURS, performance_spec, random_variation
    from animateme.data.synthetic_expressions import EXPRESSION_AUS

    rng = np.random.default_rng(0)
    var = random_variation(rng)
    leans = 0
    for i in range(400):
        spec, info = performance_spec("high_smile", var, {}, np.random.default_rng(i))
        assert set(EXPRESSION_AUS["high_smile"]) <= set(spec)
        assert 1 <= len(info["secondary"]) <= 3 and all(a in spec for a in info["secondary"])
        if info["lean"] is not None:
            leans += 1
            assert info["lean"] in NEIGHBOURS["high_smile"] and 0.2 <= info["lean_weight"] <= 0.5
    assert 0.22 < leans / 400 < 0.38


def test_normal_rotations_are_rotations_and_identity_on_the_template(tpl):
    from animateme.data.synthetic_face import FaceShape, evaluate_surface
    from animateme.data.synthetic_styles import normal_rotations

    ref = evaluate_surface(tpl.uv, FaceShape())
    r0 = normal_rotations(tpl, ref, ref)
    np.testing.assert_allclose(r0, np.broadcast_to(np.eye(3), r0.shape), atol=1e-9)
    other = S.identity_neutral(tpl, S.sample_identities(1, seed=0)[0])
    r = normal_rotations(tpl, ref, other)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-6)
    np.testing.assert_array_equal(r[tpl.slit_lower], r[tpl.slit_upper])
