"""Small shared helpers: atomic writes, devices, seeding, JSON."""
from __future__ import annotations

import contextlib
import json
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    The temporary file keeps the final suffix (numpy/imageio pick formats by suffix) and carries
    this process's id (``.<stem>.<pid>.<random>.tmp<suffix>``), so temporaries left by a killed
    process are removed by the next write to the same folder (:func:`remove_stale_temps`). An OS
    error (no permission, disk full, a file where a folder should be) becomes one
    :class:`AnimateMeError` naming ``path``; nothing is left behind.
    """
    from .errors import AnimateMeError

    path = Path(path)
    if path.is_dir():
        raise AnimateMeError(f"{path}: expected a file path to write, found a folder")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(path.parent)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.{os.getpid()}.", suffix=f".tmp{path.suffix}",
                                   dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise AnimateMeError(f"{path}: cannot write ({os_reason(exc)})") from None
    tmp_path = Path(tmp)
    try:
        try:
            yield tmp_path
            # mkstemp makes 0600 files; give the result the usual permissions (0666 less the umask).
            os.chmod(tmp_path, 0o666 & ~_umask())
            os.replace(tmp_path, path)
        except OSError as exc:
            raise AnimateMeError(f"{path}: cannot write ({os_reason(exc)})") from None
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def os_reason(exc: OSError) -> str:
    """The reason of an OS error without the file name (the caller names the user's path)."""
    return exc.strerror or type(exc).__name__


_TEMP_RE = re.compile(r"^\.(?:.+)\.(\d+)\.[^.]+\.tmp(?:\.[^.]*)?$")
_STAGE_RE = re.compile(r"^\..+\.(?:staging|old)-(\d+)-[^.]+$")


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists (on this machine)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


STALE_TEMP_AGE_S = 60.0


def remove_stale_temps(folder: str | os.PathLike, min_age_s: float = STALE_TEMP_AGE_S) -> list[Path]:
    """Remove the temporaries of :func:`atomic_path` and :func:`output_dir` in ``folder`` whose
    process no longer runs (left by a SIGKILL or a power cut) and that are at least ``min_age_s``
    old (a writer in another PID namespace, e.g. another container on a shared folder, is not
    visible to this one). Returns what was removed."""
    import shutil
    import time as _time

    removed = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    now = _time.time()
    for e in entries:
        m = _TEMP_RE.match(e.name) or _STAGE_RE.match(e.name)
        if not m or pid_alive(int(m.group(1))):
            continue
        try:
            if now - e.lstat().st_mtime < min_age_s:
                continue
        except OSError:
            continue
        try:
            if e.is_dir() and not e.is_symlink():
                shutil.rmtree(e)
            else:
                e.unlink()
            removed.append(e)
        except OSError:
            pass
    return removed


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
    """Strict JSON (no NaN/Infinity, which JSON does not have: they are written as null)."""
    write_text_atomic(path, dumps_json(obj, indent=2) + "\n")


def dumps_json(obj: Any, default=None, **kw) -> str:
    """``json.dumps`` that always writes strict JSON: NaN and infinities become null (JSON has no
    such numbers; Python's default writes ``NaN``, which other readers reject). ``default``: for
    other objects (after numpy scalars/arrays and paths)."""
    def fallback(o):
        try:
            return _json_default(o)
        except TypeError:
            if default is None:
                raise
            return default(o)

    return json.dumps(_finite_json(obj), allow_nan=False, default=fallback, **kw)


def _finite_json(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, np.floating):
        return float(o) if np.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return _finite_json(o.tolist())
    return o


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


def available_devices() -> list[str]:
    """The torch devices this machine has: 'cpu', then 'cuda:0'.. (and 'mps' on Apple silicon)."""
    import torch

    devs = ["cpu"]
    if torch.cuda.is_available():
        devs += [f"cuda:{i}" for i in range(torch.cuda.device_count())]
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        devs.append("mps")
    return devs


def resolve_device(device: str | None = None, flag: str = "--device"):
    """'cuda' when present, else 'cpu'; an explicit ``device`` string overrides. A device string
    torch does not know, or one this machine does not have, is a one-line AnimateMeError that
    lists the available devices."""
    import torch

    from .errors import AnimateMeError

    if isinstance(device, torch.device):
        device = str(device)
    if device in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    avail = available_devices()
    try:
        dev = torch.device(str(device))
    except (RuntimeError, ValueError, TypeError):
        raise AnimateMeError(f"{flag}: expected a device such as {', '.join(avail)}, found {device!r}") from None
    ok = (dev.type == "cpu"
          or (dev.type == "cuda" and torch.cuda.is_available()
              and (dev.index is None or dev.index < torch.cuda.device_count()))
          or (dev.type == "mps" and "mps" in avail))
    if not ok:
        raise AnimateMeError(f"{flag}: expected an available device ({', '.join(avail)}), found {device!r}"
                             + (" (no CUDA GPU is visible)" if dev.type == "cuda" and not torch.cuda.is_available()
                                else ""))
    return dev


def check_number(value, flag: str, lo=None, hi=None, *, integer: bool = False, lo_open: bool = False):
    """``value`` as a finite number within [lo, hi] (``lo_open``: > lo), else a one-line
    AnimateMeError naming ``flag``. Returns it (int when ``integer``)."""
    from .errors import AnimateMeError

    if lo is None and hi is None:
        rng = ""
    elif hi is None:
        rng = f" {'>' if lo_open else '>='} {lo:g}"
    else:
        rng = f" in {'(' if lo_open else '['}{'-inf' if lo is None else f'{lo:g}'}, {hi:g}]"
    what = ("an integer" if integer else "a finite number") + rng
    if isinstance(value, bool):
        raise AnimateMeError(f"{flag}: expected {what}, found {value!r}")
    if integer and isinstance(value, (int, np.integer)):
        v = int(value)
    else:
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise AnimateMeError(f"{flag}: expected {what}, found {value!r}") from None
        if not math.isfinite(v) or (integer and v != int(v)):
            raise AnimateMeError(f"{flag}: expected {what}, found {value!r}")
    if (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and v > hi):
        raise AnimateMeError(f"{flag}: expected {what}, found {int(v) if integer else f'{v:g}'}")
    return int(v) if integer else v


def check_output_location(path: str | os.PathLike, flag: str, *, folder: bool = True) -> Path:
    """Before any long work: ``path`` can be written as a folder (``folder``) or a file. Walks up to
    the nearest existing ancestor, which must be a writable folder (a probe file is created and
    removed there: permission bits alone mislead under root or ACLs). Returns the path."""
    from .errors import AnimateMeError

    p = Path(path)
    if p.exists():
        if folder and not p.is_dir():
            raise AnimateMeError(f"{flag} {p}: expected a folder, found a file")
        if not folder and p.is_dir():
            raise AnimateMeError(f"{flag} {p}: expected a file path, found a folder")
    anc = p if (p.exists() and p.is_dir()) else p.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise AnimateMeError(f"{flag} {p}: expected a folder path, found that {anc} is a file")
    try:
        fd, probe = tempfile.mkstemp(prefix=f".probe.{os.getpid()}.", suffix=".tmp", dir=anc)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise AnimateMeError(f"{flag} {p}: cannot write in {anc} ({os_reason(exc)})") from None
    return p


@contextlib.contextmanager
def staged_dir(out: str | os.PathLike) -> Iterator[Path]:
    """Yield a hidden staging folder inside ``out``; on success move everything in it into ``out``
    (replacing same-named entries). On failure nothing of it reaches ``out``; an OS error becomes
    one AnimateMeError naming ``out``."""
    import shutil

    from .errors import AnimateMeError

    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=".staging-", dir=out))
    except OSError as exc:
        raise AnimateMeError(f"{out}: cannot write the outputs ({os_reason(exc)})") from None
    try:
        try:
            yield stage
            for item in stage.iterdir():
                dest = out / item.name
                if dest.is_dir():
                    shutil.rmtree(dest)
                elif dest.exists():
                    dest.unlink()
                os.replace(item, dest)
        except OSError as exc:
            raise AnimateMeError(f"{out}: cannot write the outputs ({os_reason(exc)})") from None
        except AnimateMeError as exc:  # name the user's folder, not the staging one
            raise AnimateMeError(str(exc).replace(str(stage), str(out))) from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def check_output_dir(out: str | os.PathLike, *, overwrite: bool = False, flag: str = "--out") -> Path:
    """Before any long work: ``out`` is a folder we may fill with :func:`output_dir`: writable, and
    absent or empty unless ``overwrite`` (then it is replaced whole, never merged: a folder after a
    run holds exactly that run's outputs). Refuses to replace the working directory, one of its
    parents or the home folder."""
    from .errors import AnimateMeError

    out = check_output_location(out, flag, folder=True)
    if out.is_dir():
        entries = [e for e in out.iterdir()]
        if entries and not overwrite:
            raise AnimateMeError(f"{flag} {out}: expected a new or empty folder, found {len(entries)} "
                                 f"{'entry' if len(entries) == 1 else 'entries'} "
                                 "(pass --overwrite to replace it with this run's outputs, or choose another folder)")
        if entries:
            r = out.resolve()
            cwd, home = Path.cwd().resolve(), Path.home().resolve()
            if r == home or cwd == r or r in cwd.parents or r == Path(r.anchor):
                raise AnimateMeError(f"{flag} {out}: expected an output folder, found the working, home or root "
                                     "folder (--overwrite replaces the folder whole); choose a new folder")
    return out


