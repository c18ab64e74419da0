"""The per-dataset manifest.csv (one row per source) and stats.json."""

from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import asdict, dataclass, field, fields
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
    # the video's self-calibrated camera (selfcalib.py); calib_status "" when not calibrated (--calibrate off)
    calib_status: str = ""  # determined | undetermined
    f_norm: float | None = None  # f / W of the stored frames, determined videos only
    f_norm_spread: float | None = None
    calib_windows: str = ""  # "agreeing/reconstructed" windows
    calib_seconds: float = 0.0
    k1: float | None = None  # the lens's radial coefficient (0 for a pinhole), determined videos only
    calib_by: str = ""  # windows | long reconstruction (determined videos)
    extra: dict[str, str] = field(default_factory=dict)  # the source's other columns in its URL table

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"unknown status {self.status}")

    def set_camera(self, camera: dict | None) -> None:
        """The calibration columns from a camera dict (VideoCamera.as_dict); cleared by None."""
        camera = camera or {}
        self.calib_status = str(camera.get("status", ""))
        self.f_norm, self.f_norm_spread = camera.get("f_norm"), camera.get("f_norm_spread")
        self.calib_windows = f"{camera.get('n_agreeing', 0)}/{camera.get('n_windows', 0)}" if camera else ""
        self.calib_seconds = float(camera.get("seconds", 0.0))
        self.k1 = camera.get("k1") if self.f_norm is not None else None
        self.calib_by = str(camera.get("decided_by", "") or "")


COLUMNS = [f.name for f in fields(ManifestRow) if f.name != "extra"]
_INTS = ("attempts", "n_decoded", "n_kept", "n_segments")


def _float_or_none(v: str) -> float | None:
    return float(v) if v not in ("", None) else None


def read_manifest(path: Path) -> dict[str, ManifestRow]:
    """uid -> row (read with pandas; columns beyond the manifest's own become the row's extra); {} when absent."""
    import pandas as pd  # lazy: spares importing pandas

    if not path.exists():
        return {}
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False)
    except (ValueError, OSError, pd.errors.ParserError):
        return {}  # an unreadable manifest: every source counts as not done (shards are adopted by uid)
    extra_cols = [c for c in df.columns if c not in COLUMNS]
    rows = {}
    for r in df.to_dict("records"):
        try:
            rows[r["uid"]] = ManifestRow(
                uid=r["uid"],
                source=r["source"],
                status=r["status"],
                error=r.get("error", "") or "",
                **{k: int(r.get(k) or 0) for k in _INTS},
                shard=r.get("shard", "") or "",
                seconds=float(r.get("seconds") or 0),
                calib_status=r.get("calib_status", "") or "",
                f_norm=_float_or_none(r.get("f_norm", "")),
                f_norm_spread=_float_or_none(r.get("f_norm_spread", "")),
                calib_windows=r.get("calib_windows", "") or "",
                calib_seconds=float(r.get("calib_seconds") or 0),
                k1=_float_or_none(r.get("k1", "")),
                calib_by=r.get("calib_by", "") or "",
                extra={c: r[c] for c in extra_cols if r.get(c, "") != ""},
            )
        except (KeyError, ValueError):
            continue  # a damaged row is treated as not done
    return rows


def write_manifest(path: Path, rows: list[ManifestRow]) -> None:
    extra_cols = list(dict.fromkeys(k for r in rows for k in r.extra if k not in COLUMNS))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS + extra_cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        d = {k: v for k, v in asdict(r).items() if k != "extra"}
        d["seconds"] = f"{r.seconds:.3f}"
        d["calib_seconds"] = f"{r.calib_seconds:.3f}" if r.calib_status else ""
        for k in ("f_norm", "f_norm_spread", "k1"):
            d[k] = "" if d[k] is None else f"{d[k]:.6f}"
        w.writerow({**d, **{k: r.extra.get(k, "") for k in extra_cols}})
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
