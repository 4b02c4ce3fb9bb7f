"""Small shared helpers: atomic writes, devices, seeding, JSON."""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    The temporary file keeps the final suffix (numpy/imageio pick formats by suffix).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes 0600 files; give the result the usual permissions (0666 less the umask).
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def save_npz_atomic(path: str | os.PathLike, **arrays: Any) -> None:
    """np.savez (uncompressed) written atomically. Never stores Python objects."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def resolve_device(device: str | None = None):
    """'cuda' when present, else 'cpu'; an explicit ``device`` string overrides."""
    import torch

    if device in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


@contextlib.contextmanager
def staged_dir(out: str | os.PathLike) -> Iterator[Path]:
    """Yield a hidden staging folder inside ``out``; on success move everything in it into ``out``
    (replacing same-named entries). On failure nothing of it reaches ``out``."""
    import shutil

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=out))
    try:
        yield stage
        for item in stage.iterdir():
            dest = out / item.name
            if dest.is_dir():
                shutil.rmtree(dest)
            elif dest.exists():
                dest.unlink()
            os.replace(item, dest)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def save_torch_atomic(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save`` a dict of tensors / numbers / JSON strings atomically (temp file + rename)."""
    import torch

    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_torch_safe(path: str | os.PathLike, what: str, formats=None, map_location="cpu") -> dict:
    """``torch.load(weights_only=True)`` of a dict, with one-line AnimateMeErrors naming the file.

    ``what`` names the expected artefact ("an animateme checkpoint", "a classifier .pt file"...);
    ``formats``, if given, are the accepted values of the dict's ``"format"`` entry.
    """
    import torch

    from .errors import AnimateMeError

    path = Path(path)
    if not path.is_file():
        raise AnimateMeError(f"{path}: expected {what}, found no such file")
    try:
        d = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch/pickle raise many kinds for foreign data
        msg = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise AnimateMeError(f"{path}: expected {what} (torch.save, weights_only), "
                             f"found unreadable data ({msg})") from None
    if formats is not None and (not isinstance(d, dict) or d.get("format") not in tuple(formats)):
        found = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise AnimateMeError(f"{path}: expected {what} (format {' or '.join(map(repr, formats))}), found {found!r}")
    if not isinstance(d, dict):
        raise AnimateMeError(f"{path}: expected {what}, found a {type(d).__name__}")
    return d


def read_toml(path: str | os.PathLike, table: str | None = None) -> dict:
    """The dict of a TOML config file; with ``table``, the keys of a ``[table]`` section are merged
    into the top level (top-level keys win). One-line AnimateMeError for a missing or invalid file."""
    import tomllib

    from .errors import AnimateMeError

    p = Path(path)
    if not p.is_file():
        raise AnimateMeError(f"{p}: expected a TOML config file, found no such file")
    try:
        d = tomllib.loads(p.read_text("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise AnimateMeError(f"{p}: expected valid TOML, found {exc}") from exc
    if table is not None and isinstance(d.get(table), dict):
        d = {**d.pop(table), **d}
    return d


def from_known_fields(cls, d: dict):
    """``cls(**d)`` for a dataclass, ignoring keys that are not its fields (configs saved by newer or
    older versions load with the fields they share)."""
    from dataclasses import fields

    known = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in d.items() if k in known})
