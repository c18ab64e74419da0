"""Downloads through the yt-dlp Python API: one single-file format, retries with backoff, errors mapped to statuses;
and `fetch`, the reader stage of ingest (a URL downloaded into the output folder, a file checked)."""

from __future__ import annotations

import re
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from camless_wild.data.sources import Source
from camless_wild.errors import SourceError

RAW_DIR = "raw"  # an ingest output folder's downloads

FORMAT = "bv*[height<=?{h}][vcodec^=?avc1]/bv*[height<=?{h}]/b[height<=?{h}]/b"


@dataclass(frozen=True)
class DownloadOptions:
    max_height: int = 720
    retries: int = 3  # attempts for transient network errors, with exponential backoff
    backoff_s: float = 2.0
    sleep_s: float = 0.0  # polite pause between requests to the same site
    rate_limit: str | None = None  # e.g. "2M" bytes/s
    cookies: str | None = None  # Netscape cookies file, for sites with bot checks
    socket_timeout_s: float = 30.0


class _Log:
    def __init__(self):
        self.messages: list[str] = []

    def debug(self, msg: str) -> None:
        pass

    def info(self, msg: str) -> None:
        pass

    def warning(self, msg: str) -> None:
        self.messages.append(msg)

    def error(self, msg: str) -> None:
        self.messages.append(msg)


def js_runtimes() -> dict[str, dict]:
    """JavaScript runtimes yt-dlp can use for YouTube's challenges: deno, bun, or node >= 20, when on PATH."""
    found: dict[str, dict] = {}
    for name in ("deno", "bun"):
        if path := shutil.which(name):
            found[name] = {"path": path}
    if path := shutil.which("node"):
        try:
            v = subprocess.run([path, "--version"], capture_output=True, text=True, timeout=10).stdout.strip()
            if int(v.lstrip("v").split(".")[0]) >= 20:
                found["node"] = {"path": path}
        except (OSError, ValueError, subprocess.SubprocessError):
            pass
    return found


def classify(message: str, http_status: int | None) -> tuple[str, str, bool]:
    """yt-dlp error text -> (status, advice, transient)."""
    m = message
    if http_status == 429 or re.search(r"\b429\b|Too Many Requests", m):
        return (
            "rate_limited",
            "the site is rate-limiting this machine (HTTP 429): wait, then rerun with --retry-failed and a --sleep",
            False,
        )
    if re.search(r"Sign in to confirm|not a bot|confirm your age|cookies", m, re.I):
        return (
            "rate_limited",
            "the site asks for a sign-in or bot check: export your browser cookies and pass --cookies FILE, then --retry-failed",
            False,
        )
    if re.search(r"JavaScript runtime|js_runtimes|n challenge|nsig|signature extraction", m, re.I):
        return (
            "download_failed",
            "yt-dlp needs a JavaScript runtime for this site: install deno, or node >= 20, then rerun with --retry-failed",
            False,
        )
    if http_status in (401, 403, 404, 410) or re.search(
        r"HTTP Error (401|403|404|410)|Video unavailable|Private video|has been removed|is not available|"
        r"not available in your country|members-only|account .* terminated|Unsupported URL|no video formats",
        m,
        re.I,
    ):
        return (
            "unavailable",
            "the video is not available at this URL (removed, private, blocked or not a video page): remove it from the list",
            False,
        )
    if re.search(r"Did not get any data blocks|downloaded file is empty", m, re.I):
        return "invalid_video", "the server sent an empty file: check the URL", False
    if re.search(r"Requested format is not available", m, re.I):
        return (
            "unavailable",
            "no single-file video format is offered (camless cannot merge separate audio/video without ffmpeg)",
            False,
        )
    return "download_failed", "the download failed (network or site error): rerun with --retry-failed", True


def find_download(raw_dir: Path, uid: str) -> Path | None:
    """A completed earlier download of this uid (not a .part or .ytdl leftover)."""
    for p in sorted(raw_dir.glob(f"{uid}.*")):
        if (
            p.suffix not in (".part", ".ytdl", ".tmp")
            and not p.name.endswith((".part", ".ytdl"))
            and ".part-Frag" not in p.name
        ):
            return p
    return None


