"""The expression signal e_i, in one place (issue #14).

Everything that conditions a model on an expression builds the signal here: parsing a user's
expression (a class or a weighted mix) and progression (presets or values), timelines of key
frames, the per-animation signal of ``generate`` and the texture sampling, the one-class signal of
the evaluation protocol and the baselines, the dataset signal with the paper's global / local
scaling used in training, and mapping a signal between two models' class orders.

Shapes: class weights [M]; progression [K] in [0, 1]; signals [K, M] or [A, K, M], float32.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .errors import AnimateMeError

__all__ = ["PROGRESSIONS", "SCALINGS", "NEUTRAL", "parse_expression", "progression_curve", "parse_timeline",
           "timeline_signal", "animation_signal", "class_signal", "dataset_signal", "reorder_classes",
           "ordered_classes", "resample_curves", "TrainingSignals", "SIGNALS_PREFIX", "intensity_text"]

PROGRESSIONS = ("linear", "ease-in-out")
SCALINGS = ("global", "local")


NEUTRAL = "neutral"


def parse_expression(spec: str | Mapping[str, float], classes: Sequence[str]) -> np.ndarray:
    """'high_smile' or 'high_smile=0.8,eyebrow=0.4' (or a dict) -> class weights float32 [M]."""
    classes = list(classes)
    if isinstance(spec, str):
        items: dict[str, float] = {}
        for part in [p.strip() for p in spec.split(",") if p.strip()]:
            name, eq, w = part.partition("=")
            name = name.strip()
            if eq and not w.strip():
                raise AnimateMeError(f"expression: expected a weight after '{name}=' (e.g. {name}=0.5), found nothing")
            try:
                val = float(w) if eq else 1.0
            except ValueError:
                raise AnimateMeError(f"expression: weight of {name!r} must be a number, found {w!r}") from None
            if name in items:
                raise AnimateMeError(f"expression: expected each class once, found {name!r} twice")
            items[name] = val
    else:
        items = {}
        for k, v in dict(spec).items():
            try:
                items[str(k)] = float(v)
            except (TypeError, ValueError):
                raise AnimateMeError(f"expression: weight of {str(k)!r} must be a number, found {v!r}") from None
    if not items:
        raise AnimateMeError(f"expression: expected one of {', '.join(classes)}, found nothing")
    weights = np.zeros(len(classes), np.float32)
    for name, w in items.items():
        if name not in classes:
            raise AnimateMeError(f"expression: unknown {name!r}; valid: {', '.join(classes)}")
        if not (0.0 <= w <= 1.0) or not np.isfinite(w):
            raise AnimateMeError(f"expression: weight of {name!r} must be in [0, 1], found {w}")
        weights[classes.index(name)] = w
    if not weights.any():
        raise AnimateMeError(f"expression: expected at least one weight above 0, found all zero ({spec}); "
                             "for no expression use --intensity 0")
    return weights


def progression_curve(spec: str | os.PathLike | Sequence[float] | np.ndarray, frames: int) -> np.ndarray:
    """The progression p_i in [0, 1] of K frames, float32 [K].

    'linear' (p = i / (K-1)), 'ease-in-out' (smoothstep), a text/CSV/.npy file of values, or an
    array. Values of another length are resampled linearly to K frames.
    """
    if isinstance(spec, str) and spec in PROGRESSIONS:
        u = np.linspace(0.0, 1.0, frames)
        p = u if spec == "linear" else u * u * (3.0 - 2.0 * u)
        return p.astype(np.float32)
    if isinstance(spec, (str, os.PathLike)):
        path = Path(spec)
        if not path.exists():
            raise AnimateMeError(f"progression: expected {', '.join(PROGRESSIONS)} or a file, found {str(spec)!r}")
        try:
            values = np.load(path, allow_pickle=False) if path.suffix == ".npy" else \
                np.loadtxt(path, delimiter="," if path.suffix == ".csv" else None, dtype=np.float64)
        except Exception as exc:  # noqa: BLE001
            raise AnimateMeError(f"{path}: cannot read progression values ({exc})") from None
        source = str(path)
    else:
        values, source = spec, "progression"
    values = np.asarray(values, np.float64).reshape(-1)
    if values.size < 2 or not np.all(np.isfinite(values)):
        raise AnimateMeError(f"{source}: expected at least 2 finite progression values, found {values.size}")
    if values.min() < 0 or values.max() > 1:
        raise AnimateMeError(f"{source}: progression values must be in [0, 1], found [{values.min():.3g}, {values.max():.3g}]")
    return resample_curves(values, frames)


def resample_curves(curves: np.ndarray, frames: int) -> np.ndarray:
    """Curves [..., K] resampled linearly to [..., frames] over the same time span, float32."""
    c = np.asarray(curves)
    k = c.shape[-1]
    if k == frames:
        return c.astype(np.float32)
    u, v = np.linspace(0.0, 1.0, frames), np.linspace(0.0, 1.0, k)
    flat = c.reshape(-1, k)
    return np.stack([np.interp(u, v, row) for row in flat]).reshape(c.shape[:-1] + (frames,)).astype(np.float32)


def _timeline_items(spec) -> tuple[list, str]:
    """The raw (frame, expression) pairs of a timeline spec and its source name."""
    def _is_file(x: str) -> bool:
        try:
            return Path(x).is_file()
        except (OSError, ValueError):
            return False

    if isinstance(spec, os.PathLike) or (isinstance(spec, str) and (":" not in spec or _is_file(spec))):
        path = Path(spec)
        if not path.is_file():
            raise AnimateMeError(f"timeline: expected 'FRAME:EXPRESSION, ...' or a file, found {str(spec)!r}")
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise AnimateMeError(f"{path}: cannot read the timeline ({exc})") from None
        if text.lstrip().startswith("["):
            try:
                items = json.loads(text)
            except json.JSONDecodeError as exc:
                raise AnimateMeError(f"{path}: expected a JSON list of [frame, expression], found invalid JSON "
                                     f"({exc.msg} at line {exc.lineno})") from None
            return list(items) if isinstance(items, list) else [items], str(path)
        lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
        spec, source = ",".join(ln for ln in lines if ln), str(path)
    else:
        source = "timeline"
    if isinstance(spec, str):
        items: list = []
        for part in (p.strip() for p in spec.replace(";", ",").split(",")):
            if not part:
                continue
            if ":" in part:
                frame, _, expr = part.partition(":")
                items.append([frame.strip(), expr.strip()])
            elif items:            # 'high_smile=0.8,eyebrow=0.4': a mix continues the key
                items[-1][1] += "," + part
            else:
                raise AnimateMeError(f"{source}: expected FRAME:EXPRESSION, found {part!r}")
        return items, source
    try:
        return list(spec), source
    except TypeError:
        raise AnimateMeError(f"timeline: expected a string, a file or a list of (frame, expression), "
                             f"found {type(spec).__name__}") from None


def parse_timeline(spec, classes: Sequence[str]) -> list[tuple[int, np.ndarray]]:
    """Key frames of an expression timeline: [(frame, class weights float32 [M]), ...].

    ``spec``: ``"0:neutral, 15:high_smile=1, 35:high_smile=1, 50:mouth_open=0.8, 70:neutral"``
    (a key's expression is ``neutral``, a class, or a weighted mix ``high_smile=0.8+eyebrow=0.4`` /
    ``high_smile=0.8,eyebrow=0.4``, as ``--expression``); a file of that text (one key per line
    allowed, ``#`` comments) or of a JSON list ``[[0, "neutral"], [15, {"high_smile": 1}], ...]``;
    or a Python list of ``(frame, expression)`` with expression a string or a dict. Frames are
    integers, the first 0, strictly increasing; the animation has last frame + 1 frames.
    """
    items, source = _timeline_items(spec)
    keys: list[tuple[int, np.ndarray]] = []
    for i, item in enumerate(items):
        try:
            frame, expr = item
        except (TypeError, ValueError):
            raise AnimateMeError(f"{source}: key {i}: expected (frame, expression), found {item!r}") from None
        try:
            f = float(frame)
        except (TypeError, ValueError):
            raise AnimateMeError(f"{source}: key {i}: frame must be an integer, found {frame!r}") from None
        if not f.is_integer() or f < 0:
            raise AnimateMeError(f"{source}: key {i}: frame must be an integer >= 0, found {frame!r}")
        if isinstance(expr, str) and expr.strip().lower() in (NEUTRAL, ""):
            w = np.zeros(len(classes), np.float32)
        else:
            if isinstance(expr, str):
                expr = expr.replace("+", ",")
            try:
                w = parse_expression(expr, classes)
            except AnimateMeError as exc:
                raise AnimateMeError(f"{source}: key {i} (frame {int(f)}): {exc}") from None
        keys.append((int(f), w))
    if len(keys) < 2:
        raise AnimateMeError(f"{source}: expected at least 2 keys (FRAME:EXPRESSION), found {len(keys)}")
    frames = [k for k, _ in keys]
    if frames[0] != 0:
        raise AnimateMeError(f"{source}: expected the first key at frame 0, found {frames[0]}")
    bad = [b for a, b in zip(frames, frames[1:]) if b <= a]
    if bad:
        raise AnimateMeError(f"{source}: expected strictly increasing frames, found {frames}")
    if frames[-1] + 1 > 1000:
        raise AnimateMeError(f"{source}: expected at most 1000 frames, found {frames[-1] + 1}")
    return keys


def timeline_signal(keys: Sequence[tuple[int, np.ndarray]], intensity: float = 1.0) -> np.ndarray:
    """The expression signal float32 [K, M] of timeline keys (:func:`parse_timeline`): at a key,
    the key's class weights x intensity (a mix is a weighted sum of one-hot classes); between two
    keys, a smoothstep blend of the two (zero speed at every key, so rises, holds and changes join
    without a kink). K = last key frame + 1."""
    frames = np.array([k for k, _ in keys], np.float64)
    w = np.stack([np.asarray(v, np.float64) for _, v in keys])
    K = int(frames[-1]) + 1
    t = np.arange(K, dtype=np.float64)
    j = np.clip(np.searchsorted(frames, t, side="right") - 1, 0, len(frames) - 2)
    u = (t - frames[j]) / (frames[j + 1] - frames[j])
    s = u * u * (3.0 - 2.0 * u)
    sig = w[j] * (1.0 - s)[:, None] + w[j + 1] * s[:, None]
    return (sig * float(intensity)).astype(np.float32)


def animation_signal(weights: np.ndarray, progression: np.ndarray, intensity: float) -> np.ndarray:
    """e_i of one requested animation: class ``weights`` [M] (one-hot, or a mix) * p_i [K] * intensity,
    float32 [K, M] (the user-facing path: ``generate``, the texture sampling)."""
    return (progression[:, None] * weights[None, :] * float(intensity)).astype(np.float32)


def class_signal(label: int, progression, intensity: float, num_classes: int) -> np.ndarray:
    """e_i = onehot(label) * p_i * intensity, float32 [K, M]: one class, as the evaluation protocol
    and the baselines request it."""
    p = np.asarray(progression, dtype=np.float32).reshape(-1)
    s = np.zeros((p.shape[0], int(num_classes)), dtype=np.float32)
    s[:, int(label)] = p * float(intensity)
    return s


def dataset_signal(label, progression, extremeness, num_classes: int, scaling: str = "global") -> np.ndarray:
    """The paper's e_i for every frame of a dataset, float32 [A,K,M]: onehot(label [A]) *
    progression [A,K], times the per-animation extremeness [A] for ``scaling="global"`` and without
    it for ``"local"`` (every animation reaches 1 at its apex)."""
    if scaling not in SCALINGS:
        raise AnimateMeError(f"scaling: expected 'global' or 'local', found {scaling!r}")
    label = np.asarray(label, dtype=np.int64).reshape(-1)
    onehot = np.zeros((label.shape[0], int(num_classes)), dtype=np.float32)
    onehot[np.arange(label.shape[0]), label] = 1.0
    amp = np.asarray(progression, dtype=np.float32)
    if scaling == "global":
        amp = amp * np.asarray(extremeness, dtype=np.float32).reshape(-1)[:, None]
    return (onehot[:, None, :] * amp[:, :, None]).astype(np.float32)


def reorder_classes(signal: np.ndarray, src_classes: Sequence[str], dst_classes: Sequence[str],
                    what: str = "expression classes", target: str = "the texture model") -> np.ndarray:
    """A signal (or class weights) [..., M_src] over ``src_classes`` as [..., M_dst] over
    ``dst_classes`` (zeros for classes ``src`` lacks); every source class must be in ``dst``."""
    src, dst = list(src_classes), list(dst_classes)
    if src == dst:
        return signal
    missing = [c for c in src if c not in dst]
    if missing:
        raise AnimateMeError(f"{what}: {target} lacks {', '.join(missing)} (it knows {', '.join(dst)})")
    out = np.zeros(np.shape(signal)[:-1] + (len(dst),), np.float32)
    for i, c in enumerate(src):
        out[..., dst.index(c)] = np.asarray(signal)[..., i]
    return out


def ordered_classes(present, order: Sequence[str] = ()) -> list[str]:
    """The class list of a dataset: the names of ``present`` in ``order`` (e.g. the dataset's own,
    then CoMA's), then the others sorted."""
    present = set(present)
    out = [e for e in dict.fromkeys(order) if e in present]
    return out + sorted(present - set(out))


def intensity_text(meta: Mapping) -> str:
    """'intensity 0.8' / 'training intensity (high_smile 0.71)', plus ', takes varied 0.5' when
    they were: how a generation's metadata names its intensity (strip titles, the viewer)."""
    v = meta.get("intensity", 1.0)
    if isinstance(v, str):
        per = meta.get("training_intensity") or {}
        txt = "training intensity" + (" (" + ", ".join(f"{c} {x:.2f}" for c, x in per.items()) + ")" if per else "")
    else:
        txt = f"intensity {float(v):g}"
    if float(meta.get("vary", 0.0) or 0.0) > 0:
        txt += f", takes varied {float(meta['vary']):g}"
    return txt


SIGNALS_PREFIX = "signals/"


class TrainingSignals:
    """The expression signals of a model's training animations (carried by its checkpoint):
    per animation its class ``label`` int64 [A], ``progression`` float32 [A, K] and
    ``extremeness`` float32 [A] (1 = the most extreme training animation of its class), and the
    training run's ``scaling`` (``"global"``: the signal carries the extremeness; ``"local"``: every
    animation reaches 1 at its apex).

    What a user has of the data: a class's **mean training performance** (:meth:`mean_progression`,
    :meth:`mean_intensity`), and **takes that vary as training performances do**
    (:meth:`take_signals`: each take the timing and relative amplitude of a random training
    performance of the class)."""

    def __init__(self, label, progression, extremeness, scaling: str = "global"):
        self.label = np.asarray(label, np.int64).reshape(-1)
        self.progression = np.asarray(progression, np.float32)
        self.extremeness = np.asarray(extremeness, np.float32).reshape(-1)
        if scaling not in SCALINGS:
            raise AnimateMeError(f"scaling: expected 'global' or 'local', found {scaling!r}")
        self.scaling = scaling
        a = self.label.shape[0]
        if self.progression.ndim != 2 or self.progression.shape[0] != a or self.extremeness.shape[0] != a:
            raise AnimateMeError(f"training signals: expected label [A], progression [A, K] and extremeness [A], "
                                 f"found {self.label.shape}, {self.progression.shape}, {self.extremeness.shape}")

    @classmethod
    def from_dataset(cls, data, indices=None, scaling: str = "global") -> "TrainingSignals":
        """From a PreparedDataset's animations ``indices`` (default: its training animations)."""
        idx = np.asarray(data.train_indices if indices is None else indices, np.int64)
        return cls(np.asarray(data.label)[idx], np.asarray(data.progression)[idx],
                   np.asarray(data.extremeness)[idx], scaling)

    def to_tensors(self) -> dict:
        import torch

        return {f"{SIGNALS_PREFIX}label": torch.from_numpy(self.label.copy()),
                f"{SIGNALS_PREFIX}progression": torch.from_numpy(self.progression.copy()),
                f"{SIGNALS_PREFIX}extremeness": torch.from_numpy(self.extremeness.copy()),
                f"{SIGNALS_PREFIX}scaling": self.scaling}

    @classmethod
    def from_tensors(cls, d: Mapping) -> "TrainingSignals | None":
        """From a checkpoint dict; None when it has none (checkpoints written before session 13)."""
        keys = [f"{SIGNALS_PREFIX}{k}" for k in ("label", "progression", "extremeness")]
        if not all(k in d for k in keys):
            return None
        lab, prog, ext = (np.asarray(d[k].cpu().numpy() if hasattr(d[k], "cpu") else d[k]) for k in keys)
        return cls(lab, prog, ext, str(d.get(f"{SIGNALS_PREFIX}scaling", "global")))

    @property
    def num_frames(self) -> int:
        return int(self.progression.shape[1])

    def _of(self, label: int, what: str) -> np.ndarray:
        idx = np.flatnonzero(self.label == int(label))
        if idx.size == 0:
            raise AnimateMeError(f"{what}: the model has no training animation of class {int(label)}")
        return idx

    def mean_progression(self, label: int, frames: int | None = None) -> np.ndarray:
        """The class's mean training progression curve, float32 [frames] (resampled to ``frames``)."""
        p = self.progression[self._of(label, "progression")].mean(0)
        return resample_curves(p, frames or self.num_frames)

    def amplitudes(self, label: int) -> np.ndarray:
        """The signal amplitude of each training animation of the class: its extremeness
        (global scaling) or 1 (local)."""
        idx = self._of(label, "intensity")
        return self.extremeness[idx] if self.scaling == "global" else np.ones(idx.size, np.float32)

    def mean_intensity(self, label: int) -> float:
        """The class's mean training amplitude (the signal's intensity of a typical performance)."""
        return float(self.amplitudes(label).mean())

    def mean_signal(self, weights: np.ndarray, frames: int, progression: np.ndarray | None = None,
                    intensity: float | None = None) -> np.ndarray:
        """The mean training performance of an expression (class ``weights`` [M], a mix allowed),
        float32 [frames, M]: per class ``progression`` [frames] (None: the class's mean training
        curve) times ``intensity`` (None: the class's mean training intensity)."""
        w = np.asarray(weights, np.float32)
        sig = np.zeros((int(frames), w.shape[0]), np.float32)
        for c in np.flatnonzero(w > 0):
            amp = self.mean_intensity(c) if intensity is None else float(intensity)
            p = self.mean_progression(c, frames) if progression is None else np.asarray(progression, np.float32)
            sig[:, c] = w[c] * p * amp
        return sig

    def take_signals(self, weights: np.ndarray, samples: int, seed: int, spread: float = 1.0,
                     progression: np.ndarray | None = None, intensity: float | None = None,
                     frames: int | None = None) -> np.ndarray:
        """One signal per take, float32 [samples, K, M], that vary as the training performances of
        the class do. Per take and per class of ``weights`` a random training performance j of the
        class adds its deviation from the class's mean performance, scaled by ``spread`` in [0, 1],
        to the requested one:

            p_take = clip(p + spread * (p_j - mean p), 0, 1)
            a_take = clip(a * (1 + spread * (a_j / mean a - 1)), 0, max training amplitude)

        where p is ``progression`` [K] (None: the class's mean training curve over ``frames``,
        default the training K) and a is ``intensity`` (None: the class's mean training
        intensity). With both None and spread 1 each take performs exactly training performance
        j's timing and amplitude; spread 0 gives every take the requested signal.

        The performances are drawn from ``seed`` and the class, as successive random permutations
        of the class's performances (no repeats while there are enough): take s gets the same draw
        whatever the number of takes, as its noise does."""
        w = np.asarray(weights, np.float32)
        spread = float(spread)
        samples = int(samples)
        if progression is not None:
            K = int(np.asarray(progression).shape[0])
        else:
            K = self.num_frames if frames is None else int(frames)
        out = np.zeros((samples, K, w.shape[0]), np.float32)
        for c in np.flatnonzero(w > 0):
            idx = self._of(c, "vary")
            rng = np.random.default_rng([int(seed), 0x5EED, int(c)])
            picks = np.concatenate([rng.permutation(idx.size) for _ in range(-(-samples // idx.size))])[:samples]
            curves = resample_curves(self.progression[idx], K)
            mean_p = curves.mean(0)
            amps = self.amplitudes(c)
            mean_a = float(amps.mean())
            base_p = mean_p if progression is None else np.asarray(progression, np.float32)
            base_a = mean_a if intensity is None else float(intensity)
            p = np.clip(base_p[None] + spread * (curves[picks] - mean_p[None]), 0.0, 1.0)
            rel = amps[picks] / max(mean_a, 1e-12)
            a = np.clip(base_a * (1.0 + spread * (rel - 1.0)), 0.0, max(float(amps.max()), 1.0))
            out[:, :, c] = w[c] * p * a[:, None]
        return out
