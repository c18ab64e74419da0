"""Ingest sources: URL lists (.txt) and URL tables (.csv, .tsv, .parquet, read with pandas), URLs, video files and
folders of videos, each with a stable uid. A table's other columns travel with each source into manifest.csv."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace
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
    extra: tuple[tuple[str, str], ...] = ()  # the other columns of its row in a URL table, (name, value) in order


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
    if "\0" in text:
        return Source(uid_for(text), text.replace("\0", "\\0"), "refused", "a NUL byte in the path: not a file name")
    p = Path(text).expanduser()
    if not p.is_absolute() and base is not None:
        p = base / p
    p = p.resolve()
    return Source(uid_for("file://" + str(p)), str(p), "file")


TABLES = (".csv", ".tsv", ".parquet")
LISTS = (".txt", ".list")


def read_table(path: Path, url_col: str = "url") -> list[tuple[str, tuple[tuple[str, str], ...]]]:
    """A URL table -> (url, other columns) per row with a url; the url column is found case-insensitively."""
    import pandas as pd  # lazy: spares importing pandas

    suffix = path.suffix.lower()
    try:
        if suffix == ".parquet":
            df = pd.read_parquet(path)
        else:
            df = pd.read_csv(path, sep="\t" if suffix == ".tsv" else ",", dtype=str, keep_default_na=False)
    except ImportError as e:
        raise DataError(
            f"reading {path.name} needs a parquet engine ({e}); pip install pyarrow, or save the table as csv"
        ) from None
    except (ValueError, OSError) as e:
        raise DataError(f"{path} cannot be read as a {suffix[1:]} table ({e})") from None
    cols = {str(c).lower().strip(): c for c in df.columns}
    if url_col.lower() not in cols:
        raise DataError(
            f"{path} has no '{url_col}' column (columns: {', '.join(map(str, df.columns)) or 'none'}); "
            f"add one or name it with --url-col"
        )
    col = cols[url_col.lower()]
    others = [c for c in df.columns if c != col]
    out = []
    for _, r in df.iterrows():
        url = str(r[col]).strip()
        if url and url.lower() != "nan":
            out.append((url, tuple((str(c), "" if r[c] is None else str(r[c])) for c in others)))
    return out


def _read_list(path: Path) -> list[str]:
    lines = []
    for line in path.read_text(errors="replace").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            lines.append(line)
    return lines


def expand_sources(args: list[str], url_col: str = "url") -> list[Source]:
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
        elif p.suffix.lower() in LISTS + TABLES:
            if not p.is_file():
                raise DataError(f"source list {p} does not exist; check the path")
            if p.suffix.lower() in TABLES:
                out += [replace(make_source(u, base=p.parent), extra=extra) for u, extra in read_table(p, url_col)]
            else:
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