def download(url: str, uid: str, raw_dir: Path, options: DownloadOptions = DownloadOptions()) -> Path:
    """Download one URL to raw_dir/<uid>.<ext>; raises SourceError with a manifest status."""
    import yt_dlp  # lazy: spares importing yt_dlp
    from yt_dlp.networking.exceptions import HTTPError  # lazy: spares importing yt_dlp

    raw_dir.mkdir(parents=True, exist_ok=True)
    if (done := find_download(raw_dir, uid)) is not None and done.stat().st_size > 0:
        return done
    opts = {
        "format": FORMAT.format(h=options.max_height),
        "outtmpl": {"default": str(raw_dir / f"{uid}.%(ext)s")},
        "noplaylist": True,
        "quiet": True,
        "no_warnings": True,
        "noprogress": True,
        "logger": None,
        "retries": 2,
        "fragment_retries": 2,
        "extractor_retries": 1,
        "socket_timeout": options.socket_timeout_s,
        "overwrites": True,
        "continuedl": True,
        "cachedir": False,
        "js_runtimes": js_runtimes() or {"deno": {}},
    }
    if options.sleep_s:
        opts["sleep_interval_requests"] = options.sleep_s
        opts["sleep_interval"] = options.sleep_s
    if options.rate_limit:
        from yt_dlp.utils import parse_bytes  # lazy: spares importing yt_dlp

        opts["ratelimit"] = parse_bytes(options.rate_limit)
    if options.cookies:
        opts["cookiefile"] = options.cookies
    last = ""
    for attempt in range(max(1, options.retries)):
        log = _Log()
        opts["logger"] = log
        try:
            with yt_dlp.YoutubeDL(opts) as ydl:
                info = ydl.extract_info(url, download=True)
            if info is None:
                raise SourceError("unavailable", f"{url}: yt-dlp found no video; remove it from the list")
            if info.get("_type") == "playlist":
                raise SourceError("unavailable", f"{url} is a playlist; list its videos one per line")
            reqs = info.get("requested_downloads") or [{}]
            path = Path(reqs[0].get("filepath") or reqs[0].get("_filename") or "")
            if not path.is_file():
                path = find_download(raw_dir, uid) or path
            if not path.is_file():
                raise SourceError(
                    "download_failed", f"{url}: yt-dlp reported success but wrote no file; rerun with --retry-failed"
                )
            return path
        except SourceError:
            raise
        except Exception as e:  # yt_dlp.utils.DownloadError and friends
            cause = getattr(e, "exc_info", None)
            status_code = None
            if cause and isinstance(cause[1], HTTPError):
                status_code = cause[1].status
            text = " ".join([str(e)] + log.messages)
            status, advice, transient = classify(text, status_code)
            first = str(e).replace("ERROR: ", "").splitlines()[0] if str(e) else type(e).__name__
            first = re.sub(r"\s*\(caused by .*\)\s*$", "", first)
            first = re.sub(r"^\[[\w:]+\] [^:]+: (Unable to download (webpage|video data): )?", "", first)
            last = f"{first[:200]}: {advice}"
            if not transient or attempt == options.retries - 1:
                raise SourceError(status, last) from None
            time.sleep(options.backoff_s * 2**attempt)
    raise SourceError("download_failed", last or f"{url}: download failed")


@dataclass
class Fetched:
    """A source's video on this machine (the reader stage): its path, and the download to delete afterwards, if any."""

    path: Path
    name: str  # what messages call it (the file name of the source)
    downloaded: Path | None = None


def fetch(src: Source, out: Path, options: DownloadOptions) -> Fetched:
    """The reader stage of ingest: a URL is downloaded into out/raw, a file is checked; SourceError when neither gives a video file."""
    name = src.source.rsplit("/", 1)[-1]
    if src.kind == "refused":
        raise SourceError("download_failed", src.reason)
    if src.kind == "url":
        path = download(src.source, src.uid, out / RAW_DIR, options)
        return Fetched(path, name, path)
    path = Path(src.source)
    if not path.exists():
        raise SourceError("unavailable", f"{path} does not exist; fix the path in the list or remove it")
    if not path.is_file():
        raise SourceError("invalid_video", f"{path} is not a file")
    return Fetched(path, name)
