"""Preprocessing of 4D expression sequences into training animations (paper §4.1.1).

Per sequence (frames [T,N,3], metres):

1. **Rigid alignment** (``align=True``): every frame is aligned to the neutral (frame 0) by a
   weighted Kabsch fit on the least-moving vertices (:mod:`animateme.data.align`). The rotation
   (degrees) and translation (mm) removed are reported in ``stats["rigid"]``.
2. **Deformation magnitude** m_t = mean_v |x_t,v - x_0,v| (metres), smoothed over time with a
   Gaussian (``smoothing="gaussian"``, ``smoothing_sigma`` frames, edges replicated), or a
   Savitzky-Golay filter (``"savgol"``, ``savgol_window`` / ``savgol_order``), or not at all
   (``"none"``).
3. **Neutral -> apex sub-sequence**: apex = the frame of maximum smoothed magnitude, taken as
   the *first* frame within 3 noise sigmas of that maximum (noise = robust std from the
   magnitude's second differences), so a held apex is cut where the hold starts and a
   noiseless curve gives the exact argmax (up to ``apex_tolerance`` = 0.2 % of the rise); then
   refined to the first frame from 2r before to r after it (r = ceil(2 sigma) frames, or
   window//2 for Savitzky-Golay) whose raw magnitude is within the same margin of the raw
   maximum there (this undoes the shift smoothing gives an asymmetric peak and the late
   arrival of a smoothed hold). Frames 0..apex are kept. ``apex_noise_sigmas=0,
   apex_tolerance=0`` gives the plain argmax. A sequence whose apex is
   earlier than ``min_apex_frame`` (default 2), or which barely moves (apex magnitude below
   ``min_apex_magnitude`` metres), is skipped with a warning naming it
   (``on_degenerate="skip"``) or raises :class:`AnimateMeError` (``"error"``).
4. **Resampling** to K = ``frames`` frames by linear interpolation in time at
   s_k = k * apex / (K - 1) (exact on a sequence that is linear in time).
5. **Progression** p: the smoothed magnitude on 0..apex, made monotone with a cumulative max,
   then p = (c - c_0) / (c_apex - c_0), so p_0 = 0, p_apex = 1; interpolated at the same s_k.
6. **Extremeness** (the paper's "global" scaling): the raw magnitude of the apex frame divided
   by the largest apex magnitude among the *training* animations of the same expression, so the
   most extreme training animation of each class has extremeness exactly 1 (held-out ones are
   capped at 1; nothing about them leaks into the training signal).
7. **Subject-wise split**: ``test_subjects`` by name, or a seeded random ``test_fraction`` of the
   subjects (0.25 -> 3 of 12, like the paper's 9/3 split).

The template (spirals, down/up-sampling hierarchy) is built from the **mean neutral of the train
animations** (each neutral first rigidly aligned, unweighted Kabsch, to the first train neutral)
with the dataset's faces, ``hierarchy_factors`` and ``spiral_length``.

Deformations are d_i = x_i - x_0 in the neutral's frame (so ``deformations[:, 0] == 0``); x_0, the
neutral, is the mean of the sequence's leading neutral-hold frames (progression below
``neutral_hold``), which averages out registration noise.
"""
from __future__ import annotations

import json
import math
import os
import time
import warnings
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..utils import dumps_json

from ..errors import AnimateMeError
from ..expression import dataset_signal, ordered_classes
from ..mesh.io import check_face_array
from ..expression import dataset_signal as expression_signal  # noqa: F401  (the old name)
from ..utils import from_known_fields, save_npz_atomic, write_json_atomic
from .align import align_sequence, weighted_kabsch

FORMAT_NAME = "animateme.prepared"
FORMAT_VERSION = 1
SMOOTHINGS = ("gaussian", "savgol", "none")


@dataclass
class PrepareConfig:
    """Settings of :func:`prepare_dataset`; saved (as JSON) into every prepared artefact.

    frames: K, frames per prepared animation.
    align / align_iterations / static_fraction: rigid alignment to the neutral (see module doc).
    test_subjects: names of held-out subjects; None -> a seeded ``test_fraction`` of subjects.
    smoothing / smoothing_sigma (frames) / savgol_window / savgol_order: temporal smoothing of
      the deformation magnitude used for the apex and the progression.
    apex_noise_sigmas / apex_tolerance: the apex is the first frame within (noise_sigmas x the
      magnitude noise + tolerance x the rise) of the maximum magnitude, so a held apex is cut
      where the hold starts; min_apex_frame / min_apex_magnitude (metres) /
      on_degenerate ("skip" | "error").
    hierarchy_factors / spiral_length / spiral_dilation: passed to ``Template.build``.
    units: units of the source files (the reader converts them to metres; recorded here).
    neutral_hold: the neutral is the mean of the leading frames whose progression is below this
      fraction (the neutral hold a capture starts with; at most half the frames up to the apex),
      which averages out registration noise; 0 = frame 0 alone.
    resample: "distinct" (the paper's: keep the most distinct frames of a longer sequence,
      interpolate where frames differ most in a shorter one; :func:`distinct_times`) or
      "linear" (K frames evenly spaced in time).
    extremeness: what an animation's extremeness measures before the per-class normalisation:
      "vertices" (the apex frame's mean displacement over every vertex) or "landmarks" (over the
      ``landmarks`` vertex indices alone, the paper's "deformations at key facial landmarks from
      neutral to apex"; `data prepare --extremeness landmarks` reads them from ``--landmarks`` or
      the dataset's meta.json, which `data synth` writes with its 68 landmarks).
    """

    frames: int = 40
    align: bool = True
    test_subjects: list[str] | None = None
    test_fraction: float = 0.25
    seed: int = 0
    align_iterations: int = 10
    static_fraction: float = 0.3
    smoothing: str = "gaussian"
    smoothing_sigma: float = 2.0
    savgol_window: int = 7
    savgol_order: int = 2
    apex_tolerance: float = 0.002
    apex_noise_sigmas: float = 3.0
    min_apex_frame: int = 2
    min_apex_magnitude: float = 1e-6
    on_degenerate: str = "skip"
    hierarchy_factors: tuple[int, ...] = (4, 4, 4, 4)
    spiral_length: int = 9
    spiral_dilation: int = 1
    units: str = "m"
    neutral_hold: float = 0.05
    resample: str = "distinct"
    extremeness: str = "vertices"
    landmarks: list[int] | None = None

    def __post_init__(self) -> None:
        self.hierarchy_factors = tuple(int(f) for f in self.hierarchy_factors)
        if self.test_subjects is not None:
            if isinstance(self.test_subjects, str):
                self.test_subjects = [s for s in self.test_subjects.split(",") if s.strip()]
            self.test_subjects = [str(s).strip() for s in self.test_subjects]
        self.validate()

    def validate(self) -> None:
        """Raise :class:`AnimateMeError` naming the first bad field."""
        def bad(name: str, expected: str) -> None:
            raise AnimateMeError(f"PrepareConfig.{name}: expected {expected}, "
                                 f"found {getattr(self, name)!r}")
        if not isinstance(self.frames, (int, np.integer)) or self.frames < 2:
            bad("frames", "an integer >= 2")
        if not (0.0 <= float(self.test_fraction) < 1.0):
            bad("test_fraction", "a number in [0, 1)")
        if not (0.0 < float(self.static_fraction) <= 1.0):
            bad("static_fraction", "a number in (0, 1]")
        if int(self.align_iterations) < 0:
            bad("align_iterations", "an integer >= 0")
        if self.smoothing not in SMOOTHINGS:
            bad("smoothing", " | ".join(SMOOTHINGS))
        if float(self.smoothing_sigma) < 0:
            bad("smoothing_sigma", "a number >= 0")
        if int(self.savgol_window) < 1 or int(self.savgol_order) < 0:
            bad("savgol_window", "a window >= 1 and an order >= 0")
        if float(self.apex_noise_sigmas) < 0:
            bad("apex_noise_sigmas", "a number >= 0")
        if not (0.0 <= float(self.apex_tolerance) < 1.0):
            bad("apex_tolerance", "a fraction in [0, 1)")
        if int(self.min_apex_frame) < 1:
            bad("min_apex_frame", "an integer >= 1")
        if self.on_degenerate not in ("skip", "error"):
            bad("on_degenerate", "'skip' or 'error'")
        if int(self.spiral_length) < 1:
            bad("spiral_length", "an integer >= 1")
        if any(f < 1 for f in self.hierarchy_factors):
            bad("hierarchy_factors", "factors >= 1")
        if self.resample not in ("distinct", "linear"):
            bad("resample", "'distinct' or 'linear'")
        if not (0.0 <= float(self.neutral_hold) < 1.0):
            bad("neutral_hold", "a fraction in [0, 1)")
        if self.extremeness not in ("vertices", "landmarks"):
            bad("extremeness", "'vertices' or 'landmarks'")
        if self.landmarks is not None:
            lm = np.asarray(self.landmarks)
            if lm.ndim != 1 or lm.size == 0 or not np.issubdtype(lm.dtype, np.integer) or lm.min() < 0:
                bad("landmarks", "a non-empty list of vertex indices >= 0")
            self.landmarks = [int(v) for v in lm]
        if self.extremeness == "landmarks" and self.landmarks is None:
            bad("landmarks", "vertex indices with extremeness='landmarks'")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hierarchy_factors"] = list(self.hierarchy_factors)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PrepareConfig":
        return from_known_fields(cls, d)


