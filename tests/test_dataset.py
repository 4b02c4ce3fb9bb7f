"""One dataset type (issue #14): PreparedDataset for training, evaluation, baselines and textures —
plain arrays (``from_arrays``), given index sets (``view``), landmarks, template-less data."""
from __future__ import annotations

import numpy as np
import pytest

from animateme.data.prepare import PreparedDataset, as_dataset
from animateme.errors import AnimateMeError
from animateme.evaluate.toy import toy_eval_data


@pytest.fixture(scope="module")
def data():
    return toy_eval_data(seed=2)


def test_views_keep_the_arrays_and_take_overlapping_sets(data, tmp_path):
    assert isinstance(data, PreparedDataset) and data.index_sets is None       # a plain subject split
    assert np.array_equal(data.test_indices, np.flatnonzero(data.is_test))
    items = data.train_indices[:5]
    v = data.view(test_indices=items)
    assert isinstance(v, PreparedDataset) and v.deformations is data.deformations
    assert np.array_equal(v.test_indices, items) and np.array_equal(v.train_indices, data.train_indices)
    assert set(v.test_subjects) <= set(data.train_subjects)                    # the sets overlap
    assert np.array_equal(v.is_test, data.is_test)                             # the split itself is kept
    assert np.array_equal(v.expression_signal(), data.expression_signal())
    with pytest.raises(AnimateMeError, match=r"test_indices: expected indices in \[0, 36\)"):
        data.view(test_indices=[99])
    # saved and loaded with its sets and landmarks
    v = PreparedDataset.from_arrays(**_fields(data), train_indices=[0, 1, 2], test_indices=[2, 5],
                                    template=data.template, landmarks=[3, 7, 11])
    back = PreparedDataset.load(v.save(tmp_path / "view.npz"))
    assert back.test_indices.tolist() == [2, 5] and back.train_indices.tolist() == [0, 1, 2]
    assert back.landmarks.tolist() == [3, 7, 11]
    assert PreparedDataset.load(data.save(tmp_path / "d.npz")).index_sets is None


def _fields(d):
    return {k: getattr(d, k) for k in ("deformations", "label", "subject", "neutral", "progression", "extremeness",
                                       "classes")}


def test_from_arrays_casts_checks_and_works_without_a_template(data, tmp_path):
    f = _fields(data)
    d = PreparedDataset.from_arrays(**{**f, "extremeness": f["extremeness"].astype(np.float64),
                                       "label": f["label"].astype(np.int32)},
                                    train_indices=data.train_indices, test_indices=data.test_indices,
                                    faces=data.faces)
    assert d.template is None and d.extremeness.dtype == np.float32 and d.label.dtype == np.int64
    assert d.subjects == [str(s) for s in range(int(data.subject.max()) + 1)]
    assert np.array_equal(d.faces, data.faces) and d.index_sets is None
    assert d.config.frames == data.num_frames
    for bad, match in (({"label": f["label"] + 5}, r"label: expected values in \[0, 3\)"),
                       ({"progression": f["progression"][:, :3]}, r"progression: expected shape"),
                       ({"deformations": f["deformations"][0]}, r"deformations: expected \[A,K,N,3\]")):
        with pytest.raises(AnimateMeError, match=match):
            PreparedDataset.from_arrays(**{**f, **bad}, train_indices=[0], test_indices=[1])
    with pytest.raises(AnimateMeError, match="expected a dataset with a mesh template"):
        d.save("never.npz")
    from animateme.train import TrainConfig, train

    with pytest.raises(AnimateMeError, match="data.template: expected a dataset with a mesh template to train on"):
        train(d, tmp_path / "run", TrainConfig(steps=1), progress=False)
    assert not (tmp_path / "run").exists()


def test_evaluation_names_are_the_one_type(data, tmp_path):
    from animateme.evaluate.data import EvalData, as_eval_data, load_eval_data

    assert as_eval_data(data) is data and as_dataset(data) is data
    with pytest.warns(DeprecationWarning, match="PreparedDataset.from_arrays"):
        old = EvalData(**_fields(data), train_indices=data.train_indices, test_indices=data.test_indices)
    assert isinstance(old, PreparedDataset) and np.array_equal(old.test_indices, data.test_indices)
    p = data.save(tmp_path / "p.npz")
    assert isinstance(load_eval_data(p), PreparedDataset) and isinstance(as_dataset(str(p)), PreparedDataset)
    with pytest.raises(AnimateMeError, match="expected a PreparedDataset, found int"):
        as_dataset(3)
    with pytest.warns(DeprecationWarning):
        assert data.to_prepared() is data
    with pytest.warns(DeprecationWarning):
        p = data.view(test_indices=data.test_indices[:2]).to_prepared()
    assert p.index_sets is None and p.test_indices.tolist() == data.test_indices[:2].tolist()


def test_fill_frame_gaps_fills_any_trailing_shape():
    from animateme.data.prepare import fill_frame_gaps

    t = np.arange(3, dtype=np.float32)[:, None, None, None] * np.ones((3, 2, 2, 3), np.float32) * 10
    out = fill_frame_gaps(t, np.array([1, 2, 4]))           # frame 3 missing: halfway between 2 and 4
    assert out.shape == (4, 2, 2, 3) and np.allclose(out[:, 0, 0, 0], [0, 10, 15, 20])


def test_texture_data_is_the_geometry_preparation_plus_textures(tmp_path):
    """load_texture_data = prepare_dataset's split, progression, extremeness and signal; the textures
    are sampled at the source times of the geometry's K frames (each frame's texture encodes its
    frame number, so the texture of frame k must read back its time)."""
    from PIL import Image

    from animateme.data.coma import read_dataset
    from animateme.data.prepare import PrepareConfig, prepare_dataset
    from animateme.data.synthetic import synthesize_dataset
    from animateme.texture.train import TextureTrainConfig, load_texture_data

    root = tmp_path / "ds"
    synthesize_dataset(root, subjects=3, vertices=300, expressions=["eyebrow", "mouth_open"], frames=14,
                       head_motion=False)
    raw = read_dataset(root, cache=False)
    for seq in raw.sequences:
        for j, p in enumerate(seq.frame_paths):
            Image.fromarray(np.full((8, 8, 3), 10 * j, np.uint8)).save((root / p).with_suffix(".png"))
    cfg = TextureTrainConfig(size=8, frames=5, scaling="global")
    td = load_texture_data(root, cfg, raw=raw)
    times = []
    geo = prepare_dataset(raw, PrepareConfig(frames=5, seed=cfg.seed, test_fraction=cfg.test_fraction),
                          template=False, on_sequence=lambda seq, ps: times.append(ps.times))
    assert td.dataset.template is None and np.array_equal(td.faces, raw.faces)
    for name in ("progression", "extremeness", "is_test", "label", "neutral"):
        assert np.array_equal(getattr(td.dataset, name), getattr(geo, name)), name
    assert td.names == geo.names and td.test_indices.tolist() == geo.test_indices.tolist()
    assert np.array_equal(td.signal, geo.expression_signal("global"))
    assert np.array_equal(td.label, np.eye(2, dtype=np.float32)[geo.label])
    # extremeness against the training animations only: each class's training maximum is exactly 1
    for c in range(2):
        assert td.extremeness[(geo.label == c) & ~geo.is_test].max() == 1.0
    # textures at the geometry's frames (the default "distinct" resampling: not the uniform grid)
    times = np.stack(times)
    assert np.abs(td.textures[..., 0, 0, 0] - np.rint(10 * times)).max() <= 1
    assert not np.allclose(times, np.linspace(0, times[:, -1:], 5, axis=1).squeeze(-1))
