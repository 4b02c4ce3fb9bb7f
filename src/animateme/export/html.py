"""A self-contained index.html showing exported previews in a grid (no network assets, no JS)."""
from __future__ import annotations

import html as _html
from pathlib import Path
from typing import Any, Iterable, Mapping

from ..errors import AnimateMeError
from ..utils import write_text_atomic

__all__ = ["write_index"]

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,Helvetica,Arial,sans-serif;margin:24px;
background:#fafafa;color:#222}
h1{font-size:1.4em;margin:0 0 4px}
p.sub{color:#666;margin:0 0 18px}
.grid{display:grid;grid-template-columns:repeat(auto-fill,minmax(280px,1fr));gap:16px}
.card{background:#fff;border:1px solid #ddd;border-radius:8px;padding:10px;overflow:hidden}
.card h2{font-size:1em;margin:0 0 8px;word-break:break-word}
.card video,.card img{width:100%;height:auto;display:block;background:#fff;border-radius:4px}
.card a.strip img{margin-top:8px;border:1px solid #eee}
.grid.wide{grid-template-columns:repeat(auto-fill,minmax(460px,1fr))}
.embed{margin:0 0 18px}.embed h2{font-size:1em;margin:0 0 6px}
.embed iframe{width:100%;height:620px;border:1px solid #ddd;border-radius:8px;background:#fff}
.card .links{margin:8px 0 0;font-size:.9em}
.card .links a{margin-right:12px}
.card table{font-size:.85em;border-collapse:collapse;margin-top:6px;width:100%}
.card td{padding:1px 6px 1px 0;vertical-align:top}
.card td.k{color:#666;white-space:nowrap}
.card pre{font-size:.8em;white-space:pre-wrap;margin:6px 0 0}
"""


def _rel(value: Any, out_dir: Path, field: str) -> str | None:
    """A path usable as a relative URL from ``out_dir``; absolute paths inside out_dir are relativised."""
    if value is None or value == "":
        return None
    p = Path(str(value))
    if p.is_absolute():
        try:
            p = p.resolve().relative_to(out_dir.resolve())
        except ValueError:
            raise AnimateMeError(f"{field}: expected a path inside {out_dir}, found {value}") from None
    return p.as_posix()


def _url(rel: str) -> str:
    from urllib.parse import quote

    return _html.escape(quote(rel, safe="/._-~"), quote=True)


def _details_html(details: Any) -> str:
    if details is None or details == "":
        return ""
    if isinstance(details, Mapping):
        rows = "".join(
            f'<tr><td class="k">{_html.escape(str(k))}</td><td>{_html.escape(_fmt(v))}</td></tr>'
            for k, v in details.items()
        )
        return f"<table>{rows}</table>"
    return f"<pre>{_html.escape(str(details))}</pre>"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def write_index(out_dir, entries: Iterable[Mapping[str, Any]], title: str = "AnimateMe results",
                subtitle: str | None = None, filename: str = "index.html", embed: str | None = None,
                embed_title: str | None = None) -> Path:
    """Write ``out_dir/index.html`` (atomically) showing ``entries`` in a grid and return its path.

    Each entry is a dict with ``title`` (str), ``video`` (path relative to ``out_dir`` of an .mp4 or
    .gif; optional), ``gif`` (optional .gif shown if the browser cannot play the mp4), ``image``
    (optional still), ``glb`` (optional .glb download link), ``details`` (str or dict; optional),
    ``strip`` (optional PNG shown under the clip, linked to the full-size image) and ``links``
    (optional {label: path}). MP4s are shown with ``<video controls autoplay loop muted
    playsinline>`` (play/pause, scrub) whose fallback is the gif. ``embed``: a page (path relative
    to ``out_dir``, e.g. a 3D viewer) shown in a frame above the grid, titled ``embed_title``.
    """
    out_dir = Path(out_dir)
    cards = []
    for i, e in enumerate(entries):
        if not isinstance(e, Mapping):
            raise AnimateMeError(f"entries[{i}]: expected a dict, found {type(e).__name__}")
        unknown = set(e) - {"title", "video", "gif", "image", "glb", "details", "links", "strip"}
        if unknown:
            raise AnimateMeError(f"entries[{i}]: expected keys title/video/gif/image/glb/details/links/strip, "
                                 f"found {sorted(unknown)}")
        t = _html.escape(str(e.get("title", f"entry {i}")))
        video = _rel(e.get("video"), out_dir, f"entries[{i}].video")
        gif = _rel(e.get("gif"), out_dir, f"entries[{i}].gif")
        image = _rel(e.get("image"), out_dir, f"entries[{i}].image")
        glb = _rel(e.get("glb"), out_dir, f"entries[{i}].glb")
        strip = _rel(e.get("strip"), out_dir, f"entries[{i}].strip")
        media = ""
        if video and video.lower().endswith(".gif"):
            gif, video = gif or video, None
        if video:
            fallback = (f'<img src="{_url(gif)}" alt="{t}">' if gif else
                        f'<a href="{_url(video)}">{_html.escape(video)}</a>')
            media = (f'<video controls autoplay loop muted playsinline preload="auto" src="{_url(video)}">'
                     f"{fallback}</video>")
        elif gif:
            media = f'<img src="{_url(gif)}" alt="{t}" loading="lazy">'
        elif image:
            media = f'<img src="{_url(image)}" alt="{t}" loading="lazy">'
        if strip:
            media += (f'<a class="strip" href="{_url(strip)}"><img src="{_url(strip)}" '
                      f'alt="{t}: neutral, mid, apex, displacement (mm)" loading="lazy"></a>')
        links = []
        if video:
            links.append(f'<a href="{_url(video)}">mp4</a>')
        if gif:
            links.append(f'<a href="{_url(gif)}">gif</a>')
        if strip:
            links.append(f'<a href="{_url(strip)}">strip (png)</a>')
        if glb:
            links.append(f'<a href="{_url(glb)}" download>glb (3D)</a>')
        for label, target in (e.get("links") or {}).items():
            r = _rel(target, out_dir, f"entries[{i}].links.{label}")
            links.append(f'<a href="{_url(r)}">{_html.escape(str(label))}</a>')
        link_html = f'<div class="links">{" ".join(links)}</div>' if links else ""
        cards.append(f'<div class="card"><h2>{t}</h2>{media}{link_html}{_details_html(e.get("details"))}</div>')
    sub = f'<p class="sub">{_html.escape(subtitle)}</p>' if subtitle else ""
    emb = _rel(embed, out_dir, "embed")
    if emb:
        cap = _html.escape(str(embed_title or emb))
        sub += (f'<div class="embed"><h2>{cap} <a href="{_url(emb)}">(open full page)</a></h2>'
                f'<iframe src="{_url(emb)}" title="{cap}"></iframe></div>\n')
    doc = (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
        f"<title>{_html.escape(str(title))}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        f"<h1>{_html.escape(str(title))}</h1>\n{sub}\n<div class=\"grid wide\">\n"
        + "\n".join(cards)
        + "\n</div>\n</body>\n</html>\n"
    )
    path = out_dir / filename
    write_text_atomic(path, doc)
    return path
