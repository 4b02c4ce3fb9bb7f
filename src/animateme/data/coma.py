"""Reading and writing CoMA-layout 4D expression datasets.

Layout: ``<root>/<subject>/<expression>/<anything>.<frame>.ply`` — one directory per subject,
one per expression (the class name), one mesh per frame. Frames are sorted by their number
*numerically* (``x.2.ply`` before ``x.10.ply``). Any fixed topology: every frame of every
sequence must have the first file's vertex count and faces. Hidden directories (``.name``)
are skipped.

:func:`read_dataset` caches the parsed dataset in one ``.npz`` (no pickles) keyed by the list of
files, their sizes and modification times: in the root when it is writable, else in
``$ANIMATEME_CACHE_DIR``, ``~/.cache/animateme`` or the system temp directory.
"""
from __future__ import annotations

import hashlib
import os
import re
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import AnimateMeError
from ..utils import save_npz_atomic

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
# Plausible size of a face / head scan in metres (bounding-box diagonal of a frame); outside it the
# files are almost surely in other units than --units says.
FACE_DIAGONAL_RANGE_M = (0.05, 1.5)
CACHE_NAME = ".animateme_coma_cache.npz"
CACHE_VERSION = 1
_NUM = re.compile(r"(\d+)")


@dataclass
class RawSequence:
    """One captured sequence: ``frames`` float32 [T,N,3] in metres; ``frame_paths`` the source
    files (relative to the dataset root) in frame order, when read from disk."""

    subject: str
    expression: str
    frames: np.ndarray
    frame_paths: list[str] | None = None

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def frame_numbers(self) -> np.ndarray | None:
        """The frame numbers of the source files (int64 [T]), when read from disk."""
        if not self.frame_paths:
            return None
        nums = [_frame_number(Path(p).name) for p in self.frame_paths]
        return None if any(n is None for n in nums) else np.asarray(nums, np.int64)


@dataclass
class RawDataset:
    """A whole dataset: ``faces`` int64 [F,3] shared by every frame, ``sequences``, and the
    sorted ``subjects`` and ``expressions`` (class names from the folder names).

    ``root``: where it was read from; ``from_cache`` / ``cache_path``: whether the cache
    answered and where it lives; ``read_time_s``.
    """

    faces: np.ndarray
    sequences: list[RawSequence]
    subjects: list[str]
    expressions: list[str]
    root: str = ""
    units: str = "m"
    from_cache: bool = False
    cache_path: str | None = None
    read_time_s: float = 0.0

    @property
    def n_vertices(self) -> int:
        return int(self.sequences[0].frames.shape[1]) if self.sequences else 0

    @property
    def n_frames(self) -> int:
        return int(sum(s.frames.shape[0] for s in self.sequences))

    def get(self, subject: str, expression: str) -> RawSequence:
        for s in self.sequences:
            if s.subject == subject and s.expression == expression:
                return s
        raise AnimateMeError(f"dataset: expected a sequence {subject}/{expression}, found none")


# ----------------------------------------------------------------------------- scanning
def _frame_number(name: str) -> int | None:
    """The frame number of ``<anything>.<frame>.ply`` (else the last digit run in the stem)."""
    stem = name[: -len(".ply")] if name.lower().endswith(".ply") else name
    last = stem.rsplit(".", 1)[-1]
    if last.isdigit():
        return int(last)
    runs = _NUM.findall(stem)
    return int(runs[-1]) if runs else None


def _scan(root: Path) -> list[tuple[str, str, list[tuple[str, int, int, int]]]]:
    """[(subject, expression, [(relpath, frame, size, mtime_ns), ...sorted]), ...] sorted."""
    out = []
    try:
        subjects = sorted((e for e in os.scandir(root) if e.is_dir() and not e.name.startswith(".")),
                          key=lambda e: e.name)
    except PermissionError:
        raise AnimateMeError(f"{root}: expected a readable dataset directory, found permission denied") from None
    for sd in subjects:
        try:
            exprs = sorted((e for e in os.scandir(sd.path) if e.is_dir() and not e.name.startswith(".")),
                           key=lambda e: e.name)
        except OSError as exc:
            raise AnimateMeError(f"{sd.path}: expected a readable directory, found {exc.strerror or exc}") from None
        for ed in exprs:
            files = []
            try:
                entries = list(os.scandir(ed.path))
            except OSError as exc:
                raise AnimateMeError(f"{ed.path}: expected a readable directory, found {exc.strerror or exc}") from None
            for fe in entries:
                if not fe.name.lower().endswith(".ply") or fe.name.startswith("."):
                    continue
                if not fe.is_file():
                    continue
                num = _frame_number(fe.name)
                rel = f"{sd.name}/{ed.name}/{fe.name}"
                if num is None:
                    raise AnimateMeError(f"{root / rel}: expected a frame file named "
                                         f"<name>.<frame>.ply, found no frame number")
                st = fe.stat()
                files.append((rel, num, int(st.st_size), int(st.st_mtime_ns)))
            if not files:
                continue
            files.sort(key=lambda r: (r[1], r[0]))
            nums = [r[1] for r in files]
            dup = [n for i, n in enumerate(nums[1:]) if n == nums[i]]
            if dup:
                first = next(r[0] for r in files if r[1] == dup[0])
                raise AnimateMeError(f"{root / first}: expected one file per frame number, found frame "
                                     f"{dup[0]} twice in {sd.name}/{ed.name}")
            out.append((sd.name, ed.name, files))
    return out