# ----------------------------------------------------------------------------- per-sequence steps

def deformation_magnitude(frames: np.ndarray) -> np.ndarray:
    """Mean vertex displacement from frame 0 per frame: ``frames`` [T,N,3] -> float64 [T] (m)."""
    f = np.asarray(frames)
    d = f - f[:1]                                     # float32 input stays float32 (um-exact)
    return np.sqrt(np.einsum("tnd,tnd->tn", d, d)).mean(axis=-1, dtype=np.float64)


def smooth_curve(values: np.ndarray, method: str = "gaussian", sigma: float = 2.0,
                 window: int = 7, order: int = 2) -> np.ndarray:
    """Smooth a 1-D time series [T] (Gaussian of ``sigma`` frames with replicated edges,
    Savitzky-Golay of ``window``/``order``, or ``"none"``). Returns float64 [T]."""
    v = np.asarray(values, dtype=np.float64)
    if method == "none" or v.size < 3:
        return v.copy()
    if method == "gaussian":
        if sigma <= 0:
            return v.copy()
        from scipy.ndimage import gaussian_filter1d

        return gaussian_filter1d(v, sigma=float(sigma), mode="nearest")
    if method == "savgol":
        from scipy.signal import savgol_filter

        w = min(int(window), v.size if v.size % 2 == 1 else v.size - 1)
        if w % 2 == 0:
            w -= 1
        if w <= order:
            return v.copy()
        return savgol_filter(v, window_length=w, polyorder=int(order), mode="interp")
    raise AnimateMeError(f"smoothing: expected one of {', '.join(SMOOTHINGS)}, found {method!r}")


def magnitude_noise(magnitude: np.ndarray) -> float:
    """Robust white-noise level of a curve [T]: 1.4826 x MAD of its second differences / sqrt(6)
    (second differences of noise of std s have std s sqrt 6; those of a smooth or piecewise-
    linear signal are ~0, so a noiseless curve gives 0)."""
    v = np.asarray(magnitude, dtype=np.float64)
    if v.size < 3:
        return 0.0
    d2 = v[:-2] - 2.0 * v[1:-1] + v[2:]
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def find_apex(smoothed: np.ndarray, raw: np.ndarray | None = None, radius: int = 0,
              tolerance: float = 0.0, noise_sigmas: float = 3.0) -> int:
    """Apex frame from the ``smoothed`` magnitude [T] (and the unsmoothed ``raw`` one [T]).

    margin = ``noise_sigmas`` x the curve's noise (:func:`magnitude_noise`) + ``tolerance`` x the
    rise to the maximum. a = the first frame where ``smoothed`` comes within the margin of its
    maximum: the start of a held apex rather than a random frame on the plateau (on a noiseless
    curve with tolerance 0 this is the plain argmax). With ``raw`` and ``radius`` > 0, a is
    refined to the first frame in [a - 2 radius, a + radius] whose raw magnitude is within the
    margin of the raw maximum there: smoothing shifts an asymmetric peak towards its slower
    side and its Gaussian tails make a held apex reach the maximum late; the refinement undoes
    both, while single-frame spikes elsewhere cannot win.
    """
    sm = np.asarray(smoothed, dtype=np.float64)
    noise = magnitude_noise(raw) if raw is not None else 0.0
    top = sm.max()
    margin = noise_sigmas * noise + float(tolerance) * (top - sm[0])
    a = int(np.flatnonzero(sm >= top - margin)[0])
    if raw is None or radius <= 0:
        return a
    lo, hi = max(0, a - 2 * radius), min(len(raw), a + radius + 1)
    window = np.asarray(raw, dtype=np.float64)[lo:hi]
    return lo + int(np.flatnonzero(window >= window.max() - margin)[0])


def _refine_radius(config: "PrepareConfig") -> int:
    if config.smoothing == "gaussian":
        return int(math.ceil(2.0 * config.smoothing_sigma))
    if config.smoothing == "savgol":
        return int(config.savgol_window) // 2
    return 0


def frame_gaps(numbers: np.ndarray) -> tuple[int, int, int] | None:
    """The first gap in a sequence's frame numbers (sorted int [T]) as (before, after, missing),
    or None. The step is the sequence's most common one (a capture that saved every 2nd frame has
    no gap)."""
    n = np.asarray(numbers, np.int64)
    if n.size < 3:
        return None
    d = np.diff(n)
    vals, counts = np.unique(d, return_counts=True)
    step = int(vals[np.argmax(counts)])
    if step <= 0:
        return None
    j = np.flatnonzero(d > step)
    if j.size == 0:
        return None
    i = int(j[0])
    return int(n[i]), int(n[i + 1]), int(d[i] // step - 1 + (1 if d[i] % step else 0))


def fill_frame_gaps(frames: np.ndarray, numbers: np.ndarray) -> np.ndarray:
    """Frames [T,N,3] (or any [T,...], e.g. textures) at frame numbers ``numbers`` -> frames on the
    uniform grid of the most common step from the first to the last number, linearly interpolated
    across gaps (float32)."""
    n = np.asarray(numbers, np.float64)
    d = np.diff(n)
    vals, counts = np.unique(d, return_counts=True)
    step = float(vals[np.argmax(counts)])
    grid = np.arange(n[0], n[-1] + 0.5 * step, step)
    j = np.clip(np.searchsorted(n, grid, side="right") - 1, 0, len(n) - 2)
    f = np.asarray(frames, np.float64)
    w = ((grid - n[j]) / (n[j + 1] - n[j])).reshape((-1,) + (1,) * (f.ndim - 1))
    return (f[j] * (1.0 - w) + f[j + 1] * w).astype(np.float32)


def resample_times(length: int, frames: int) -> np.ndarray:
    """Sample times s_k = k (length-1)/(frames-1), k = 0..frames-1 (float64 [frames])."""
    return np.linspace(0.0, float(length - 1), int(frames))


def _frame_distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1).mean())