@contextlib.contextmanager
def output_dir(out: str | os.PathLike, *, overwrite: bool = False, flag: str = "--out") -> Iterator[Path]:
    """Yield a fresh staging folder beside ``out`` (``.<name>.staging-<pid>-<random>``); when the
    block succeeds it becomes ``out`` (an existing ``out`` is swapped out by two renames and then
    deleted, so ``out`` is always either the old folder or the whole new one). On failure the
    staging folder is removed and ``out`` is untouched; OS errors become one AnimateMeError naming
    ``out``. Staging folders of killed runs are removed first."""
    import shutil

    from .errors import AnimateMeError

    out = check_output_dir(out, overwrite=overwrite, flag=flag)
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(parent)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.staging-{os.getpid()}-", dir=parent))
    except OSError as exc:
        raise AnimateMeError(f"{out}: cannot write the outputs ({os_reason(exc)})") from None
    old = None
    try:
        try:
            yield stage
            os.chmod(stage, 0o777 & ~_umask())
            if out.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-{os.getpid()}-", dir=parent))
                os.replace(out, old / "out")
            os.replace(stage, out)
        except OSError as exc:
            if old is not None and (old / "out").exists() and not out.exists():
                os.replace(old / "out", out)  # put the previous outputs back
            raise AnimateMeError(f"{out}: cannot write the outputs ({os_reason(exc)})") from None
        except AnimateMeError as exc:
            raise AnimateMeError(str(exc).replace(str(stage), str(out))) from None
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def weights_digest(payload: Any) -> str:
    """SHA-256 of everything in a checkpoint dict except its ``"digest"`` entry: every tensor's
    key path, dtype, shape and bytes, and every other value's repr, in sorted key order."""
    import hashlib

    import torch

    h = hashlib.sha256()

    def walk(o, key):
        if isinstance(o, torch.Tensor):
            t = o.detach().cpu().contiguous()
            h.update(f"T{key}|{t.dtype}|{tuple(t.shape)}|".encode())
            if t.numel():
                h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(o, dict):
            ks = [k for k in o if not (key == "" and k == "digest")]
            h.update(f"D{key}|{len(ks)}|".encode())
            for k in sorted(ks, key=lambda k: (type(k).__name__, str(k))):
                walk(o[k], f"{key}/{k}")
        elif isinstance(o, (list, tuple)):
            h.update(f"L{key}|{len(o)}|".encode())
            for i, v in enumerate(o):
                walk(v, f"{key}[{i}]")
        else:
            h.update(f"V{key}|{o!r}|".encode())

    walk(payload, "")
    return "sha256:" + h.hexdigest()