def _cache_key(scan) -> str:
    h = hashlib.sha256(f"animateme-coma-cache-v{CACHE_VERSION}\n".encode())
    for subj, expr, files in scan:
        for rel, num, size, mtime in files:
            h.update(f"{rel}\0{size}\0{mtime}\n".encode("utf-8", "surrogateescape"))
    return h.hexdigest()


def _writable_dir(d: Path) -> bool:
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".animateme-probe.", dir=d)
        os.close(fd)
        os.unlink(tmp)
        return True
    except OSError:
        return False


def cache_location(root: str | os.PathLike) -> Path:
    """Where the cache of ``root`` lives: in the root if writable, else a user/tmp cache dir."""
    root = Path(root).resolve()
    if _writable_dir(root):
        return root / CACHE_NAME
    tag = hashlib.sha256(str(root).encode("utf-8", "surrogateescape")).hexdigest()[:16]
    candidates = []
    env = os.environ.get("ANIMATEME_CACHE_DIR")
    if env:
        candidates.append(Path(env))
    candidates.append(Path.home() / ".cache" / "animateme")
    candidates.append(Path(tempfile.gettempdir()) / "animateme-cache")
    for c in candidates:
        if _writable_dir(c):
            return c / f"coma-{root.name}-{tag}.npz"
    return candidates[-1] / f"coma-{root.name}-{tag}.npz"


def _load_cache(path: Path, key: str):
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key or int(z["version"]) != CACHE_VERSION:
                return None
            return {k: z[k] for k in z.files}
    except Exception:  # missing, stale, truncated or foreign: just re-read the meshes
        return None


# ----------------------------------------------------------------------------- reading
def check_face_size(first_frames: np.ndarray, first_path: str, units: str, root) -> None:
    """Refuse a dataset whose meshes (in metres, after ``units``) are far from a face's size,
    naming the likely unit and the flag ``--units``. ``first_frames`` [S,N,3]: each sequence's first."""
    ff = np.asarray(first_frames, np.float64)
    if ff.size == 0:
        return
    diag = np.linalg.norm(ff.max(axis=1) - ff.min(axis=1), axis=-1)
    lo, hi = FACE_DIAGONAL_RANGE_M
    d = float(np.median(diag))
    if lo <= d <= hi:
        return
    raw = d / UNITS[units]  # the files' own numbers
    fits = [u for u in UNITS if lo <= raw * UNITS[u] <= hi]
    names = {"m": "metres", "cm": "centimetres", "mm": "millimetres"}
    hint = f"; it looks like {names[fits[0]]}: pass --units {fits[0]}" if fits and fits[0] != units else ""
    raise AnimateMeError(f"{Path(root) / first_path}: expected face meshes about {lo:g}-{hi:g} m across, found "
                         f"{d:.3g} m with --units {units}{hint}")



