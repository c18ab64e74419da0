"""The per-dataset manifest.csv (one row per source) and stats.json."""

from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from camless_wild import __version__
from camless_wild.io import write_text_atomic

STATUSES = (
    "ok",
    "download_failed",
    "rate_limited",
    "unavailable",
    "invalid_video",
    "truncated",
    "too_static",
    "too_short",
)


@dataclass
class ManifestRow:
    uid: str
    source: str
    status: str
    error: str = ""
    attempts: int = 0
    n_decoded: int = 0
    n_kept: int = 0
    n_segments: int = 0
    shard: str = ""
    seconds: float = 0.0

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"unknown status {self.status}")


COLUMNS = [f.name for f in fields(ManifestRow)]


def read_manifest(path: Path) -> dict[str, ManifestRow]:
    """uid -> row; empty when the file is absent."""
    if not path.exists():
        return {}
    rows = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            try:
                rows[r["uid"]] = ManifestRow(
                    uid=r["uid"],
                    source=r["source"],
                    status=r["status"],
                    error=r.get("error", "") or "",
                    attempts=int(r.get("attempts") or 0),
                    n_decoded=int(r.get("n_decoded") or 0),
                    n_kept=int(r.get("n_kept") or 0),
                    n_segments=int(r.get("n_segments") or 0),
                    shard=r.get("shard", "") or "",
                    seconds=float(r.get("seconds") or 0),
                )
            except (KeyError, ValueError):
                continue  # a damaged row is treated as not done
    return rows


def write_manifest(path: Path, rows: list[ManifestRow]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        d = asdict(r)
        d["seconds"] = f"{r.seconds:.3f}"
        w.writerow(d)
    write_text_atomic(path, buf.getvalue())


def write_stats(path: Path, rows: list[ManifestRow], options: dict, wall_s: float) -> dict:
    by_status = {s: 0 for s in STATUSES}
    for r in rows:
        by_status[r.status] += 1
    stats = {
        "package_version": __version__,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "n_sources": len(rows),
        "by_status": by_status,
        "n_frames": sum(r.n_kept for r in rows if r.status == "ok"),
        "n_decoded": sum(r.n_decoded for r in rows),
        "n_segments": sum(r.n_segments for r in rows if r.status == "ok"),
        "wall_seconds": round(wall_s, 3),
        "options": options,
    }
    write_text_atomic(path, json.dumps(stats, indent=2) + "\n")
    return stats