def distinct_times(frames: np.ndarray, k: int) -> np.ndarray:
    """The paper's frame selection (supplementary): times float64 [k] into ``frames`` [L,N,3]
    (first 0, last L-1, increasing).

    Longer than k: repeatedly drop the interior frame that differs least from a consecutive
    kept frame (mean vertex distance), so near-duplicate frames (a neutral hold, a held apex)
    go first and the kept frames follow the motion. Shorter than k: repeatedly insert a frame
    halfway between the two consecutive frames that differ most (linearly interpolated there).
    """
    x = np.asarray(frames)
    length = x.shape[0]
    k = int(k)
    if length == 1:
        return np.zeros(k)
    if length >= k:
        kept = list(range(length))
        gap = [_frame_distance(x[kept[j]], x[kept[j + 1]]) for j in range(length - 1)]  # gap[j]: j -> j+1
        while len(kept) > k:
            score = [min(gap[j - 1], gap[j]) for j in range(1, len(kept) - 1)]
            j = 1 + int(np.argmin(score))
            del kept[j]
            merged = _frame_distance(x[kept[j - 1]], x[kept[j]])
            gap[j - 1:j + 1] = [merged]
        return np.asarray(kept, dtype=np.float64)
    times = [float(t) for t in range(length)]
    gap = [_frame_distance(x[j], x[j + 1]) for j in range(length - 1)]
    while len(times) < k:
        j = int(np.argmax(gap))
        t = 0.5 * (times[j] + times[j + 1])
        times.insert(j + 1, t)
        gap[j:j + 1] = [0.5 * gap[j], 0.5 * gap[j]]
    return np.asarray(times, dtype=np.float64)


def resample_at(values: np.ndarray, times: np.ndarray) -> np.ndarray:
    """``values`` [L, ...] linearly interpolated at fractional frame ``times`` [k] -> float64 [k, ...]."""
    v = np.asarray(values, dtype=np.float64)
    t = np.clip(np.asarray(times, dtype=np.float64), 0.0, v.shape[0] - 1)
    i0 = np.floor(t).astype(np.int64)
    i1 = np.minimum(i0 + 1, v.shape[0] - 1)
    w = (t - i0).reshape((-1,) + (1,) * (v.ndim - 1))
    return v[i0] * (1.0 - w) + v[i1] * w


def resample_linear(values: np.ndarray, frames: int) -> np.ndarray:
    """Linearly resample ``values`` [L, ...] in time to [frames, ...] (float64).

    The first and last samples are exactly ``values[0]`` and ``values[-1]``; a sequence that is
    linear in time is reproduced exactly (up to float rounding).
    """
    v = np.asarray(values)
    length = v.shape[0]
    if length == 1:
        return np.repeat(v.astype(np.float64), frames, axis=0)
    s = resample_times(length, frames)
    i0 = np.clip(np.floor(s).astype(np.int64), 0, length - 1)
    i1 = np.minimum(i0 + 1, length - 1)
    frac = (s - i0).reshape((-1,) + (1,) * (v.ndim - 1))
    return v[i0].astype(np.float64) * (1.0 - frac) + v[i1].astype(np.float64) * frac


def progression_curve(smoothed: np.ndarray, apex: int) -> np.ndarray:
    """Progression on frames 0..apex from the smoothed magnitude ``smoothed`` [T]:
    cumulative max (monotone), shifted and scaled so p_0 = 0 and p_apex = 1. float64 [apex+1]."""
    c = np.maximum.accumulate(np.asarray(smoothed, dtype=np.float64)[: apex + 1])
    span = c[-1] - c[0]
    if span <= 0:
        return np.linspace(0.0, 1.0, apex + 1)
    p = np.clip((c - c[0]) / span, 0.0, 1.0)
    p[0], p[-1] = 0.0, 1.0
    return p


def class_extremeness(apex_magnitude: np.ndarray, label: np.ndarray,
                      reference: np.ndarray | None = None) -> np.ndarray:
    """Apex magnitude [A] divided by the maximum over the ``reference`` animations (bool [A];
    default all) with the same ``label`` [A], at most 1.

    The prepared set passes its *training* animations as the reference (nothing about the
    held-out ones leaks into the signal); the most extreme training animation of each class gets
    exactly 1 and a held-out animation beyond it is capped at 1. A class with no reference
    animation falls back to all of its animations. float32 [A].
    """
    mag = np.asarray(apex_magnitude, dtype=np.float64)
    lab = np.asarray(label)
    ref = np.ones(mag.shape, bool) if reference is None else np.asarray(reference, bool)
    out = np.zeros(mag.shape, dtype=np.float64)
    for c in np.unique(lab):
        m = lab == c
        r = m & ref if (m & ref).any() else m
        top = mag[r].max()
        out[m] = np.minimum(mag[m] / top, 1.0) if top > 0 else 1.0
        out[r & (mag == top)] = 1.0
    return out.astype(np.float32)


def split_subjects(subjects: Sequence[str], test_subjects: Sequence[str] | None = None,
                   test_fraction: float = 0.25, seed: int = 0) -> list[str]:
    """The held-out subject names (in ``subjects`` order).

    Explicit ``test_subjects`` must all be known; otherwise round(test_fraction * S) subjects
    (at least 1 when test_fraction > 0, and at least one subject always left for training) are
    drawn with ``numpy.random.default_rng(seed)``.
    """
    subjects = list(subjects)
    if test_subjects is not None:
        unknown = [s for s in test_subjects if s not in subjects]
        if unknown:
            raise AnimateMeError(f"test_subjects: expected names among {subjects}, found "
                                 f"unknown {unknown}")
        chosen = set(test_subjects)
    else:
        n = len(subjects)
        n_test = int(math.floor(float(test_fraction) * n + 0.5))
        if test_fraction > 0 and n >= 2:
            n_test = max(1, n_test)
        n_test = min(n_test, max(n - 1, 0))
        perm = np.random.default_rng(int(seed)).permutation(n)
        chosen = {subjects[i] for i in perm[:n_test]}
    if subjects and len(chosen) >= len(subjects):
        raise AnimateMeError(f"test_subjects: expected at least one training subject, found all "
                             f"{len(subjects)} subjects held out")
    return [s for s in subjects if s in chosen]


@dataclass(eq=False)
class PreparedSequence:
    """One sequence after :func:`prepare_sequence`. Arrays in metres."""

    neutral: np.ndarray          # float32 [N,3]
    deformations: np.ndarray     # float32 [K,N,3], d_k = x_k - x_0
    progression: np.ndarray      # float32 [K]
    apex_frame: int              # index in the source sequence
    source_frames: int           # T
    apex_magnitude: float        # raw mean vertex displacement of the apex frame (m)
    rotation_deg: np.ndarray     # float64 [apex+1] rigid rotation removed per kept frame
    translation_m: np.ndarray    # float64 [apex+1]
    correction_m: np.ndarray     # float64 [apex+1]
    align_iterations: int = 0    # weighted refits the alignment used
    times: np.ndarray | None = None  # float64 [K] source frame times of the K frames
    hold: int = 1                # leading source frames averaged into the neutral