def read_dataset(root: str | os.PathLike, units: str = "m", cache: bool = True,
                 progress=None) -> RawDataset:
    """Read a CoMA-layout dataset (see the module doc) into metres.

    Args:
        root: dataset directory; units: units of the files ("m", "cm" or "mm");
        cache: use / write the npz cache; progress: optional ``progress(i, n, name)`` per sequence.
    Returns:
        :class:`RawDataset` with faces int64 [F,3] and sequences of frames float32 [T,N,3] (m),
        subjects and expressions sorted.
    Raises:
        AnimateMeError naming the file: missing root, no PLY found, a frame whose vertex count or
        faces differ from the first file's, an unreadable or corrupt file.
    """
    from ..mesh.io import read_mesh

    t0 = time.perf_counter()
    if units not in UNITS:
        raise AnimateMeError(f"units: expected one of m, cm, mm, found {units!r}")
    root = Path(root)
    if not root.exists():
        raise AnimateMeError(f"{root}: expected a dataset directory, found no such directory")
    if not root.is_dir():
        raise AnimateMeError(f"{root}: expected a dataset directory, found a file")
    scan = _scan(root)
    if not scan:
        raise AnimateMeError(f"{root}: expected PLY frames under <root>/<subject>/<expression>/, found none")
    key = _cache_key(scan)
    factor = UNITS[units]
    cpath = cache_location(root) if cache else None

    data = _load_cache(cpath, key) if cpath is not None else None
    from_cache = data is not None
    if data is None:
        total = sum(len(f) for _, _, f in scan)
        first_rel = scan[0][2][0][0]
        v0, faces = read_mesh(root / first_rel)
        n = v0.shape[0]
        allf = np.empty((total, n, 3), dtype=np.float32)
        offsets = np.zeros(len(scan) + 1, dtype=np.int64)
        k = 0
        for si, (subj, expr, files) in enumerate(scan):
            for rel, _num, _size, _mt in files:
                path = root / rel
                try:
                    v, f = read_mesh(path)
                except AnimateMeError:
                    raise
                except Exception as exc:  # anything unexpected from a corrupt file
                    raise AnimateMeError(f"{path}: expected a readable PLY mesh, found "
                                         f"{type(exc).__name__}: {exc}") from None
                if v.shape[0] != n:
                    raise AnimateMeError(f"{path}: expected {n} vertices (like {first_rel}), found {v.shape[0]}")
                if f.shape != faces.shape or not np.array_equal(f, faces):
                    if f.shape != faces.shape:
                        what = f"{f.shape[0]} faces instead of {faces.shape[0]}"
                    else:
                        j = int(np.flatnonzero((f != faces).any(axis=1))[0])
                        what = f"different faces (first: face {j})"
                    raise AnimateMeError(f"{path}: expected the same faces as {first_rel}, found {what}")
                allf[k] = v
                k += 1
            offsets[si + 1] = k
            if progress:
                progress(si + 1, len(scan), f"{subj}/{expr}")
        paths = np.array([rel for _, _, files in scan for rel, *_ in files])
        data = {
            "key": np.array(key), "version": np.array(CACHE_VERSION), "faces": faces,
            "frames": allf, "offsets": offsets,
            "seq_subject": np.array([s for s, _, _ in scan]),
            "seq_expression": np.array([e for _, e, _ in scan]),
            "paths": paths,
        }
        if cpath is not None:
            try:
                save_npz_atomic(cpath, **data)
            except OSError:
                cpath = None  # a cache that cannot be written is not an error
    frames = data["frames"]
    if factor != 1.0:
        frames = (frames * np.float32(factor)).astype(np.float32)
    offsets = data["offsets"]
    paths = [str(p) for p in data["paths"]]
    check_face_size(frames[offsets[:-1]], paths[0] if paths else str(root), units, root)
    seqs = []
    for i, (subj, expr) in enumerate(zip(data["seq_subject"].tolist(), data["seq_expression"].tolist())):
        a, b = int(offsets[i]), int(offsets[i + 1])
        seqs.append(RawSequence(subject=str(subj), expression=str(expr), frames=frames[a:b],
                                frame_paths=paths[a:b]))
    return RawDataset(
        faces=np.asarray(data["faces"], dtype=np.int64), sequences=seqs,
        subjects=sorted({s.subject for s in seqs}), expressions=sorted({s.expression for s in seqs}),
        root=str(root), units=units, from_cache=from_cache,
        cache_path=str(cpath) if cpath is not None else None,
        read_time_s=time.perf_counter() - t0,
    )


# ----------------------------------------------------------------------------- writing
def write_dataset(root: str | os.PathLike, sequences: Iterable[RawSequence | tuple], faces: np.ndarray,
                  units: str = "m") -> Path:
    """Write sequences in CoMA layout: ``<root>/<subject>/<expression>/<expression>.<k:06d>.ply``
    (binary PLY, frames numbered from 000001).

    Args:
        sequences: :class:`RawSequence` objects or ``(subject, expression, frames [T,N,3])``
          tuples, frames in metres; faces: int [F,3]; units: units to store ("m", "cm", "mm").
    Returns the root path.
    """
    from ..mesh.io import write_mesh

    if units not in UNITS:
        raise AnimateMeError(f"units: expected one of m, cm, mm, found {units!r}")
    root = Path(root)
    faces = np.asarray(faces, dtype=np.int64)
    scale = np.float32(1.0 / UNITS[units])
    for seq in sequences:
        if isinstance(seq, RawSequence):
            subj, expr, frames = seq.subject, seq.expression, seq.frames
        else:
            subj, expr, frames = seq
        for name, what in ((subj, "subject"), (expr, "expression")):
            if not name or "/" in str(name) or str(name).startswith("."):
                raise AnimateMeError(f"{what}: expected a plain folder name, found {name!r}")
        frames = np.asarray(frames, dtype=np.float32)
        if frames.ndim != 3 or frames.shape[2] != 3 or frames.shape[0] == 0:
            raise AnimateMeError(f"{subj}/{expr}: expected frames [T,N,3] with T >= 1, found {list(frames.shape)}")
        d = root / str(subj) / str(expr)
        d.mkdir(parents=True, exist_ok=True)
        for old in d.glob("*.ply"):
            old.unlink()
        for k in range(frames.shape[0]):
            write_mesh(d / f"{expr}.{k + 1:06d}.ply", frames[k] * scale, faces)
    return root
