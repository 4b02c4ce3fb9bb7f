"""animateme.expression: the one home of the expression signal (parse, progression, scaling,
class order), checked with numbers."""
from __future__ import annotations

import numpy as np
import pytest

from animateme.errors import AnimateMeError
from animateme.expression import (animation_signal, class_signal, dataset_signal, ordered_classes, parse_expression,
                                  progression_curve, reorder_classes)

CLASSES = ["bareteeth", "eyebrow", "mouth_open"]


def test_the_three_signals_agree():
    p = np.array([0.0, 0.25, 1.0], np.float32)
    one = class_signal(1, p, 0.6, 3)
    assert one.dtype == np.float32 and one.shape == (3, 3)
    np.testing.assert_array_equal(one[:, 1], p * np.float32(0.6))
    assert not one[:, [0, 2]].any()
    # a one-class weight vector through the user path gives the same signal
    np.testing.assert_array_equal(animation_signal(parse_expression("eyebrow", CLASSES), p, 0.6), one)
    # the dataset signal: global scaling multiplies by extremeness, local leaves it out
    lab, prog, ext = np.array([1, 2]), np.stack([p, p]), np.array([0.6, 0.5], np.float32)
    g, loc = dataset_signal(lab, prog, ext, 3, "global"), dataset_signal(lab, prog, ext, 3, "local")
    np.testing.assert_array_equal(g[0], one)
    np.testing.assert_array_equal(loc[1, :, 2], p)
    with pytest.raises(AnimateMeError, match="scaling"):
        dataset_signal(lab, prog, ext, 3, "both")


def test_mix_and_progression_presets():
    w = parse_expression("eyebrow=0.5,mouth_open=0.25", CLASSES)
    assert w.tolist() == [0.0, 0.5, 0.25]
    p = progression_curve("ease-in-out", 5)
    np.testing.assert_allclose(p, [0, 0.15625, 0.5, 0.84375, 1.0])
    np.testing.assert_allclose(animation_signal(w, p, 0.8)[2], [0.0, 0.2, 0.1], rtol=1e-6)


def test_reorder_and_order_classes():
    sig = np.arange(6, dtype=np.float32).reshape(2, 3)
    out = reorder_classes(sig, CLASSES, ["mouth_open", "x", "bareteeth", "eyebrow"])
    np.testing.assert_array_equal(out, [[2, 0, 0, 1], [5, 0, 3, 4]])
    assert reorder_classes(sig, CLASSES, CLASSES) is sig
    with pytest.raises(AnimateMeError, match="lacks eyebrow"):
        reorder_classes(sig, CLASSES, ["bareteeth", "mouth_open"])
    assert ordered_classes({"zeta", "eyebrow", "alpha", "bareteeth"}, ["eyebrow", "bareteeth", "cheeks_in"]) == \
        ["eyebrow", "bareteeth", "alpha", "zeta"]
