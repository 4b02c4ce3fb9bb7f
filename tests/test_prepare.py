"""Tests of animateme.data.prepare / align on tiny hand-built meshes (a few hundred vertices)."""
from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from animateme.data.align import align_sequence, rotation_angle_deg, weighted_kabsch
from animateme.data.prepare import (
    PrepareConfig,
    PreparedDataset,
    class_extremeness,
    deformation_magnitude,
    prepare_dataset,
    prepare_sequence,
    progression_curve,
    resample_linear,
    smooth_curve,
    split_subjects,
)
from animateme.errors import AnimateMeError

SMALL = dict(hierarchy_factors=(2, 2), spiral_length=5)


def cap_mesh(n: int = 16, radius: float = 0.1):
    """A spherical cap (face-sized, metres): vertices float32 [n*n,3], faces int64 [F,3]."""
    u = np.linspace(-0.06, 0.06, n)
    x, y = np.meshgrid(u, u)
    z = np.sqrt(radius**2 - x**2 - y**2)
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1).astype(np.float32)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                        np.stack([a, d, c], -1).reshape(-1, 3)]).astype(np.int64)
    return v, f


def mouth_field(v: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth displacement [N,3] (metres, up to ~1 cm) confined to the lower ~40 % (y < -0.012)."""
    rng = np.random.default_rng(seed)
    w = np.clip((-0.012 - v[:, 1]) / 0.03, 0.0, 1.0) ** 2
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return (0.01 * w[:, None] * (direction + 0.5 * np.sin(40 * v[:, :1]))).astype(np.float64)


def random_rotation(rng, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.radians(rng.uniform(0.2, 1.0) * max_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * k @ k


def profile_sequence(base, field, profile) -> np.ndarray:
    """frames[t] = base + profile[t] * field; float32 [T,N,3]."""
    p = np.asarray(profile, dtype=np.float64)[:, None, None]
    return (base[None].astype(np.float64) + p * field[None]).astype(np.float32)


def rise_fall(apex: int, length: int) -> np.ndarray:
    t = np.arange(length, dtype=np.float64)
    return np.where(t <= apex, t / apex, np.maximum(0.3, 1 - (t - apex) / (length - apex)))


def make_raw(n_subjects=4, expressions=("eyebrow", "high_smile", "mouth_open"), length=18,
             seed=0, rigid=True):
    """A RawDataset-like object: subjects x expressions sequences with per-(s,e) amplitudes."""
    base, faces = cap_mesh(12)
    rng = np.random.default_rng(seed)
    seqs, amps = [], {}
    for si in range(n_subjects):
        subj = f"S{si:02d}"
        ident = base + rng.normal(scale=0.002, size=base.shape).astype(np.float32)
        for ei, expr in enumerate(expressions):
            amp = 0.5 + 0.5 * rng.uniform()
            amps[(subj, expr)] = amp
            apex = 6 + (si + ei) % 5
            frames = profile_sequence(ident, amp * mouth_field(base, ei), rise_fall(apex, length))
            if rigid:
                frames = frames.astype(np.float64)
                for t in range(1, length):
                    r = random_rotation(rng, 4.0)
                    frames[t] = frames[t] @ r.T + rng.normal(scale=0.003, size=3)
                frames = frames.astype(np.float32)
            seqs.append(SimpleNamespace(subject=subj, expression=expr, frames=frames))
    raw = SimpleNamespace(faces=faces, sequences=seqs,
                          subjects=[f"S{i:02d}" for i in range(n_subjects)],
                          expressions=list(expressions))
    return raw, amps


# ----------------------------------------------------------------------------- alignment

def test_weighted_kabsch_exact_and_proper():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    r_true = random_rotation(rng, 60.0)
    tgt = src @ r_true.T + np.array([0.1, -0.2, 0.3])
    r, t = weighted_kabsch(src, tgt, rng.uniform(0.1, 1.0, size=50))
    np.testing.assert_allclose(r, r_true, atol=1e-12)
    np.testing.assert_allclose(t, [0.1, -0.2, 0.3], atol=1e-12)
    # a mirror image cannot be reached by a proper rotation: still det +1
    r2, _ = weighted_kabsch(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(r2) == pytest.approx(1.0, abs=1e-12)


def test_alignment_recovers_known_rigid_motion():
    base, _ = cap_mesh(16)                      # 256 vertices
    field = mouth_field(base)
    assert (np.abs(field).sum(1) > 0).mean() < 0.45      # only part of the mesh deforms
    clean = profile_sequence(base, field, np.linspace(0, 1, 15)).astype(np.float64)
    rng = np.random.default_rng(7)
    rots = [np.eye(3)] + [random_rotation(rng, 8.0) for _ in range(14)]
    trans = [np.zeros(3)] + [rng.normal(scale=0.01, size=3) for _ in range(14)]
    moved = np.stack([x @ r.T + t for x, r, t in zip(clean, rots, trans)]).astype(np.float32)

    fit = align_sequence(moved)
    # aligned frames = the clean non-rigid sequence (float32 output), to well under a micron
    assert np.abs(fit.aligned - clean).max() < 1e-6
    # recovered motion is the inverse of the applied one
    for ti in range(15):
        np.testing.assert_allclose(fit.rotations[ti], rots[ti].T, atol=1e-6)
        np.testing.assert_allclose(fit.translations[ti], -rots[ti].T @ trans[ti], atol=1e-6)
        assert np.linalg.det(fit.rotations[ti]) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(fit.rotation_deg, rotation_angle_deg(np.stack(rots)), atol=1e-4)
    assert fit.rotation_deg[0] == 0.0 and fit.rotation_deg[1:].min() > 1.0
    # static weights never land on the deforming region
    assert np.all(np.abs(field[fit.weights > 0]).sum(1) == 0)

    # a plain (unweighted) Kabsch fit is pulled by the expression: much worse
    unweighted = align_sequence(moved, iterations=0)
    assert np.abs(unweighted.aligned - clean).max() > 100 * np.abs(fit.aligned - clean).max()


def test_no_align_keeps_raw_motion():
    base, _ = cap_mesh(10)
    seq = profile_sequence(base, mouth_field(base), rise_fall(6, 10)).astype(np.float64)
    seq[1:] += np.array([0.0, 0.0, 0.01])
    seq = seq.astype(np.float32)
    on = prepare_sequence(seq, PrepareConfig(frames=7))
    off = prepare_sequence(seq, PrepareConfig(frames=7, align=False))
    # aligned: the 1 cm shift is gone; raw: every vertex of the last frame moved >= 1 cm
    assert np.linalg.norm(on.deformations[-1], axis=-1).min() < 1e-6
    assert np.linalg.norm(off.deformations[-1], axis=-1).min() > 0.0099
    assert on.translation_m[1:].max() == pytest.approx(0.01, rel=1e-4)


# ----------------------------------------------------------------------------- selection

def test_subsequence_neutral_to_known_apex():
    base, _ = cap_mesh(10)
    field = mouth_field(base)
    prof = rise_fall(12, 25)
    seq = profile_sequence(base, field, prof)
    cfg = PrepareConfig(frames=13)
    ps = prepare_sequence(seq, cfg)
    assert ps.apex_frame == 12 and ps.source_frames == 25
    # 13 samples of 0..12 hit every source frame exactly: frame k = k/12 of the field
    expected = (np.arange(13) / 12.0)[:, None, None] * field[None]
    np.testing.assert_allclose(ps.deformations, expected, atol=2e-7)
    np.testing.assert_array_equal(ps.neutral, seq[0])
    assert ps.apex_magnitude == pytest.approx(deformation_magnitude(seq)[12], rel=1e-6)


def test_held_apex_cut_at_hold_start():
    base, _ = cap_mesh(16)
    field = mouth_field(base)
    t = np.arange(60, dtype=np.float64)
    prof = np.clip(t / 15, 0, 1) * np.where(t > 40, np.maximum(0.2, 1 - (t - 40) / 10), 1)
    rng = np.random.default_rng(11)
    seq = profile_sequence(base, field, prof) + rng.normal(scale=5e-5, size=(60, 256, 3))
    for seed in range(3):
        noisy = seq + np.random.default_rng(seed).normal(scale=5e-5, size=seq.shape)
        ps = prepare_sequence(noisy.astype(np.float32), PrepareConfig(frames=16))
        assert 14 <= ps.apex_frame <= 16, ps.apex_frame      # hold runs from 15 to 40
    # noiseless: exactly the first frame of the hold
    assert prepare_sequence(profile_sequence(base, field, prof), PrepareConfig()).apex_frame == 15


def test_resampling_exact_on_linear_sequence():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(30, 3)), rng.normal(size=(30, 3))
    seq = a[None] + np.arange(23.0)[:, None, None] * b[None]          # linear in time
    out = resample_linear(seq, 40)
    s = np.linspace(0, 22, 40)
    np.testing.assert_allclose(out, a[None] + s[:, None, None] * b[None], rtol=0, atol=1e-12)
    assert np.array_equal(out[0], seq[0]) and np.array_equal(out[-1], seq[-1])
    # upsampling and downsampling through prepare_sequence, apex at the last frame
    base, _ = cap_mesh(8)
    field = mouth_field(base)
    for length in (9, 90):
        lin = profile_sequence(base, field, np.linspace(0, 1, length))
        ps = prepare_sequence(lin, PrepareConfig(frames=40, align=False, smoothing="none", resample="linear",
                                                 neutral_hold=0.0))
        expected = np.linspace(0, 1, 40)[:, None, None] * field[None]
        np.testing.assert_allclose(ps.deformations, expected, atol=3e-7)
        np.testing.assert_allclose(ps.progression, np.linspace(0, 1, 40), atol=1e-6)


def test_progression_monotone_unit_range():
    base, _ = cap_mesh(10)
    rng = np.random.default_rng(5)
    t = np.arange(60)
    prof = np.clip(np.sin(np.pi * t / 70) + rng.normal(scale=0.05, size=60), 0, None)
    prof[0] = 0
    seq = profile_sequence(base, mouth_field(base), prof)
    for smoothing in ("gaussian", "savgol", "none"):
        ps = prepare_sequence(seq, PrepareConfig(smoothing=smoothing))
        p = ps.progression
        assert p.shape == (40,) and p.dtype == np.float32
        assert p[0] == 0.0 and p[-1] == 1.0
        assert np.all(np.diff(p) >= 0) and p.min() >= 0 and p.max() <= 1
        assert 0.2 < p[20] < 0.9          # not a step: it tracks the rising magnitude
    # the curve itself on a hand-made magnitude
    curve = progression_curve(np.array([0.1, 0.3, 0.2, 0.6, 1.1, 0.9]), apex=4)
    np.testing.assert_allclose(curve, [0, 0.2, 0.2, 0.5, 1.0])
    sm = smooth_curve(np.r_[np.zeros(10), 1.0, np.zeros(10)], "gaussian", sigma=2.0)
    assert sm.argmax() == 10 and sm.sum() == pytest.approx(1.0)


def test_degenerate_apex_skipped_with_warning_or_error():
    raw, _ = make_raw(n_subjects=3, rigid=False)
    base = raw.sequences[0].frames[0]
    bad = profile_sequence(base, mouth_field(base), np.linspace(1, 0, 18) * (np.arange(18) > 0))
    raw.sequences.append(SimpleNamespace(subject="S01", expression="eyebrow_extra", frames=bad))
    raw.sequences.append(SimpleNamespace(subject="S02", expression="still",
                                         frames=np.repeat(base[None], 10, 0)))
    cfg = PrepareConfig(frames=8, **SMALL)
    with pytest.warns(UserWarning) as record:
        ds = prepare_dataset(raw, cfg)
    messages = [str(w.message) for w in record]
    assert any("S01/eyebrow_extra" in m for m in messages)
    assert any("S02/still" in m for m in messages)
    assert ds.num_animations == 9
    assert [s["sequence"] for s in ds.stats["skipped"]] == ["S01/eyebrow_extra", "S02/still"]
    assert "eyebrow_extra" not in ds.classes
    with pytest.raises(AnimateMeError, match="S01/eyebrow_extra: apex at frame 1"):
        prepare_dataset(raw, PrepareConfig(frames=8, on_degenerate="error", **SMALL))


# ----------------------------------------------------------------------------- labels, split

def test_extremeness_max_one_per_class():
    ext = class_extremeness(np.array([2.0, 4.0, 1.0, 3.0, 3.0]), np.array([0, 0, 1, 1, 0]))
    np.testing.assert_allclose(ext, [0.5, 1.0, 1 / 3, 1.0, 0.75])
    raw, amps = make_raw(n_subjects=4)
    ds = prepare_dataset(raw, PrepareConfig(frames=10, **SMALL))
    for c, name in enumerate(ds.classes):
        m = (ds.label == c) & ~ds.is_test      # normalised over the training animations
        e = ds.extremeness[m]
        assert e.max() == 1.0 and (e == 1.0).sum() == 1 and np.all(e[e < 1] > 0)
        # the most extreme is the one synthesised with the largest amplitude, ratios match
        a = np.array([amps[(ds.subjects[s], name)] for s in ds.subject[m]])
        assert np.argmax(e) == np.argmax(a)
        np.testing.assert_allclose(e, a / a.max(), rtol=2e-3)
        mt = (ds.label == c) & ds.is_test
        at = np.array([amps[(ds.subjects[s], name)] for s in ds.subject[mt]])
        np.testing.assert_allclose(ds.extremeness[mt], np.minimum(at / a.max(), 1.0), rtol=2e-3)
    sig = ds.expression_signal("global")
    loc = ds.expression_signal("local")
    assert sig.shape == loc.shape == (12, 10, 3) and sig.dtype == np.float32
    np.testing.assert_allclose(loc.sum(-1), ds.progression)
    np.testing.assert_allclose(sig.sum(-1), ds.progression * ds.extremeness[:, None], rtol=1e-6)
    assert np.all(np.argmax(loc[:, -1], -1) == ds.label)
    with pytest.raises(AnimateMeError, match="scaling"):
        ds.expression_signal("both")


def test_subject_split_disjoint_and_seeded():
    subjects = [f"FaceTalk_{i:02d}" for i in range(12)]
    test = split_subjects(subjects, None, 0.25, seed=0)
    assert len(test) == 3 and set(test) <= set(subjects)
    assert split_subjects(subjects, None, 0.25, seed=0) == test
    assert any(split_subjects(subjects, None, 0.25, seed=s) != test for s in range(1, 5))
    assert split_subjects(subjects, ["FaceTalk_03", "FaceTalk_07"]) == ["FaceTalk_03", "FaceTalk_07"]
    assert split_subjects(subjects, None, 0.0) == []
    with pytest.raises(AnimateMeError, match="unknown"):
        split_subjects(subjects, ["nobody"])
    with pytest.raises(AnimateMeError, match="training subject"):
        split_subjects(subjects[:2], subjects[:2])

    raw, _ = make_raw(n_subjects=4)
    ds = prepare_dataset(raw, PrepareConfig(frames=6, test_subjects=["S02"], **SMALL))
    train_s = set(ds.subject[ds.train_indices].tolist())
    test_s = set(ds.subject[ds.test_indices].tolist())
    assert train_s.isdisjoint(test_s) and test_s == {2} and train_s == {0, 1, 3}
    assert ds.test_subjects == ["S02"] and ds.stats["test_subjects"] == ["S02"]
    assert len(ds.train_indices) + len(ds.test_indices) == ds.num_animations
    # template = mean neutral of the TRAIN animations (rigidly aligned to the first)
    tv = ds.template.vertices
    assert tv.shape == (144, 3)
    train_err = np.abs(tv - ds.neutral[ds.train_indices].mean(0)).max()
    test_err = np.abs(tv - ds.neutral[ds.test_indices].mean(0)).max()
    assert train_err < 5e-4 and test_err > 2 * train_err


# ----------------------------------------------------------------------------- dataset, io

def test_prepared_dataset_fields_and_rigid_stats():
    raw, _ = make_raw(n_subjects=4)
    ds = prepare_dataset(raw, PrepareConfig(frames=12, **SMALL))
    a = 12
    assert ds.neutral.shape == (a, 144, 3) and ds.neutral.dtype == np.float32
    assert ds.deformations.shape == (a, 12, 144, 3) and ds.deformations.dtype == np.float32
    assert np.all(ds.deformations[:, 0] == 0)
    assert ds.progression.shape == (a, 12) and ds.label.dtype == np.int64
    assert ds.is_test.dtype == bool and ds.is_test.sum() == 3        # 1 of 4 subjects held out
    assert ds.classes == ["eyebrow", "high_smile", "mouth_open"]
    # the rigid jitter (up to 4 deg, ~3 mm per axis) is reported; aligned apex frames keep the
    # synthetic expression: the upper (static) part of the face has no deformation
    rig = ds.stats["rigid"]
    assert 0.5 < rig["rotation_deg_mean"] < 4.0 and rig["rotation_deg_max"] <= 4.0 + 1e-6
    assert 1.0 < rig["translation_mm_mean"] < 15 and rig["translation_mm_max"] > 3
    base, _ = cap_mesh(12)
    static = base[:, 1] > 0.0
    assert np.abs(ds.deformations[:, :, static]).max() < 2e-6
    assert list(ds.apex_frame) == [6 + (s + e) % 5 for s in range(4) for e in range(3)]
    json.dumps(ds.stats)


def test_save_load_round_trip_exact(tmp_path):
    raw, _ = make_raw(n_subjects=3)
    ds = prepare_dataset(raw, PrepareConfig(frames=9, seed=3, **SMALL))
    path = ds.save(tmp_path / "prep.npz")
    side = json.loads((tmp_path / "prep.npz.json").read_text())
    assert side["config"]["frames"] == 9 and side["stats"]["animations"] == 9
    with np.load(path, allow_pickle=False) as z:     # plain arrays only
        assert z["classes"].dtype.kind == "U" and z["subjects"].dtype.kind == "U"
    back = PreparedDataset.load(path)
    for name in ("neutral", "deformations", "progression", "extremeness", "label", "subject",
                 "is_test", "apex_frame", "source_frames", "apex_magnitude"):
        a, b = getattr(ds, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert back.classes == ds.classes and back.subjects == ds.subjects
    assert back.config == ds.config and back.stats == ds.stats
    assert back.template == ds.template
    np.testing.assert_array_equal(back.expression_signal(), ds.expression_signal())


def test_load_foreign_or_corrupt_file(tmp_path):
    foreign = tmp_path / "other.npz"
    np.savez(foreign, weights=np.zeros(3))
    with pytest.raises(AnimateMeError) as err:
        PreparedDataset.load(foreign)
    msg = str(err.value)
    assert "other.npz" in msg and "prepared dataset" in msg and "\n" not in msg
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"definitely not a zip file" * 10)
    with pytest.raises(AnimateMeError, match="junk.npz.*unreadable"):
        PreparedDataset.load(junk)
    with pytest.raises(AnimateMeError, match="missing.npz"):
        PreparedDataset.load(tmp_path / "missing.npz")
    # a real file with a key removed / truncated
    raw, _ = make_raw(n_subjects=2)
    good = prepare_dataset(raw, PrepareConfig(frames=5, **SMALL)).save(tmp_path / "good.npz")
    with np.load(good, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files if k != "progression"}
    np.savez(tmp_path / "cut.npz", **d)
    with pytest.raises(AnimateMeError, match=r"cut.npz.*missing keys \['progression'\]"):
        PreparedDataset.load(tmp_path / "cut.npz")
    data = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(AnimateMeError, match="trunc.npz") as err:
        PreparedDataset.load(tmp_path / "trunc.npz")
    assert "\n" not in str(err.value)


def test_config_validation():
    with pytest.raises(AnimateMeError, match="PrepareConfig.frames"):
        PrepareConfig(frames=1)
    with pytest.raises(AnimateMeError, match="PrepareConfig.smoothing"):
        PrepareConfig(smoothing="box")
    cfg = PrepareConfig(test_subjects="A, B")
    assert cfg.test_subjects == ["A", "B"]
    assert PrepareConfig.from_dict(cfg.to_dict()) == cfg



def test_distinct_frame_selection_follows_the_motion():
    """The paper's selection: a long neutral hold and a held apex collapse; the motion keeps its frames."""
    from animateme.data.prepare import distinct_times

    base, _ = cap_mesh(8)
    field = mouth_field(base)
    # 30 frames of neutral hold then 30 of onset up to the apex (prepare cuts at the apex)
    prof = np.concatenate([np.zeros(30), np.linspace(0, 1, 31)[1:]])
    seq = profile_sequence(base, field, prof)
    t = distinct_times(seq, 40)
    assert t.shape == (40,) and t[0] == 0 and t[-1] == 59 and np.all(np.diff(t) > 0)
    assert set(range(30, 60)) <= set(t.astype(int).tolist())   # every moving frame is kept
    assert np.sum(t < 30) == 10                                # the hold gave up 20 of its 30
    # shorter than K: frames are inserted where consecutive frames differ most (the jump)
    short = profile_sequence(base, field, np.array([0, 0, 0, 0.1, 0.9, 1.0, 1.0]))
    ts = distinct_times(short, 12)
    assert ts.shape == (12,) and ts[0] == 0 and ts[-1] == 6 and np.all(np.diff(ts) > 0)
    assert np.sum((ts > 3) & (ts < 4)) >= 3     # most new frames between 0.1 and 0.9
    # exactly K frames: unchanged
    np.testing.assert_array_equal(distinct_times(seq[:40], 40), np.arange(40.0))


def test_neutral_is_the_mean_of_the_hold():
    base, _ = cap_mesh(8)
    field = mouth_field(base)
    prof = np.concatenate([np.zeros(12), np.linspace(0, 1, 41)[1:]])
    clean = profile_sequence(base, field, prof)
    rng = np.random.default_rng(0)
    noisy = clean + rng.normal(0, 1e-4, clean.shape)
    cfg = dict(frames=40, align=False)
    hold = prepare_sequence(noisy, PrepareConfig(**cfg))
    first = prepare_sequence(noisy, PrepareConfig(neutral_hold=0.0, **cfg))
    assert 8 <= hold.hold <= 13 and first.hold == 1
    err_hold = np.linalg.norm(hold.neutral - clean[0], axis=-1).mean()
    err_first = np.linalg.norm(first.neutral - clean[0], axis=-1).mean()
    assert err_hold < 0.45 * err_first        # ~1/sqrt(12) of the single-frame noise
    assert np.all(hold.deformations[0] == 0)


def test_extremeness_is_normalised_over_training_animations_only():
    mag = np.array([2.0, 4.0, 1.0, 3.0, 8.0])
    lab = np.array([0, 0, 1, 1, 0])
    train = np.array([True, True, True, True, False])   # the held-out animation 4 is the largest
    ext = class_extremeness(mag, lab, reference=train)
    np.testing.assert_allclose(ext, [0.5, 1.0, 1 / 3, 1.0, 1.0])   # held-out capped at 1
    # without a reference every animation counts (the held-out maximum would rescale training)
    np.testing.assert_allclose(class_extremeness(mag, lab), [0.25, 0.5, 1 / 3, 1.0, 1.0])
