"""Self-calibration on cameras it has never seen: `camless calibrate VIDEO` (selfcalib.py) against the truth, beside COLMAP
run plainly on all frames (the anchor), on synthetic streets and on the real driving clips of ../shared/data/videos.

    python benchmarks/calibrate.py [--out bench_calibrate] [--frames 200] [--only NAME,..] [--no-plain] [--repeat]

Renders (once, cached in --out) the synthetic streets of STREETS at 640x192 with square pixels: five focal lengths with
principal points up to 4 % off the centre, streets that turn gently, normally and strongly, and one that does not turn
at all. Each video goes through the self-calibration exactly as ingest runs it, and through sfm.reconstruct on every
stored frame (COLMAP's largest model; its rotation says how much the reconstruction turns). --repeat calibrates each
video a second time and checks that the answer is the same. Prints one table; writes calibrate.json into --out.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "videos"
# name: SynthConfig fields (square pixels: fy follows fx); seeds are not used by any test or the demo
STREETS = {
    "fx0.45": dict(seed=601, fx_norm=0.45, cx_norm=0.52, cy_norm=0.47),
    "fx0.55": dict(seed=602, fx_norm=0.55, cx_norm=0.48, cy_norm=0.53),
    "fx0.70": dict(seed=603, fx_norm=0.70, cx_norm=0.54, cy_norm=0.50),
    "fx0.90": dict(seed=604, fx_norm=0.90, cx_norm=0.50, cy_norm=0.46),
    "fx1.10": dict(seed=605, fx_norm=1.10, cx_norm=0.47, cy_norm=0.52),
    "gentle": dict(
        seed=606,
        fx_norm=0.62,
        cx_norm=0.51,
        cy_norm=0.49,
        yaw_amplitude=0.05,
        pitch_amplitude=0.01,
        roll_amplitude=0.008,
    ),
    "strong": dict(
        seed=607,
        fx_norm=0.80,
        cx_norm=0.46,
        cy_norm=0.54,
        yaw_amplitude=0.22,
        pitch_amplitude=0.03,
        roll_amplitude=0.025,
    ),
    "straight": dict(
        seed=608, fx_norm=0.60, cx_norm=0.50, cy_norm=0.50, yaw_amplitude=0.0, pitch_amplitude=0.0, roll_amplitude=0.0
    ),
}
CLIPS = {
    "solidWhiteRight": "udacity_lanelines_solidWhiteRight.mp4",
    "vehicle_test": "udacity_vehicle_detection_test_video.mp4",
}


def videos(out: Path, frames: int, only: set[str] | None) -> list[tuple[str, Path, float | None, dict]]:
    from camless_wild.data.synth import SynthConfig, write_synthetic

    rows = []
    for name, kw in STREETS.items():
        if only and name not in only:
            continue
        cfg = replace(SynthConfig(), width=640, height=192, frames=frames, **kw)
        video = out / f"{name}_{frames}.mp4"
        if not video.exists():
            t0 = time.time()
            write_synthetic(out, cfg, video.stem)
            print(f"rendered {video.name} in {time.time() - t0:.0f} s", flush=True)
        rows.append((name, video, cfg.fx_norm, kw))
    for name, file in CLIPS.items():
        if only and name not in only:
            continue
        if not (REAL / file).exists():
            print(
                f"{name}: {REAL / file} not found, skipped (the real clips live in ../shared/data/videos)", flush=True
            )
            continue
        rows.append((name, REAL / file, None, {}))
    return rows


def plain_colmap(video: Path) -> dict:
    """COLMAP on every frame ingest would store (the same decode, resize and crop), its largest model."""
    import tempfile

    from camless_wild import sfm
    from camless_wild.data.ingest import IngestOptions, make_shard
    from camless_wild.data.shards import ShardReader
    from camless_wild.data.sources import expand_sources

    with tempfile.TemporaryDirectory() as tmp:
        row = make_shard(expand_sources([str(video)])[0], tmp, IngestOptions())
        if row.status != "ok":
            return {"f_norm": None, "registered": 0, "frames": 0, "note": row.status}
        with ShardReader(Path(tmp) / row.shard) as r:
            jpegs = [r.jpeg(i) for i in range(r.n_frames)]
            size = r.size
    rec = sfm.reconstruct(jpegs, size, threads=os.cpu_count() or 1, plain=True)
    return {
        "f_norm": None if rec.f_px is None else rec.f_px / size[0],
        "registered": rec.n_registered,
        "frames": len(jpegs),
        "models": rec.n_models,
        "rotation_deg": rec.rotation_deg,
        "seconds": rec.seconds,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("bench_calibrate"))
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--only", default="", help="comma-separated names of STREETS / CLIPS")
    ap.add_argument("--no-plain", action="store_true", help="skip the plain COLMAP anchor")
    ap.add_argument("--repeat", action="store_true", help="calibrate each video twice (same answer?)")
    ap.add_argument("--table", action="store_true", help="print the table of the last run (--out/calibrate.json)")
    a = ap.parse_args()

    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from camless_wild.calibrate import self_calibrate_video

    a.out.mkdir(parents=True, exist_ok=True)
    only = set(a.only.split(",")) if a.only else None
    results = json.loads((a.out / "calibrate.json").read_text()) if a.table else []
    for name, video, truth, kw in [] if a.table else videos(a.out, a.frames, only):
        res = self_calibrate_video(video)
        row = {"name": name, "video": str(video), "truth": truth, "spec": kw, "camless": res}
        if a.repeat:
            again = self_calibrate_video(video)
            row["same_twice"] = again["f_norm"] == res["f_norm"] and again["status"] == res["status"]
        if not a.no_plain:
            row["plain"] = plain_colmap(video)
        results.append(row)
        err = "-" if truth is None or res["f_norm"] is None else f"{100 * (res['f_norm'] / truth - 1):+.2f} %"
        print(
            f"{name}: {res['status']} f/W {res['f_norm']} ({err}) in {res['seconds']:.1f} s; {res['reason']}",
            flush=True,
        )
        (a.out / "calibrate.json").write_text(json.dumps(results, indent=2, default=str))

    t = Table(
        title=f"self-calibration on unseen cameras, 640x192, {a.frames} synthetic frames at 10 fps (os.cpu_count {os.cpu_count()})"
    )
    for c in (
        "video",
        "truth f/W",
        "cx/W, cy/H",
        "answer",
        "error",
        "spread",
        "status",
        "windows",
        "calib. s",
        "with decode s",
        "twice",
        "plain COLMAP",
        "error",
        "registered",
        "s",
    ):
        t.add_column(c)
    errs = []
    for r in results:
        c, tr, p = r["camless"], r["truth"], r.get("plain")
        e = None if tr is None or c["f_norm"] is None else 100 * (c["f_norm"] / tr - 1)
        if e is not None and r["spec"].get("yaw_amplitude", 1) > 0:
            errs.append(abs(e))
        pe = None if tr is None or not p or p["f_norm"] is None else 100 * (p["f_norm"] / tr - 1)
        t.add_row(
            r["name"],
            "-" if tr is None else f"{tr:.3f}",
            f"{r['spec'].get('cx_norm', '-')}, {r['spec'].get('cy_norm', '-')}",
            "-" if c["f_norm"] is None else f"{c['f_norm']:.4f}",
            "-" if e is None else f"{e:+.2f} %",
            "-" if c["f_norm_spread"] is None else f"{c['f_norm_spread']:.4f}",
            c["status"] + ("" if not c["reason"] else f" ({c['reason'].split(':')[0]})"),
            f"{c['n_agreeing']}/{c['n_windows']}",
            f"{c['calibration_seconds']:.1f}",
            f"{c['seconds']:.1f}",
            {True: "same", False: "DIFFERENT"}.get(r.get("same_twice"), "-"),
            "-" if not p or p["f_norm"] is None else f"{p['f_norm']:.4f}",
            "-" if pe is None else f"{pe:+.2f} %",
            "-" if not p else f"{p['registered']}/{p['frames']} ({p.get('models', 0)} models)",
            "-" if not p or "seconds" not in p else f"{p['seconds']:.0f}",
        )
    Console(width=200).print(t)
    if errs:
        print(
            f"turning synthetic streets: |error| median {np.median(errs):.2f} %, max {max(errs):.2f} % over {len(errs)}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
