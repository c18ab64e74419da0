"""Resume for dataset folders (ingest and kitti prepare): what is done, what is left, and the manifest kept on disk.

An item is anything with `uid` and `source` (a `sources.Source`, a KITTI drive job) and optionally `shard_name` (the
shard's file stem; default: the uid). A shard counts as done when the manifest says ok and the shard is valid, or when
a valid shard of that uid exists without a row (a run killed between the shard's rename and its row).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

from camless_wild.data.manifest import ManifestRow, read_manifest, write_manifest
from camless_wild.data.shards import SHARD_DIR, VIDEO_CAMERA, ShardReader


class Item(Protocol):
    uid: str
    source: str


def shard_name(item: Item) -> str:
    return getattr(item, "shard_name", None) or item.uid


def shard_path(out: Path, item: Item) -> Path:
    return Path(out) / SHARD_DIR / f"{shard_name(item)}.h5"


def row_from_shard(item: Item, out: Path, matches: Callable[[dict], bool] | None = None) -> ManifestRow | None:
    """The manifest row of a finished shard, rebuilt from its attributes; None when there is no valid shard of this item."""
    p = shard_path(out, item)
    if not p.exists():
        return None
    with ShardReader(p) as r:
        if not r.valid():
            return None
        a = r.attrs
    if a.get("uid") != item.uid or (matches is not None and not matches(a)):
        return None
    row = ManifestRow(
        uid=item.uid,
        source=item.source,
        status="ok",
        error=a.get("note", "") or "",
        attempts=1,
        n_decoded=int(a.get("n_decoded", a["n_frames"])),
        n_kept=int(a["n_frames"]),
        n_segments=int(a["n_segments"]),
        shard=str(Path(SHARD_DIR) / p.name),
        seconds=float(a.get("seconds", 0.0)),
    )
    camera = a.get(VIDEO_CAMERA)
    row.set_camera(camera if isinstance(camera, dict) else None)
    return row


@dataclass
class Resume:
    """What a run has to do: the items left, and the rows kept as they are (uid -> row, also of items not in this run)."""

    todo: list = field(default_factory=list)
    done: dict[str, ManifestRow] = field(default_factory=dict)
    skipped_ok: int = 0
    skipped_failed: int = 0
    adopted: int = 0


def scan(
    items: list[Item],
    out: Path,
    retry_failed: bool = False,
    force: bool = False,
    matches: Callable[[dict], bool] | None = None,
) -> Resume:
    """ok rows with a valid (and, given `matches(attrs)`, matching) shard are kept, failed rows too unless retry_failed;
    force redoes everything."""
    out = Path(out)
    old = read_manifest(out / "manifest.csv")
    res = Resume(done=dict(old))  # rows of sources not in this run stay in the manifest
    for s in items:
        row = old.get(s.uid)
        if force:
            res.done.pop(s.uid, None)
            res.todo.append(s)
            continue
        if row is not None and row.status == "ok" and row.shard:
            with ShardReader(out / row.shard) as r:
                ok = (out / row.shard).exists() and r.valid(row.n_kept) and (matches is None or matches(r.attrs))
            if ok:
                res.skipped_ok += 1
                continue
        if row is not None and row.status != "ok" and not retry_failed:
            res.skipped_failed += 1
            continue
        adopted = row_from_shard(s, out, matches)
        if adopted is not None:
            if row is not None:
                adopted.attempts = row.attempts
            res.done[s.uid] = adopted
            res.adopted += 1
            continue
        res.done.pop(s.uid, None)
        res.todo.append(s)
    return res


def clean_temporaries(out: Path, patterns: tuple[str, ...] = ()) -> int:
    """Remove shard temp files and other temporaries left by a killed run (and files matching `patterns`)."""
    n = 0
    for pattern in (f"{SHARD_DIR}/*.h5.tmp", "*.tmp", "*.tmp.*") + tuple(patterns):
        for p in Path(out).glob(pattern):
            p.unlink(missing_ok=True)
            n += 1
    return n


class Recorder:
    """Keeps the manifest on disk in item order after every finished item; a retried item's attempts count up."""

    def __init__(self, out: Path, items: list[Item], resume: Resume):
        self.out = Path(out)
        self.order = [s.uid for s in items]
        self.extra = {s.uid: dict(getattr(s, "extra", ())) for s in items}  # URL-table columns travel with the row
        self.rows = dict(resume.done)
        self.previous = read_manifest(self.out / "manifest.csv")

    def record(self, row: ManifestRow) -> None:
        prev = self.previous.get(row.uid)
        if prev is not None:
            row = replace(row, attempts=prev.attempts + 1)
        if self.extra.get(row.uid):
            row = replace(row, extra=self.extra[row.uid])
        self.rows[row.uid] = row
        self.flush()

    def ordered(self) -> list[ManifestRow]:
        first = [self.rows[u] for u in self.order if u in self.rows]
        known = set(self.order)
        return first + [r for u, r in self.rows.items() if u not in known]

    def flush(self) -> None:
        write_manifest(self.out / "manifest.csv", self.ordered())
