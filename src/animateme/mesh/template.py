"""The fixed-topology mesh template: hierarchy (D/U), per-level spirals, topology hash.

Stored as plain numpy arrays (npz, no pickle) so it can be embedded in other npz files and in
torch checkpoints (every array is numeric; config and hash are UTF-8 bytes in uint8 arrays).
"""
from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import scipy.sparse as sp

from animateme.errors import AnimateMeError

FORMAT_VERSION = 1


def topology_hash(faces: np.ndarray, n_vertices: int) -> str:
    """sha256 (first 16 hex chars) over the vertex count and the int64 little-endian faces [F, 3]."""
    h = hashlib.sha256()
    h.update(np.int64(int(n_vertices)).astype("<i8").tobytes())
    h.update(np.ascontiguousarray(np.asarray(faces).reshape(-1, 3), dtype="<i8").tobytes())
    return h.hexdigest()[:16]


def _normalise_config(
    factors: Sequence[float] = (4, 4, 4, 4),
    spiral_length: int | Sequence[int] = 9,
    dilation: int | Sequence[int] = 1,
) -> dict[str, Any]:
    factors = [int(f) if float(f).is_integer() else float(f) for f in factors]
    n_levels = len(factors) + 1

    def per_level(value, name):
        if np.isscalar(value):
            return [int(value)] * n_levels
        vals = [int(x) for x in value]
        if len(vals) != n_levels:
            raise AnimateMeError(
                f"{name}: expected one value or {n_levels} values (one per level), found {len(vals)}"
            )
        return vals

    return {
        "version": FORMAT_VERSION,
        "factors": factors,
        "spiral_length": per_level(spiral_length, "spiral_length"),
        "dilation": per_level(dilation, "dilation"),
    }


def _bytes_array(text: str) -> np.ndarray:
    return np.frombuffer(text.encode("utf-8"), dtype=np.uint8).copy()


def _text(a: Any) -> str:
    if isinstance(a, str):
        return a
    if isinstance(a, bytes):
        return a.decode("utf-8")
    if hasattr(a, "detach"):  # torch tensor
        a = a.detach().cpu().numpy()
    arr = np.asarray(a)
    if arr.dtype.kind in ("U", "S"):
        v = arr.item() if arr.ndim == 0 else arr.reshape(-1)[0]
        return v.decode("utf-8") if isinstance(v, bytes) else str(v)
    return arr.astype(np.uint8).tobytes().decode("utf-8")