def save_torch_atomic(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save`` a dict of tensors / numbers / JSON strings atomically (temp file + rename),
    with ``payload["digest"]`` = :func:`weights_digest` (verified by :func:`load_torch_safe`)."""
    import torch

    from .errors import AnimateMeError

    path = Path(path)
    payload = dict(payload)
    payload["digest"] = weights_digest(payload)
    with atomic_path(path) as tmp:
        try:
            torch.save(payload, tmp)
        except RuntimeError as exc:  # torch's zip writer reports a full disk as an obscure RuntimeError
            import shutil

            try:
                free = shutil.disk_usage(path.parent).free
            except OSError:
                free = None
            if free is not None and free < 4 * 2 ** 20:
                msg = f"No space left on device: {free // 1024} KB free"
            else:
                msg = str(exc).strip().splitlines()[-1][-120:] if str(exc).strip() else type(exc).__name__
            raise AnimateMeError(f"{path}: cannot write ({msg})") from None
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
    import zipfile

    try:
        if not zipfile.is_zipfile(path):  # torch.save writes a zip archive (old versions: a pickle)
            with open(path, "rb") as fh:
                head = fh.read(4)
            if head.startswith(b"PK"):
                raise AnimateMeError(f"{path}: expected {what} (torch.save, weights_only), found unreadable data "
                                     "(a truncated or damaged zip archive)")
            if not head.startswith(b"\x80"):
                raise AnimateMeError(f"{path}: expected {what} (torch.save, weights_only), found unreadable data "
                                     f"(not a torch.save file: {len(head) and 'starts with ' + repr(head) or 'empty'})")
    except OSError as exc:
        raise AnimateMeError(f"{path}: expected {what}, found an unreadable file ({os_reason(exc)})") from None
    try:
        d = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch/pickle raise many kinds for foreign data
        text = str(exc).strip()
        if "Weights only load failed" in text:
            msg = "it holds Python objects other than tensors and plain values, which are never unpickled"
        elif "zip archive" in text or "central directory" in text or "failed finding" in text:
            msg = "not a complete torch.save zip archive: truncated or another kind of file"
        else:
            msg = text.splitlines()[0][:120] if text else type(exc).__name__
        raise AnimateMeError(f"{path}: expected {what} (torch.save, weights_only), "
                             f"found unreadable data ({msg})") from None
    if formats is not None and (not isinstance(d, dict) or d.get("format") not in tuple(formats)):
        found = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise AnimateMeError(f"{path}: expected {what} (format {' or '.join(map(repr, formats))}), found {found!r}")
    if not isinstance(d, dict):
        raise AnimateMeError(f"{path}: expected {what}, found a {type(d).__name__}")
    if "digest" in d:  # files written before digests were added have none and load as before
        if d["digest"] != weights_digest(d):
            raise AnimateMeError(f"{path}: expected {what} whose contents match its stored digest, found "
                                 "different bytes (the file is corrupted: copy or download it again)")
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


def renamed(d: dict, old_names: dict[str, str]) -> dict:
    """``d`` with the keys of ``old_names`` (old -> new, names of configs saved by older versions)
    under their new names; a new name present in ``d`` wins over its old one."""
    out = {k: v for k, v in d.items() if k not in old_names}
    for old, new in old_names.items():
        if old in d and new not in d:
            out[new] = d[old]
    return out


def from_known_fields(cls, d: dict):
    """``cls(**d)`` for a dataclass, ignoring keys that are not its fields (configs saved by newer or
    older versions load with the fields they share)."""
    from dataclasses import fields

    known = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in d.items() if k in known})


def check_field_types(obj, where: str) -> None:
    """Each scalar field of a config dataclass has its declared type (int, float, str, bool, or
    ``X | None``), and numbers are finite: ``steps = "many"`` or ``lr = nan`` in a TOML file is one
    AnimateMeError naming ``where.field`` instead of a traceback later. Ints are accepted for floats;
    tuple/list/other fields are left to the dataclass's own checks."""
    import dataclasses
    import typing

    from .errors import AnimateMeError

    try:
        hints = typing.get_type_hints(type(obj))
    except Exception:  # noqa: BLE001 - unresolvable annotations: nothing to check against
        return
    names = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}
    for f in dataclasses.fields(obj):
        h = hints.get(f.name)
        v = getattr(obj, f.name)
        args = typing.get_args(h)
        optional = type(None) in args
        base = [a for a in args if a is not type(None)] if args else [h]
        if len(base) != 1 or base[0] not in names:
            continue
        t = base[0]
        if v is None and optional:
            continue
        ok = (isinstance(v, bool) if t is bool else
              isinstance(v, int) and not isinstance(v, bool) if t is int else
              isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) if t is float else
              isinstance(v, str))
        if not ok:
            raise AnimateMeError(f"{where}.{f.name}: expected {names[t]}{' or none' if optional else ''}, "
                                 f"found {v!r}")