class DegenerateSequence(ValueError):
    """A sequence with no usable neutral -> apex rise (apex too early, or no motion)."""


def prepare_sequence(frames: np.ndarray, config: PrepareConfig, name: str = "sequence"
                     ) -> PreparedSequence:
    """Align, select neutral->apex, resample and compute the progression of one sequence.

    ``frames`` [T,N,3] metres. Raises :class:`DegenerateSequence` (message naming ``name``) when
    the apex is before ``config.min_apex_frame`` or the sequence does not move.
    """
    raw = np.asarray(frames)
    if raw.ndim != 3 or raw.shape[-1] != 3 or raw.shape[0] < 1:
        raise AnimateMeError(f"{name}: expected frames [T,N,3], found shape {raw.shape}")
    if not np.all(np.isfinite(raw)):
        raise AnimateMeError(f"{name}: expected finite vertex positions, found NaN/inf")
    t_len = raw.shape[0]
    if config.align and t_len > 1:
        fit = align_sequence(raw, iterations=config.align_iterations,
                             static_fraction=config.static_fraction)
        aligned = fit.aligned
        rot, trans, corr = fit.rotation_deg, fit.translation_m, fit.correction_m
        used = fit.iterations
    else:
        used = 0
        aligned = np.asarray(raw, dtype=np.float32)
        rot = trans = corr = np.zeros(t_len)
    mag = deformation_magnitude(aligned)
    smoothed = smooth_curve(mag, config.smoothing, config.smoothing_sigma,
                            config.savgol_window, config.savgol_order)
    apex = find_apex(smoothed, mag, _refine_radius(config), config.apex_tolerance,
                     config.apex_noise_sigmas)
    if apex < config.min_apex_frame:
        raise DegenerateSequence(f"{name}: apex at frame {apex} of {t_len} (expected >= "
                                 f"{config.min_apex_frame}); no neutral->apex rise")
    if mag[apex] < config.min_apex_magnitude:
        raise DegenerateSequence(f"{name}: barely moves (apex magnitude "
                                 f"{mag[apex] * 1e3:.4g} mm)")
    sub = aligned[: apex + 1]
    if config.resample == "distinct":
        times = distinct_times(sub, config.frames)
    else:
        times = resample_times(apex + 1, config.frames)
    res = resample_at(sub, times)                                      # [K,N,3] float64
    pc = progression_curve(smoothed, apex)
    hold = 1   # leading frames below neutral_hold progression, at most half the rise
    if config.neutral_hold > 0:
        hold = int(np.clip(np.argmax(pc >= float(config.neutral_hold)), 1, max(1, (apex + 1) // 2)))
    neutral = np.asarray(sub[:hold], dtype=np.float64).mean(0)
    deformations = (res - neutral).astype(np.float32)
    deformations[0] = 0.0
    prog = resample_at(pc, times)
    prog = np.clip(np.maximum.accumulate(prog), 0.0, 1.0)
    prog[0], prog[-1] = 0.0, 1.0
    return PreparedSequence(
        neutral=neutral.astype(np.float32),
        deformations=deformations,
        progression=prog.astype(np.float32),
        apex_frame=apex,
        source_frames=t_len,
        apex_magnitude=float(mag[apex]),
        rotation_deg=np.asarray(rot[: apex + 1]),
        translation_m=np.asarray(trans[: apex + 1]),
        correction_m=np.asarray(corr[: apex + 1]),
        align_iterations=used,
        times=times,
        hold=hold,
    )


# ----------------------------------------------------------------------------- the dataset

_ARRAY_KEYS = ("neutral", "deformations", "progression", "extremeness", "label", "subject",
               "is_test", "classes", "subjects", "apex_frame", "source_frames", "apex_magnitude")
_REQUIRED_KEYS = ("format", "format_version", "config_json", "stats_json") + _ARRAY_KEYS


class AnimationArrays:
    """Sizes, names and the expression signal of :class:`PreparedDataset` (the one dataset type of
    training, evaluation, the baselines and the textures), computed from the fields
    ``deformations`` [A,K,N,3], ``neutral`` [A,N,3], ``progression`` [A,K], ``extremeness`` [A],
    ``label`` [A], ``subject`` [A], ``classes`` and ``subjects``."""

    @property
    def num_animations(self) -> int:
        return int(self.deformations.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.deformations.shape[1])

    @property
    def num_vertices(self) -> int:
        return int(self.deformations.shape[2])

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    @property
    def names(self) -> list[str]:
        """"subject/expression" of each animation [A]."""
        return [f"{self.subjects[s]}/{self.classes[c]}" for s, c in zip(self.subject, self.label)]

    def animation(self, index: int) -> np.ndarray:
        """Absolute frames float32 [K,N,3] of animation ``index`` (neutral + deformations)."""
        return self.neutral[index][None] + self.deformations[index]

    def expression_signal(self, scaling: str = "global") -> np.ndarray:
        """Conditioning signal float32 [A,K,M]: onehot(label) * progression (* extremeness).

        ``scaling="global"`` multiplies by the per-class extremeness (paper's global scaling);
        ``"local"`` leaves it out, so every animation reaches 1 at its apex.
        """
        return dataset_signal(self.label, self.progression, self.extremeness, self.num_classes, scaling)


@dataclass(eq=False)
class PreparedDataset(AnimationArrays):
    """Prepared animations, A of them, each K frames of N vertices (metres): the one dataset type
    of training, evaluation, the baselines and the textures.

    template: :class:`animateme.mesh.template.Template` (spirals, D/U hierarchy), or None for
    arrays without one (``faces`` then; training, saving and the spiral baselines need it).
    classes [M] / subjects [S]: names; ``label`` int64 [A] indexes ``classes``,
    ``subject`` int64 [A] indexes ``subjects``.
    neutral float32 [A,N,3]; deformations float32 [A,K,N,3] (d_k = x_k - x_0);
    progression float32 [A,K] in [0,1] (p_0 = 0, apex 1); extremeness float32 [A] (max 1 per
    class, over the training animations); is_test bool [A]; config: :class:`PrepareConfig`
    (default: one for K frames); stats: dict.
    apex_frame int64 [A] / source_frames int64 [A]: apex index and length of the source sequence;
    apex_magnitude float32 [A]: mean vertex displacement of the apex frame (metres).
    landmarks int64 [L] or None: landmark vertex indices (the MO3DGAN baseline's; None = its own
    choice). faces int64 [F,3]: the template's (given where there is no template).
    index_sets: None (``train_indices`` / ``test_indices`` follow ``is_test``) or explicit
    (train int64 [*], test int64 [*]) sets, which may overlap or leave animations out:
    :meth:`view` / :meth:`from_arrays` set them (e.g. the report's training-subject view).
    """

    template: Any
    classes: list[str]
    subjects: list[str]
    neutral: np.ndarray
    deformations: np.ndarray
    progression: np.ndarray
    extremeness: np.ndarray
    label: np.ndarray
    subject: np.ndarray
    is_test: np.ndarray
    config: PrepareConfig | None = None
    stats: dict = field(default_factory=dict)
    apex_frame: np.ndarray | None = None
    source_frames: np.ndarray | None = None
    apex_magnitude: np.ndarray | None = None
    landmarks: np.ndarray | None = None
    faces: np.ndarray | None = None
    index_sets: tuple | None = None

    def __post_init__(self) -> None:
        a = self.neutral.shape[0]
        if self.config is None:
            self.config = PrepareConfig(frames=max(2, int(self.deformations.shape[1])))
        if self.apex_frame is None:
            self.apex_frame = np.full(a, -1, dtype=np.int64)
        if self.source_frames is None:
            self.source_frames = np.full(a, -1, dtype=np.int64)
        if self.apex_magnitude is None:
            self.apex_magnitude = np.mean(
                np.linalg.norm(self.deformations[:, -1], axis=-1), axis=-1).astype(np.float32)
        if self.faces is None and self.template is not None:
            self.faces = self.template.faces
        if self.faces is not None:
            self.faces = np.asarray(self.faces, dtype=np.int64)
        if self.landmarks is None:
            self.landmarks = _dataset_landmarks(self.template, self.stats)
        if self.landmarks is not None:
            self.landmarks = np.asarray(self.landmarks, dtype=np.int64).reshape(-1)
        if self.index_sets is not None:
            sets = tuple(np.asarray(i, dtype=np.int64).reshape(-1) for i in self.index_sets)
            for name, idx in zip(("train_indices", "test_indices"), sets):
                if idx.size and (idx.min() < 0 or idx.max() >= a):
                    raise AnimateMeError(f"{name}: expected indices in [0, {a}), found [{idx.min()}, {idx.max()}]")
            self.index_sets = sets

    @classmethod
    def from_arrays(cls, deformations, label, subject, neutral, progression, extremeness, classes,
                    train_indices, test_indices, subjects=(), faces=None, template=None,
                    landmarks=None) -> "PreparedDataset":
        """A dataset from plain arrays (what ``evaluate.data.EvalData`` took): deformations
        [A,K,N,3] metres, label [A], subject [A], neutral [A,N,3], progression [A,K], extremeness
        [A], classes, train / test indices (given sets, which may overlap), subject names
        (default "0", "1", ...), faces or a template, landmarks. Arrays are cast to the
        dataset's dtypes and checked (one AnimateMeError naming the field)."""
        deformations = np.asarray(deformations, dtype=np.float32)
        if deformations.ndim != 4 or deformations.shape[-1] != 3:
            raise AnimateMeError(f"deformations: expected [A,K,N,3], found shape {list(deformations.shape)}")
        a, k, n, _ = deformations.shape
        label = np.asarray(label, dtype=np.int64).reshape(-1)
        subject = np.asarray(subject, dtype=np.int64).reshape(-1)
        neutral = np.asarray(neutral, dtype=np.float32)
        progression = np.asarray(progression, dtype=np.float32)
        extremeness = np.asarray(extremeness, dtype=np.float32).reshape(-1)
        classes = [str(c) for c in classes]
        subjects = [str(s) for s in subjects] or [str(s) for s in range(int(subject.max(initial=-1)) + 1)]
        for name, arr, shape in (("label", label, (a,)), ("subject", subject, (a,)), ("neutral", neutral, (a, n, 3)),
                                 ("progression", progression, (a, k)), ("extremeness", extremeness, (a,))):
            if arr.shape != shape:
                raise AnimateMeError(f"{name}: expected shape {list(shape)}, found {list(arr.shape)}")
        if a and (label.min() < 0 or label.max() >= len(classes)):
            raise AnimateMeError(f"label: expected values in [0, {len(classes)}), found [{label.min()}, {label.max()}]")
        if a and (subject.min() < 0 or subject.max() >= len(subjects)):
            raise AnimateMeError(f"subject: expected values in [0, {len(subjects)}), "
                                 f"found [{subject.min()}, {subject.max()}]")
        train = np.asarray(train_indices, dtype=np.int64).reshape(-1)
        test = np.asarray(test_indices, dtype=np.int64).reshape(-1)
        for name, idx in (("train_indices", train), ("test_indices", test)):
            if idx.size and (idx.min() < 0 or idx.max() >= a):
                raise AnimateMeError(f"{name}: expected indices in [0, {a}), found [{idx.min()}, {idx.max()}]")
        is_test = np.zeros(a, bool)
        is_test[test] = True
        partition = (np.array_equal(train, np.flatnonzero(~is_test))
                     and np.array_equal(test, np.flatnonzero(is_test)))
        if template is not None and int(np.asarray(template.vertices).shape[0]) != n:
            raise AnimateMeError(f"template: expected {n} vertices, found {np.asarray(template.vertices).shape[0]}")
        return cls(template=template, classes=classes, subjects=subjects, neutral=neutral,
                   deformations=deformations, progression=progression, extremeness=extremeness, label=label,
                   subject=subject, is_test=is_test, faces=faces, landmarks=landmarks,
                   index_sets=None if partition else (train, test))

    def view(self, train_indices=None, test_indices=None) -> "PreparedDataset":
        """The same arrays (not copied) with other index sets: ``train_indices`` / ``test_indices``
        (int [*], None = this dataset's), e.g. the report's held-out protocol run on training
        subjects. The result is a PreparedDataset; ``is_test`` (the file's split) is kept."""
        from dataclasses import replace

        train = self.train_indices if train_indices is None else train_indices
        test = self.test_indices if test_indices is None else test_indices
        return replace(self, index_sets=(train, test))

    def to_prepared(self) -> "PreparedDataset":
        """Deprecated (``EvalData.to_prepared``; the evaluation's data already is a PreparedDataset):
        this dataset with a plain subject split (``is_test`` = the test set), checked to have a template."""
        import warnings
        from dataclasses import replace

        warnings.warn("to_prepared() is deprecated: the evaluation's data is a PreparedDataset", DeprecationWarning,
                      stacklevel=2)
        if self.template is None:
            raise AnimateMeError("template: expected a Template to build a PreparedDataset, found None")
        if self.index_sets is None:
            return self
        is_test = np.zeros(self.num_animations, bool)
        is_test[self.test_indices] = True
        return replace(self, is_test=is_test, index_sets=None)

    # -- views (sizes, names, the signal: AnimationArrays)
    @property
    def train_indices(self) -> np.ndarray:
        """int64 [A_train]: animations of training subjects (or the view's training set)."""
        if self.index_sets is not None:
            return self.index_sets[0]
        return np.flatnonzero(~self.is_test).astype(np.int64)

    @property
    def test_indices(self) -> np.ndarray:
        """int64 [A_test]: animations of held-out subjects (or the view's test set)."""
        if self.index_sets is not None:
            return self.index_sets[1]
        return np.flatnonzero(self.is_test).astype(np.int64)

    @property
    def train_subjects(self) -> list[str]:
        return sorted({self.subjects[i] for i in self.subject[self.train_indices]},
                      key=self.subjects.index)

    @property
    def test_subjects(self) -> list[str]:
        return sorted({self.subjects[i] for i in self.subject[self.test_indices]},
                      key=self.subjects.index)

    def signal_for(self, label: int, progression, intensity: float) -> np.ndarray:
        """float32 [K,M]: the expression signal of one requested animation of class ``label``
        (``expression.class_signal``)."""
        from ..expression import class_signal

        return class_signal(label, progression, intensity, self.num_classes)

    # -- persistence
    @staticmethod
    def sidecar_path(path: str | os.PathLike) -> Path:
        """The JSON written beside ``path``: ``<path>.json`` (e.g. prepared.npz.json)."""
        p = Path(path)
        return p.with_name(p.name + ".json")

    def metadata(self) -> dict:
        return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
                "config": self.config.to_dict(), "stats": self.stats}

    def save(self, path: str | os.PathLike) -> Path:
        """Write one .npz (no pickled objects) and ``<path>.json`` (config + stats). Atomic.
        The landmarks and a view's index sets are kept (optional keys)."""
        path = Path(path)
        if self.template is None:
            raise AnimateMeError(f"{path}: expected a dataset with a mesh template to save, found none")
        arrays: dict[str, np.ndarray] = dict(self.template.to_arrays(prefix="template/"))
        if self.landmarks is not None:
            arrays["landmarks"] = np.asarray(self.landmarks, dtype=np.int64)
        if self.index_sets is not None:
            arrays["train_indices"], arrays["test_indices"] = (np.asarray(i, dtype=np.int64) for i in self.index_sets)
        arrays.update(
            format=np.array(FORMAT_NAME),
            format_version=np.array(FORMAT_VERSION, dtype=np.int64),
            config_json=np.array(dumps_json(self.config.to_dict())),
            stats_json=np.array(dumps_json(self.stats)),
            neutral=np.ascontiguousarray(self.neutral, dtype=np.float32),
            deformations=np.ascontiguousarray(self.deformations, dtype=np.float32),
            progression=np.asarray(self.progression, dtype=np.float32),
            extremeness=np.asarray(self.extremeness, dtype=np.float32),
            label=np.asarray(self.label, dtype=np.int64),
            subject=np.asarray(self.subject, dtype=np.int64),
            is_test=np.asarray(self.is_test, dtype=bool),
            classes=_str_array(self.classes),
            subjects=_str_array(self.subjects),
            apex_frame=np.asarray(self.apex_frame, dtype=np.int64),
            source_frames=np.asarray(self.source_frames, dtype=np.int64),
            apex_magnitude=np.asarray(self.apex_magnitude, dtype=np.float32),
        )
        save_npz_atomic(path, **arrays)
        write_json_atomic(self.sidecar_path(path), self.metadata())
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "PreparedDataset":
        """Read a file written by :meth:`save`; a foreign or corrupt file raises a one-line
        :class:`AnimateMeError` naming it."""
        path = Path(path)
        if not path.is_file():
            raise AnimateMeError(f"{path}: expected a prepared dataset (.npz), found no such file")
        what = "an animateme prepared dataset (.npz from `animateme data prepare`)"
        try:
            with np.load(path, allow_pickle=False) as z:
                keys = set(z.files)
                if "format" not in keys or str(z["format"][()]) != FORMAT_NAME:
                    shown = ", ".join(sorted(keys)[:6]) + (", ..." if len(keys) > 6 else "")
                    raise AnimateMeError(f"{path}: expected {what}, found a file with keys "
                                         f"[{shown}]")
                missing = [k for k in _REQUIRED_KEYS if k not in keys]
                if missing:
                    raise AnimateMeError(f"{path}: expected {what}, found it missing keys "
                                         f"{missing}")
                version = int(z["format_version"][()])
                if version > FORMAT_VERSION:
                    raise AnimateMeError(f"{path}: expected prepared format version <= "
                                         f"{FORMAT_VERSION}, found {version}")
                data = {k: z[k] for k in z.files}
        except AnimateMeError:
            raise
        except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
            raise AnimateMeError(f"{path}: expected {what}, found an unreadable file "
                                 f"({_one_line(exc)})") from None
        try:
            config = PrepareConfig.from_dict(json.loads(str(data["config_json"][()])))
            stats = json.loads(str(data["stats_json"][()]))
        except (ValueError, TypeError, AnimateMeError) as exc:
            raise AnimateMeError(f"{path}: expected valid config/stats JSON, found "
                                 f"{_one_line(exc)}") from None
        from ..mesh.template import Template

        try:
            template = Template.from_arrays(data, prefix="template/")
        except AnimateMeError as exc:
            raise AnimateMeError(f"{path}: {_one_line(exc).split(': ', 1)[-1]}") from None
        except Exception as exc:  # noqa: BLE001 - any failure here means a corrupt template
            raise AnimateMeError(f"{path}: expected template/* arrays of a mesh template, found "
                                 f"{_one_line(exc)}") from None
        ds = cls(
            template=template,
            classes=[str(s) for s in data["classes"].tolist()],
            subjects=[str(s) for s in data["subjects"].tolist()],
            neutral=data["neutral"], deformations=data["deformations"],
            progression=data["progression"], extremeness=data["extremeness"],
            label=data["label"], subject=data["subject"], is_test=data["is_test"],
            config=config, stats=stats, apex_frame=data["apex_frame"],
            source_frames=data["source_frames"], apex_magnitude=data["apex_magnitude"],
            landmarks=data.get("landmarks"),
            index_sets=(data["train_indices"], data["test_indices"]) if "train_indices" in data else None,
        )
        _validate(ds, str(path))
        return ds


def as_dataset(obj: Any) -> PreparedDataset:
    """A :class:`PreparedDataset` from a PreparedDataset (returned as is), a path to a prepared
    file, or any object with its array fields (``deformations``, ``label``, ``subject``,
    ``neutral``, ``progression``, ``extremeness``, ``classes``, ``train_indices``,
    ``test_indices``; optional ``subjects``, ``template`` / ``faces``, ``landmarks``)."""
    if isinstance(obj, PreparedDataset):
        return obj
    if isinstance(obj, (str, os.PathLike)):
        return PreparedDataset.load(obj)
    template = getattr(obj, "template", None)
    try:
        return PreparedDataset.from_arrays(
            deformations=obj.deformations, label=obj.label, subject=obj.subject, neutral=obj.neutral,
            progression=obj.progression, extremeness=obj.extremeness, classes=list(obj.classes),
            train_indices=obj.train_indices, test_indices=obj.test_indices,
            subjects=list(getattr(obj, "subjects", []) or []),
            faces=getattr(template, "faces", None) if template is not None else getattr(obj, "faces", None),
            template=template,
            landmarks=getattr(obj, "landmarks", None))
    except AttributeError as exc:
        raise AnimateMeError(f"data: expected a PreparedDataset, found {type(obj).__name__} ({exc})") from None


def _dataset_landmarks(template: Any, stats: Any) -> Any:
    """Landmark vertex indices a dataset carries (the template's ``landmarks`` attribute or
    config entry, or ``stats["landmarks"]``), else None (the MO3DGAN baseline then picks its own)."""
    lm = getattr(template, "landmarks", None) if template is not None else None
    if lm is None and template is not None:
        cfg = getattr(template, "config", None) or {}
        lm = cfg.get("landmarks") if isinstance(cfg, dict) else None
    if lm is None and isinstance(stats, dict):
        lm = stats.get("landmarks")
    return lm


def _validate(ds: PreparedDataset, source: str) -> None:
    """Check shapes, dtypes and index ranges; raise a one-line AnimateMeError naming ``source``."""
    def need(ok: bool, fld: str, expected: str, found: Any) -> None:
        if not ok:
            raise AnimateMeError(f"{source}: {fld}: expected {expected}, found {found}")

    d = ds.deformations
    need(d.ndim == 4 and d.shape[-1] == 3, "deformations", "[A,K,N,3]", d.shape)
    a, k, n, _ = d.shape
    need(d.dtype == np.float32, "deformations", "float32", d.dtype)
    need(ds.neutral.shape == (a, n, 3), "neutral", f"[{a},{n},3]", ds.neutral.shape)
    need(ds.progression.shape == (a, k), "progression", f"[{a},{k}]", ds.progression.shape)
    for name in ("extremeness", "label", "subject", "is_test", "apex_frame", "source_frames",
                 "apex_magnitude"):
        arr = getattr(ds, name)
        need(arr.shape == (a,), name, f"[{a}]", arr.shape)
    need(ds.label.dtype.kind in "iu" and ds.subject.dtype.kind in "iu", "label/subject",
         "integer arrays", (ds.label.dtype, ds.subject.dtype))
    need(ds.is_test.dtype == bool, "is_test", "bool", ds.is_test.dtype)
    if a:
        need(0 <= ds.label.min() and ds.label.max() < len(ds.classes), "label",
             f"indices < {len(ds.classes)} classes", (ds.label.min(), ds.label.max()))
        need(0 <= ds.subject.min() and ds.subject.max() < len(ds.subjects), "subject",
             f"indices < {len(ds.subjects)} subjects", (ds.subject.min(), ds.subject.max()))
    tn = int(np.asarray(ds.template.vertices).shape[0])
    need(tn == n, "template", f"{n} vertices", tn)
    if ds.landmarks is not None and ds.landmarks.size:
        need(0 <= ds.landmarks.min() and ds.landmarks.max() < n, "landmarks", f"vertex indices < {n}",
             (ds.landmarks.min(), ds.landmarks.max()))


def _str_array(names: Sequence[str]) -> np.ndarray:
    names = [str(s) for s in names]
    return np.array(names, dtype=f"<U{max([1] + [len(s) for s in names])}")


def _one_line(exc: BaseException) -> str:
    msg = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {msg}"[:200] if msg else type(exc).__name__


# ----------------------------------------------------------------------------- the pipeline

def _ordered_classes(raw: Any, present: set[str]) -> list[str]:
    """The dataset's own class order, then CoMA's, then the rest sorted."""
    from . import EXPRESSIONS

    return ordered_classes(present, list(getattr(raw, "expressions", None) or []) + list(EXPRESSIONS))


def _ordered_subjects(raw: Any, seqs: Sequence[Any]) -> list[str]:
    out = [str(s) for s in (getattr(raw, "subjects", None) or [])]
    seen = set(out)
    extra = sorted({str(s.subject) for s in seqs} - seen)
    return out + extra


def _template_vertices(neutrals: np.ndarray) -> np.ndarray:
    """Mean of ``neutrals`` [A,N,3] after rigidly aligning each (unweighted) to the first."""
    ref = neutrals[0].astype(np.float64)
    acc = np.zeros_like(ref)
    for x in neutrals:
        r, t = weighted_kabsch(x, ref)
        acc += x.astype(np.float64) @ r.T + t
    return (acc / len(neutrals)).astype(np.float32)


def prepare_dataset(raw: Any, config: PrepareConfig | None = None,
                    progress: Callable[[int, int, str], None] | None = None, *, template: bool = True,
                    on_sequence: Callable[[Any, PreparedSequence], None] | None = None) -> PreparedDataset:
    """Turn a :class:`animateme.data.coma.RawDataset` (``faces`` int64 [F,3], ``sequences`` of
    RawSequence(subject, expression, frames [T,N,3] metres)) into a :class:`PreparedDataset`.

    ``progress(i, n, name)`` is called after each sequence. Degenerate sequences are skipped with
    a ``UserWarning`` naming them (listed in ``stats["skipped"]``) unless
    ``config.on_degenerate == "error"``. ``template=False`` skips the mesh hierarchy (the dataset
    then has ``faces`` and no template: the texture loader's case). ``on_sequence(seq, prepared)``
    is called for every kept sequence, in the dataset's order, with its
    :class:`PreparedSequence` (apex, source ``times`` of the K frames; its arrays are already
    moved into the dataset): what the texture loader needs to sample textures at the same frames.
    """
    config = config or PrepareConfig()
    config.validate()
    if config.extremeness == "landmarks" and getattr(raw, "sequences", None):
        nv = int(raw.sequences[0].frames.shape[1])
        if max(config.landmarks) >= nv:  # before the long work
            raise AnimateMeError(f"landmarks: expected vertex indices below {nv}, found {max(config.landmarks)}")
    t_start = time.perf_counter()
    seqs = list(getattr(raw, "sequences", []) or [])
    if not seqs:
        raise AnimateMeError("dataset: expected at least one sequence, found none")
    n_vertices = int(np.asarray(seqs[0].frames).shape[1]) if np.ndim(seqs[0].frames) == 3 else -1
    faces = check_face_array(np.asarray(raw.faces, dtype=np.int64), max(n_vertices, 0), source="dataset faces",
                             nonempty=True)

    subjects = _ordered_subjects(raw, seqs)
    test_subjects = split_subjects(subjects, config.test_subjects, config.test_fraction,
                                   config.seed)
    test_set = set(test_subjects)
    k = int(config.frames)
    total = len(seqs)
    neutral = np.empty((total, n_vertices, 3), dtype=np.float32)
    deform = np.empty((total, k, n_vertices, 3), dtype=np.float32)
    prog = np.empty((total, k), dtype=np.float32)
    kept: list[tuple[Any, PreparedSequence]] = []
    skipped: list[dict] = []
    gaps: list[dict] = []
    rot_all, trans_all, corr_all = [], [], []
    for i, seq in enumerate(seqs):
        name = f"{seq.subject}/{seq.expression}"
        frames = np.asarray(seq.frames)
        if frames.ndim != 3 or frames.shape[1:] != (n_vertices, 3):
            raise AnimateMeError(f"{name}: expected frames [T,{n_vertices},3], found "
                                 f"{frames.shape}")
        nums = getattr(seq, "frame_numbers", None)
        if nums is not None and len(nums) == frames.shape[0]:
            gap = frame_gaps(nums)
            if gap is not None:
                msg = (f"{name}: frame numbers jump from {gap[0]} to {gap[1]} ({gap[2]} frame(s) missing); "
                       "the frame numbers are used as time (frames interpolated across the gap)")
                if config.on_degenerate == "error":
                    raise AnimateMeError(msg + "; --on-degenerate error refuses it")
                warnings.warn(msg, UserWarning, stacklevel=2)
                gaps.append({"sequence": name, "from": int(gap[0]), "to": int(gap[1]), "missing": int(gap[2]),
                             "reason": msg})
                frames = fill_frame_gaps(frames, nums)
        try:
            ps = prepare_sequence(frames, config, name=name)
        except DegenerateSequence as exc:
            if config.on_degenerate == "error":
                raise AnimateMeError(str(exc)) from None
            warnings.warn(f"skipping {exc}", UserWarning, stacklevel=2)
            skipped.append({"sequence": name, "reason": str(exc)})
            if progress:
                progress(i + 1, total, name)
            continue
        j = len(kept)
        neutral[j] = ps.neutral
        deform[j] = ps.deformations
        prog[j] = ps.progression
        ps.neutral = ps.deformations = None  # copied into the stacked arrays; free them
        kept.append((seq, ps))
        if on_sequence is not None:
            on_sequence(seq, ps)
        rot_all.append(ps.rotation_deg[1:])
        trans_all.append(ps.translation_m[1:])
        corr_all.append(ps.correction_m[1:])
        if progress:
            progress(i + 1, total, name)
    if not kept:
        raise AnimateMeError(f"dataset: expected at least one usable neutral->apex sequence, found "
                             f"all {total} degenerate (e.g. {skipped[0]['reason']})")
    a = len(kept)
    neutral, deform, prog = neutral[:a], deform[:a], prog[:a]

    classes = _ordered_classes(raw, {str(s.expression) for s, _ in kept})
    label = np.array([classes.index(str(s.expression)) for s, _ in kept], dtype=np.int64)
    subject = np.array([subjects.index(str(s.subject)) for s, _ in kept], dtype=np.int64)
    is_test = np.array([str(s.subject) in test_set for s, _ in kept], dtype=bool)
    apex_mag = np.array([ps.apex_magnitude for _, ps in kept], dtype=np.float64)
    ext_mag = apex_mag
    if config.extremeness == "landmarks":
        lm = np.asarray(config.landmarks, dtype=np.int64)  # range checked before preparing
        ext_mag = np.linalg.norm(deform[:, -1, lm].astype(np.float64), axis=-1).mean(axis=1)
    extremeness = class_extremeness(ext_mag, label, reference=~is_test)
    train_idx = np.flatnonzero(~is_test)
    if train_idx.size == 0:
        raise AnimateMeError("test_subjects: expected at least one training animation, found none")

    from ..mesh.template import Template

    t_tpl = time.perf_counter()
    build = bool(template)
    template = None
    if build:
        template = Template.build(_template_vertices(neutral[train_idx]), faces,
                                  factors=tuple(config.hierarchy_factors),
                                  spiral_length=int(config.spiral_length),
                                  dilation=int(config.spiral_dilation))
    template_s = time.perf_counter() - t_tpl

    def summary(values: list[np.ndarray], scale: float) -> dict:
        v = np.concatenate(values) if values else np.zeros(0)
        if v.size == 0:
            return {"mean": 0.0, "max": 0.0}
        return {"mean": float(v.mean() * scale), "max": float(v.max() * scale)}

    rot, trans, corr = (summary(rot_all, 1.0), summary(trans_all, 1e3), summary(corr_all, 1e3))
    apex_frames = np.array([ps.apex_frame for _, ps in kept], dtype=np.int64)
    src_frames = np.array([ps.source_frames for _, ps in kept], dtype=np.int64)
    stats = {
        "sequences_in": total,
        "animations": a,
        "skipped": skipped,
        "frame_gaps": gaps,
        "frames": k,
        "vertices": n_vertices,
        "classes": classes,
        "subjects": subjects,
        "train_subjects": [s for s in subjects if s not in test_set],
        "test_subjects": test_subjects,
        "train_animations": int((~is_test).sum()),
        "test_animations": int(is_test.sum()),
        "rigid": {
            "aligned": bool(config.align),
            "rotation_deg_mean": rot["mean"], "rotation_deg_max": rot["max"],
            "translation_mm_mean": trans["mean"], "translation_mm_max": trans["max"],
            "vertex_correction_mm_mean": corr["mean"], "vertex_correction_mm_max": corr["max"],
            "iterations_mean": float(np.mean([ps.align_iterations for _, ps in kept])),
            "iterations_max": int(max(ps.align_iterations for _, ps in kept)),
            "note": "over every kept frame 1..apex of every animation; translation = shift of the "
                    "static region's centroid",
        },
        "source_frames": {"min": int(src_frames.min()), "mean": float(src_frames.mean()),
                          "max": int(src_frames.max())},
        "apex_frame": {"min": int(apex_frames.min()), "mean": float(apex_frames.mean()),
                       "max": int(apex_frames.max())},
        "extremeness": ("apex mean landmark displacement" if config.extremeness == "landmarks"
                        else "apex mean-vertex displacement") + " / max over the training animations of the class",
        "class_apex_max_mm": {c: float(apex_mag[label == i].max() * 1e3)
                              for i, c in enumerate(classes)},
        "template": ({"source": f"mean neutral of {train_idx.size} train animations "
                                "(each rigidly aligned to the first)",
                      "levels": [int(np.asarray(v).shape[0]) for v in
                                 getattr(template, "level_vertices", [])],
                      "build_s": round(template_s, 3)} if build else None),
        "per_animation": [
            {"sequence": f"{s.subject}/{s.expression}", "source_frames": ps.source_frames,
             "apex_frame": ps.apex_frame, "apex_mm": round(ps.apex_magnitude * 1e3, 4),
             "extremeness": round(float(extremeness[j]), 5),
             "rotation_deg_max": round(float(ps.rotation_deg.max()), 4),
             "translation_mm_max": round(float(ps.translation_m.max() * 1e3), 4)}
            for j, (s, ps) in enumerate(kept)],
        "time_s": round(time.perf_counter() - t_start, 3),
    }
    return PreparedDataset(
        template=template, classes=classes, subjects=subjects, neutral=neutral,
        deformations=deform, progression=prog, extremeness=extremeness, label=label,
        subject=subject, is_test=is_test, config=config, stats=stats, apex_frame=apex_frames,
        source_frames=src_frames, apex_magnitude=apex_mag.astype(np.float32), faces=None if build else faces,
    )


@dataclass
class PrepareResult:
    """What :func:`prepare_folder` made: the dataset, the file it was saved to and the seconds
    spent reading, preparing, saving and in all."""

    dataset: PreparedDataset
    path: Path
    read_s: float
    prepare_s: float
    save_s: float
    total_s: float


def prepare_folder(data_root: str | os.PathLike, out: str | os.PathLike, config: PrepareConfig | None = None, *,
                   progress: Callable[[str, int, int], None] | None = None, cache: bool = True,
                   warn: bool = True) -> PrepareResult:
    """Read a CoMA-layout directory (``animateme.data.coma.read_dataset``, in ``config.units``),
    prepare it (:func:`prepare_dataset`) and save it to ``out`` (``.npz`` + ``.json``): what
    ``animateme data prepare`` runs. ``progress(stage, done, total)`` with stage "reading
    sequences" / "preparing sequences"; ``warn=False`` silences the warnings of skipped
    sequences (they are in ``dataset.stats["skipped"]``)."""
    from ..utils import check_output_location
    from .coma import read_dataset

    config = config or PrepareConfig()
    check_output_location(out, "out", folder=False)
    t0 = time.perf_counter()
    raw = read_dataset(data_root, units=config.units, cache=cache,
                       progress=None if progress is None else lambda i, n, name: progress("reading sequences", i, n))
    t_read = time.perf_counter() - t0
    with warnings.catch_warnings():
        if not warn:
            warnings.simplefilter("ignore", UserWarning)
        ds = prepare_dataset(raw, config,
                             progress=None if progress is None else lambda i, n, name: progress("preparing sequences",
                                                                                               i, n))
    t_prep = time.perf_counter() - t0 - t_read
    path = ds.save(out)
    total = time.perf_counter() - t0
    return PrepareResult(ds, path, t_read, t_prep, total - t_read - t_prep, total)


def prepare_path(data_root: str | os.PathLike, out: str | os.PathLike,
                 config: PrepareConfig | None = None, cache: bool = True) -> PreparedDataset:
    """Read a CoMA-layout directory, prepare and save it (:func:`prepare_folder`); the dataset."""
    return prepare_folder(data_root, out, config, cache=cache).dataset
