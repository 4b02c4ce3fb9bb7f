"""Landmark vertex indices (the paper's landmark extremeness, MO3DGAN's landmarks): read from a
file or a comma list."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import AnimateMeError

__all__ = ["read_landmarks", "dataset_landmarks"]


def read_landmarks(text: str, flag: str = "--landmarks") -> np.ndarray:
    """A .npy / .txt / .json file (a JSON object with a 'landmarks' list, e.g. the synthetic
    dataset's meta.json) or a comma list of vertex indices -> int64 [L] (each >= 0). Bad input is
    one AnimateMeError naming the file or ``flag``."""
    expected = "a file (.npy, .txt, a JSON object with a 'landmarks' list) or a comma list of vertex indices"
    p = Path(text)
    if p.exists():
        if not p.is_file():
            raise AnimateMeError(f"{flag} {p}: expected {expected}, found a folder")
        try:
            if p.suffix == ".json":  # e.g. the synthetic dataset's meta.json
                import json

                obj = json.loads(p.read_text("utf-8"))
                if not isinstance(obj, dict) or "landmarks" not in obj:
                    raise AnimateMeError(f"{p}: expected a JSON object with a 'landmarks' list, found none")
                values = np.asarray(obj["landmarks"])
            elif p.suffix == ".npy":
                values = np.load(p, allow_pickle=False)
            else:
                tokens = p.read_text("utf-8").replace(",", " ").split()
                values = np.array([int(t) for t in tokens], dtype=np.int64)
        except AnimateMeError:
            raise
        except (ValueError, TypeError, OSError, UnicodeDecodeError, EOFError) as exc:
            raise AnimateMeError(f"{p}: expected landmark vertex indices ({expected}), found unreadable data "
                                 f"({type(exc).__name__}: {str(exc).splitlines()[0][:80] if str(exc) else ''})") from None
        source = str(p)
    else:
        try:
            values = np.array([int(t) for t in text.split(",") if t.strip()], dtype=np.int64)
        except ValueError:
            raise AnimateMeError(f"{flag}: expected {expected}, found {text!r}") from None
        source = flag
    values = np.asarray(values)
    if values.dtype.kind not in "iu" and not (values.dtype.kind == "f" and np.all(np.isfinite(values))
                                             and np.all(values == np.round(values))):
        raise AnimateMeError(f"{source}: expected integer vertex indices, found values of type {values.dtype}")
    values = values.astype(np.int64).reshape(-1)
    if values.size == 0 or values.min() < 0:
        raise AnimateMeError(f"{source}: expected at least one vertex index >= 0, found "
                             f"{'none' if values.size == 0 else values.min()}")
    return values


def dataset_landmarks(data_root, text: str | None = None) -> list[int]:
    """The landmarks for ``data prepare --extremeness landmarks``: ``text`` (:func:`read_landmarks`)
    or else the dataset's ``meta.json`` (which ``data synth`` writes with its 68 landmarks)."""
    meta = Path(data_root) / "meta.json"
    if text is None and not meta.is_file():
        raise AnimateMeError(f"--extremeness landmarks: expected --landmarks or {meta} with a 'landmarks' "
                             "list, found neither")
    return [int(v) for v in read_landmarks(text if text is not None else str(meta)).reshape(-1)]
