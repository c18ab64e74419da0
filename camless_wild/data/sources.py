"""Ingest sources: URL lists (.txt, .csv), URLs, video files and folders of videos, each with a stable uid."""

from __future__ import annotations

import csv
import hashlib
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qs, urlsplit, urlunsplit

from camless_wild.data.video import VIDEO_EXTENSIONS
from camless_wild.errors import DataError

ACCEPTED_SCHEMES = ("http", "https")


@dataclass(frozen=True)
class Source:
    uid: str
    source: str  # the URL or absolute path as given (normalised)
    kind: str  # url | file | refused
    reason: str = ""  # why a source is refused before any work


def _looks_like_url(text: str) -> bool:
    return "://" in text[:16] or text.startswith(("www.", "youtu.be/"))


def normalise_url(url: str) -> str:
    """Canonical form for uids: lower-case scheme and host, no fragment, no default port; YouTube ids canonical."""
    if url.startswith(("www.", "youtu.be/")):
        url = "https://" + url
    p = urlsplit(url.strip())
    scheme, host = p.scheme.lower(), (p.hostname or "").lower()
    port = p.port
    netloc = host if port is None or (scheme, port) in (("http", 80), ("https", 443)) else f"{host}:{port}"
    yt_id = None
    if host in ("youtu.be", "www.youtu.be"):
        yt_id = p.path.strip("/").split("/")[0]
    elif host.endswith("youtube.com"):
        if p.path == "/watch":
            yt_id = (parse_qs(p.query).get("v") or [None])[0]
        elif p.path.startswith(("/shorts/", "/embed/", "/live/")):
            yt_id = p.path.split("/")[2]
    if yt_id:
        return f"https://www.youtube.com/watch?v={yt_id}"
    return urlunsplit((scheme, netloc, p.path or "/", p.query, ""))


def uid_for(source: str) -> str:
    return hashlib.sha1(source.encode()).hexdigest()[:16]


def make_source(text: str, base: Path | None = None) -> Source:
    text = text.strip()
    if _looks_like_url(text):
        scheme = text.split("://", 1)[0].lower() if "://" in text else "https"
        if scheme == "file":
            return make_source(urlsplit(text).path)
        if scheme not in ACCEPTED_SCHEMES:
            norm = text
            return Source(
                uid_for(norm),
                norm,
                "refused",
                f"unsupported URL scheme '{scheme}://': camless accepts http(s) URLs "
                f"and local paths; download it yourself and pass the file",
            )
        norm = normalise_url(text)
        return Source(uid_for(norm), norm, "url")
    p = Path(text).expanduser()
    if not p.is_absolute() and base is not None:
        p = base / p
    p = p.resolve()
    return Source(uid_for("file://" + str(p)), str(p), "file")


def _read_list(path: Path) -> list[str]:
    if path.suffix.lower() == ".csv":
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            cols = {c.lower().strip(): c for c in (reader.fieldnames or [])}
            if "url" not in cols:
                raise DataError(
                    f"{path} has no 'url' column (columns: {', '.join(reader.fieldnames or []) or 'none'}); "
                    f"add a header line with a url column"
                )
            return [r[cols["url"]] for r in reader if (r.get(cols["url"]) or "").strip()]
    lines = []
    for line in path.read_text(errors="replace").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            lines.append(line)
    return lines


def expand_sources(args: list[str]) -> list[Source]:
    """CLI SOURCES -> unique sources in order of first appearance. Raises DataError for an unusable argument."""
    out: list[Source] = []
    for a in args:
        if _looks_like_url(a):
            out.append(make_source(a))
            continue
        p = Path(a).expanduser()
        if p.is_dir():
            vids = sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in VIDEO_EXTENSIONS)
            if not vids:
                raise DataError(
                    f"folder {p} holds no video files ({', '.join(sorted(VIDEO_EXTENSIONS))}); point at the videos"
                )
            out += [make_source(str(v)) for v in vids]
        elif p.suffix.lower() in (".txt", ".csv", ".list"):
            if not p.is_file():
                raise DataError(f"source list {p} does not exist; check the path")
            out += [make_source(line, base=p.parent) for line in _read_list(p)]
        elif p.is_file():
            out.append(make_source(str(p)))
        else:
            raise DataError(f"source {a} is neither an existing file or folder nor an http(s) URL; check the path")
    seen: set[str] = set()
    unique = []
    for s in out:
        if s.uid not in seen:
            seen.add(s.uid)
            unique.append(s)
    if not unique:
        raise DataError(
            f"no sources in {' '.join(args)}: the list is empty (only blank or # comment lines); add URLs or paths"
        )
    return unique