@dataclass
class Template:
    """Fixed-topology template with its down/up-sampling hierarchy.

    Fields:
        vertices: float32 [N, 3] template positions (metres).
        faces: int64 [F, 3].
        level_vertices: list of float32 [N_l, 3]; level 0 is the full mesh, level l+1 a subset
            of level l's vertices.
        level_faces: list of int64 [F_l, 3].
        spirals: list of int64 [N_l, L_l] spiral indices per level (row i starts with i).
        down: list of csr float32 [N_{l+1}, N_l] 0/1 selection matrices.
        up: list of csr float32 [N_l, N_{l+1}] barycentric up-sampling matrices (rows sum to 1).
        topology_hash: :func:`topology_hash` of (faces, N).
        config: dict(version, factors, spiral_length [per level], dilation [per level]).
    """

    vertices: np.ndarray
    faces: np.ndarray
    level_vertices: list[np.ndarray]
    level_faces: list[np.ndarray]
    spirals: list[np.ndarray]
    down: list[sp.csr_matrix]
    up: list[sp.csr_matrix]
    topology_hash: str
    config: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(
        cls,
        vertices: np.ndarray,
        faces: np.ndarray,
        factors: Sequence[float] = (4, 4, 4, 4),
        spiral_length: int | Sequence[int] = 9,
        dilation: int | Sequence[int] = 1,
    ) -> "Template":
        """Build the hierarchy and spirals from template vertices float [N, 3] and faces int [F, 3]."""
        from animateme.mesh.hierarchy import build_hierarchy
        from animateme.mesh.io import validate_mesh
        from animateme.mesh.spirals import compute_spirals

        vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        faces = np.ascontiguousarray(faces, dtype=np.int64)
        validate_mesh(vertices, faces, source="template")
        cfg = _normalise_config(factors, spiral_length, dilation)
        lv, lf, down, up = build_hierarchy(vertices, faces, cfg["factors"])
        spirals = [
            compute_spirals(f, v.shape[0], length=L, dilation=d, vertices=v)
            for v, f, L, d in zip(lv, lf, cfg["spiral_length"], cfg["dilation"])
        ]
        return cls(
            vertices=vertices,
            faces=faces,
            level_vertices=lv,
            level_faces=lf,
            spirals=spirals,
            down=down,
            up=up,
            topology_hash=topology_hash(faces, vertices.shape[0]),
            config=cfg,
        )

    @classmethod
    def cached(
        cls,
        vertices: np.ndarray,
        faces: np.ndarray,
        cache_dir: str | os.PathLike,
        **cfg: Any,
    ) -> "Template":
        """Like :meth:`build`, reusing ``cache_dir/template_<hash>_<cfg>.npz`` when its topology
        hash, config and template vertices (within 1e-6 m) match; otherwise builds and saves."""
        vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        faces = np.ascontiguousarray(faces, dtype=np.int64)
        norm = _normalise_config(**cfg)
        thash = topology_hash(faces, vertices.shape[0])
        ckey = hashlib.sha256(json.dumps(norm, sort_keys=True).encode()).hexdigest()[:8]
        path = Path(cache_dir) / f"template_{thash}_{ckey}.npz"
        if path.exists():
            try:
                t = cls.load(path)
                if (
                    t.topology_hash == thash
                    and t.config == norm
                    and t.vertices.shape == vertices.shape
                    and np.allclose(t.vertices, vertices, rtol=0.0, atol=1e-6)
                ):
                    return t
            except AnimateMeError:
                pass
        t = cls.build(vertices, faces, **cfg)
        t.save(path)
        return t

    # ------------------------------------------------------------------ properties
    @property
    def num_levels(self) -> int:
        """Number of levels including level 0 (= len(down) + 1)."""
        return len(self.level_vertices)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def level_sizes(self) -> list[int]:
        """[N_0, N_1, ...] vertices per level."""
        return [int(v.shape[0]) for v in self.level_vertices]

    def reconstruction_error(self) -> list[dict]:
        """Per level l < num_levels-1: ||U_l D_l V_l - V_l|| over level l's vertices, in mm.

        Returns list of dict(level, n_vertices, mean_mm, max_mm).
        """
        out = []
        for li, (d, u) in enumerate(zip(self.down, self.up)):
            v = self.level_vertices[li].astype(np.float64)
            rec = u @ (d @ v)
            err = np.linalg.norm(rec - v, axis=1) * 1000.0
            out.append(
                {
                    "level": li,
                    "n_vertices": int(v.shape[0]),
                    "mean_mm": float(err.mean()) if err.size else 0.0,
                    "max_mm": float(err.max()) if err.size else 0.0,
                }
            )
        return out

    # ------------------------------------------------------------------ serialisation
    def to_arrays(self, prefix: str = "template/") -> dict[str, np.ndarray]:
        """Flat dict of numeric numpy arrays (npz / torch-checkpoint friendly)."""
        p = prefix
        d: dict[str, np.ndarray] = {
            f"{p}vertices": np.ascontiguousarray(self.vertices, dtype=np.float32),
            f"{p}faces": np.ascontiguousarray(self.faces, dtype=np.int64),
            f"{p}num_levels": np.array(self.num_levels, dtype=np.int64),
            f"{p}topology_hash": _bytes_array(self.topology_hash),
            f"{p}config": _bytes_array(json.dumps(self.config, sort_keys=True)),
        }
        for li in range(self.num_levels):
            d[f"{p}level{li}/vertices"] = np.ascontiguousarray(self.level_vertices[li], dtype=np.float32)
            d[f"{p}level{li}/faces"] = np.ascontiguousarray(self.level_faces[li], dtype=np.int64)
            d[f"{p}level{li}/spirals"] = np.ascontiguousarray(self.spirals[li], dtype=np.int64)
        for name, mats in (("down", self.down), ("up", self.up)):
            for li, m in enumerate(mats):
                m = sp.csr_matrix(m, dtype=np.float32)
                d[f"{p}{name}{li}/data"] = np.ascontiguousarray(m.data, dtype=np.float32)
                d[f"{p}{name}{li}/indices"] = np.ascontiguousarray(m.indices, dtype=np.int64)
                d[f"{p}{name}{li}/indptr"] = np.ascontiguousarray(m.indptr, dtype=np.int64)
                d[f"{p}{name}{li}/shape"] = np.array(m.shape, dtype=np.int64)
        return d

    @classmethod
    def from_arrays(cls, d: Mapping[str, Any], prefix: str = "template/") -> "Template":
        """Inverse of :meth:`to_arrays`. Values may be numpy arrays or torch tensors."""
        p = prefix

        def get(key: str) -> np.ndarray:
            if key not in d:
                raise AnimateMeError(f"{key}: expected a template array, found it missing")
            v = d[key]
            if hasattr(v, "detach"):  # torch tensor
                v = v.detach().cpu().numpy()
            return np.asarray(v)

        try:
            n_levels = int(get(f"{p}num_levels").reshape(-1)[0])
            config = json.loads(_text(d[f"{p}config"])) if f"{p}config" in d else {}
            if f"{p}topology_hash" not in d:
                raise AnimateMeError(f"{p}topology_hash: expected a template array, found it missing")
            thash = _text(d[f"{p}topology_hash"])
        except (ValueError, UnicodeDecodeError) as exc:
            raise AnimateMeError(f"{p}config: expected UTF-8 JSON, found {exc}") from exc

        def csr(name: str, li: int) -> sp.csr_matrix:
            shape = tuple(int(x) for x in get(f"{p}{name}{li}/shape"))
            return sp.csr_matrix(
                (
                    get(f"{p}{name}{li}/data").astype(np.float32),
                    get(f"{p}{name}{li}/indices").astype(np.int64),
                    get(f"{p}{name}{li}/indptr").astype(np.int64),
                ),
                shape=shape,
                dtype=np.float32,
            )

        try:
            t = cls._from_arrays_unchecked(lambda k: get(p + k), csr, n_levels, thash, config)
        except ValueError as exc:
            raise AnimateMeError(f"{p}: expected consistent template arrays, found {exc}") from None
        sizes = t.level_sizes
        if sizes[0] != t.vertices.shape[0]:
            raise AnimateMeError(f"{p}level0/vertices: expected {t.vertices.shape[0]} rows, found {sizes[0]}")
        for li in range(n_levels):
            s = t.spirals[li]
            if s.ndim != 2 or s.shape[0] != sizes[li] or (s.size and (s.min() < 0 or s.max() >= sizes[li])):
                raise AnimateMeError(
                    f"{p}level{li}/spirals: expected indices in [0, {sizes[li] - 1}] for {sizes[li]} rows, "
                    f"found shape {list(s.shape)}"
                )
        for li in range(n_levels - 1):
            if t.down[li].shape != (sizes[li + 1], sizes[li]) or t.up[li].shape != (sizes[li], sizes[li + 1]):
                raise AnimateMeError(
                    f"{p}down{li}/shape: expected D {(sizes[li + 1], sizes[li])} and U "
                    f"{(sizes[li], sizes[li + 1])}, found {t.down[li].shape} and {t.up[li].shape}"
                )
        if topology_hash(t.faces, t.vertices.shape[0]) != t.topology_hash:
            raise AnimateMeError(
                f"{p}topology_hash: expected {topology_hash(t.faces, t.vertices.shape[0])} "
                f"(computed from the stored faces), found {t.topology_hash}"
            )
        return t

    @classmethod
    def _from_arrays_unchecked(cls, get, csr, n_levels: int, thash: str, config: dict) -> "Template":
        p = ""  # ``get`` adds the prefix
        return cls(
            vertices=get(f"{p}vertices").astype(np.float32),
            faces=get(f"{p}faces").astype(np.int64),
            level_vertices=[get(f"{p}level{i}/vertices").astype(np.float32) for i in range(n_levels)],
            level_faces=[get(f"{p}level{i}/faces").astype(np.int64).reshape(-1, 3) for i in range(n_levels)],
            spirals=[get(f"{p}level{i}/spirals").astype(np.int64) for i in range(n_levels)],
            down=[csr("down", i) for i in range(n_levels - 1)],
            up=[csr("up", i) for i in range(n_levels - 1)],
            topology_hash=thash,
            config=config,
        )

    def save(self, path: str | os.PathLike) -> None:
        """Write one uncompressed .npz atomically (no pickled objects)."""
        from animateme.utils import save_npz_atomic

        save_npz_atomic(path, **self.to_arrays(prefix="template/"))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Template":
        path = Path(path)
        if not path.is_file():
            raise AnimateMeError(f"{path}: expected a template .npz file, found no such file")
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise AnimateMeError(f"{path}: expected a template .npz file, found unreadable data ({msg})") from None
        try:
            return cls.from_arrays(d, prefix="template/")
        except AnimateMeError as exc:
            raise AnimateMeError(f"{path}: {exc}") from exc

    def __eq__(self, other: object) -> bool:  # arrays: compare by value
        if not isinstance(other, Template):
            return NotImplemented
        if self.topology_hash != other.topology_hash or self.config != other.config:
            return False
        if self.num_levels != other.num_levels:
            return False
        if not (np.array_equal(self.vertices, other.vertices) and np.array_equal(self.faces, other.faces)):
            return False
        for a, b in zip(self.level_vertices + self.level_faces + self.spirals,
                        other.level_vertices + other.level_faces + other.spirals):
            if a.shape != b.shape or not np.array_equal(a, b):
                return False
        for a, b in zip(self.down + self.up, other.down + other.up):
            if a.shape != b.shape or (a != b).nnz:
                return False
        return True

    __hash__ = None  # mutable, compared by value
