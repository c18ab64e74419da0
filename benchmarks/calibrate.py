"""Self-calibration on cameras it has never seen: `camless calibrate VIDEO` (selfcalib.py) against the truth, beside COLMAP
run plainly on all frames (the anchor), on synthetic streets and on real sequences with published calibrations.

    python benchmarks/calibrate.py [--out bench_calibrate] [--frames 200] [--only NAME,..] [--no-plain] [--repeat]

Renders (once, cached in --out) the synthetic streets of STREETS at 640x192 with square pixels: five focal lengths with
principal points up to 4 % off the centre, streets that turn gently, normally and strongly, one that does not turn at
all, two lenses that bend (k1 -0.10 at f/W 0.70, k1 -0.25 at f/W 0.90) and the fx0.70 street with a bonnet and a
burned-in overlay. The real rows are every sequence of benchmarks/data (cameras.json: the truth) and of
../shared/data/videos (truth unknown). Each video goes through the self-calibration exactly as ingest runs it, and
through sfm.reconstruct on every stored frame (COLMAP's largest model). The machine's speed
(../shared/tools/machine_speed.py) is read before and after the run and around each video; `ref. s` is the video's
wall seconds at the reference speed. --repeat calibrates each video a second time, as a user would, in a new process
(`camless calibrate VIDEO --json -`), and checks that the answer is the same. Prints one table and the issue's bars,
each checked on it; writes calibrate.json into --out after each video, and a run started again with the same --out
goes on after the videos it has (--fresh: start over).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from speed import REFERENCE_GFLOPS, machine_gflops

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
    # lenses that bend (barrel, monotone over the whole frame) and the fx0.70 street seen with a bonnet and an overlay
    "k1-0.10": dict(seed=609, fx_norm=0.70, cx_norm=0.50, cy_norm=0.50, k1=-0.10),
    "k1-0.25": dict(seed=610, fx_norm=0.90, cx_norm=0.51, cy_norm=0.48, k1=-0.25),
    "bonnet": dict(seed=603, fx_norm=0.70, cx_norm=0.54, cy_norm=0.50, bonnet=0.15, overlay=True),
}
CLIPS = {  # ../shared/data/videos: real clips whose calibration is not known here
    "solidWhiteRight": "udacity_lanelines_solidWhiteRight.mp4",
    "vehicle_test": "udacity_vehicle_detection_test_video.mp4",
    "static_slides": "video2dataset_test_video_static_slides.mp4",
}
OURS = REPO / "benchmarks" / "data"  # real sequences with published calibrations (SOURCES.md, cameras.json)


def videos(out: Path, frames: int, only: set[str] | None) -> list[dict]:
    """Every video of the table: name, video, truth f/W and k1 (None: unknown), whether it turns, the street's spec."""
    from camless_wild.world.synth import SynthConfig, write_synthetic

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
        turns = max(cfg.yaw_amplitude, cfg.pitch_amplitude, cfg.roll_amplitude) > 0
        rows.append(dict(name=name, video=video, truth=cfg.fx_norm, k1=cfg.k1, turns=turns, spec=kw, kind="synthetic"))
    cams = json.loads((OURS / "cameras.json").read_text()) if (OURS / "cameras.json").exists() else {}
    for file, c in cams.items():
        name = Path(file).stem
        if only and name not in only:
            continue
        spec = {"cx_norm": round(c["cx_norm"], 4), "cy_norm": round(c["cy_norm"], 4), "model": c["model"]}
        rows.append(
            dict(name=name, video=OURS / file, truth=c["fx_norm"], k1=c["k1"], turns=c["turns"], spec=spec, kind="real")
        )
    for name, file in CLIPS.items():
        if only and name not in only:
            continue
        if not (REAL / file).exists():
            print(
                f"{name}: {REAL / file} not found, skipped (the real clips live in ../shared/data/videos)", flush=True
            )
            continue
        rows.append(dict(name=name, video=REAL / file, truth=None, k1=None, turns=None, spec={}, kind="real"))
    return rows


def plain_colmap(video: Path) -> dict:
    """COLMAP on every frame ingest would store (the same decode, resize and crop), its largest model."""
    import tempfile

    from camless_wild.camera import sfm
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


def calibrate_in_a_new_process(video: Path) -> dict:
    """`camless calibrate VIDEO --json -` in a new process: the camera as a user gets it."""
    import subprocess

    camless = Path(sys.executable).with_name("camless")
    out = subprocess.run([str(camless), "calibrate", str(video), "--json", "-"], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"camless calibrate {video} failed: {out.stderr[-500:]}")
    return json.loads(out.stdout)


def error(answer: float | None, truth: float | None) -> float | None:
    return None if answer is None or truth is None else 100 * (answer / truth - 1)


def bars(results: list[dict]) -> list[str]:
    """The issue's bars, each checked on the table: one line each, 'met' or 'NOT met' with the rows that miss it."""
    import numpy as np

    out = []

    def line(what: str, bad: list[str], extra: str = "") -> None:
        out.append(f"{'met    ' if not bad else 'NOT met'} {what}{extra}" + ("" if not bad else ": " + ", ".join(bad)))

    syn = [r for r in results if r["kind"] == "synthetic"]
    turning = [r for r in syn if r["turns"]]
    errs = [error(r["camless"]["f_norm"], r["truth"]) for r in turning]
    bad = [r["name"] for r, e in zip(turning, errs) if r["camless"]["status"] != "determined" or abs(e) > 3]
    ok = [abs(e) for e in errs if e is not None]
    med = float(np.median(ok)) if ok else float("nan")
    line(
        "every turning synthetic street determined within 3 %",
        bad,
        f" (|error| median {med:.2f} %, max {max(ok, default=float('nan')):.2f} % over {len(ok)})",
    )
    line("turning synthetic streets: median |error| <= 1 %", [] if med <= 1 else [f"{med:.2f} %"])
    still = [r for r in results if r["turns"] is False or r["name"] == "static_slides"]
    line(
        "the straight street and every real video without motion undetermined",
        [r["name"] for r in still if r["camless"]["status"] == "determined"],
    )
    bent = [r for r in syn if r["k1"]]
    line(
        "distorted streets: f within 3 %, k1 within 0.03",
        [
            r["name"]
            for r in bent
            if r["camless"]["f_norm"] is None
            or abs(error(r["camless"]["f_norm"], r["truth"])) > 3
            or abs(r["camless"]["k1"] - r["k1"]) > 0.03
        ],
    )
    line(
        "pinhole streets: |k1| <= 0.02",
        [r["name"] for r in syn if not r["k1"] and abs(r["camless"].get("k1") or 0) > 0.02],
    )
    by = {r["name"]: r for r in results}
    if "bonnet" in by and "fx0.70" in by:
        a, b = by["bonnet"]["camless"]["f_norm"], by["fx0.70"]["camless"]["f_norm"]
        line(
            "the bonnet and overlay street: the answer of fx0.70 within 1 %",
            [] if a and b and abs(a / b - 1) <= 0.01 else [f"{a} against {b}"],
        )
    real = [r for r in results if r["kind"] == "real" and r["turns"]]
    line(
        "every real sequence that turns determined within 3 %",
        [
            r["name"]
            for r in real
            if r["camless"]["status"] != "determined" or abs(error(r["camless"]["f_norm"], r["truth"])) > 3
        ],
    )
    far = [
        r["name"]
        for r in results
        if r["truth"] and r["camless"]["status"] == "determined" and abs(error(r["camless"]["f_norm"], r["truth"])) > 5
    ]
    line("no determined answer more than 5 % off", far)
    twice = [r for r in results if "same_twice" in r]
    if twice:
        line("the same answer twice", [r["name"] for r in twice if not r["same_twice"]])
    line(
        "<= 30 s a video at the reference speed",
        [f"{r['name']} {r['reference_seconds']:.0f} s" for r in results if r["reference_seconds"] > 30],
    )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("bench_calibrate"))
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--only", default="", help="comma-separated names of STREETS / clips")
    ap.add_argument("--no-plain", action="store_true", help="skip the plain COLMAP anchor")
    ap.add_argument("--repeat", action="store_true", help="calibrate each video twice (same answer?)")
    ap.add_argument("--table", action="store_true", help="print the table of the last run (--out/calibrate.json)")
    ap.add_argument("--fresh", action="store_true", help="calibrate every video again (not only those not in --out)")
    a = ap.parse_args()

    from rich.console import Console
    from rich.table import Table

    from camless_wild.calibrate import self_calibrate_video

    a.out.mkdir(parents=True, exist_ok=True)
    only = set(a.only.split(",")) if a.only else None
    saved_file = a.out / "calibrate.json"
    saved = json.loads(saved_file.read_text()) if saved_file.exists() and not a.fresh else {}
    results, speed = saved.get("rows", []), saved.get("speed", {})
    if not a.table:
        done = {r["name"] for r in results}
        todo = [v for v in videos(a.out, a.frames, only) if v["name"] not in done]
        speed.setdefault("before", machine_gflops())
        for v in todo:
            g0 = machine_gflops()
            res = self_calibrate_video(v["video"])
            g1 = machine_gflops()
            row = {**v, "video": str(v["video"]), "camless": res, "gflops": (g0 + g1) / 2}
            row["reference_seconds"] = res["seconds"] * row["gflops"] / REFERENCE_GFLOPS
            if a.repeat:
                again = calibrate_in_a_new_process(v["video"])
                row["again"] = again  # all of it (windows, long starts): where a repeat differs, it shows where
                row["same_twice"] = all(again[k] == res[k] for k in ("status", "f_norm", "k1"))
            if not a.no_plain:
                row["plain"] = plain_colmap(v["video"])
            results.append(row)
            e = error(res["f_norm"], v["truth"])
            print(
                f"{v['name']}: {res['status']} f/W {res['f_norm']} ({'-' if e is None else f'{e:+.2f} %'}) k1 {res['k1']} "
                f"in {res['seconds']:.1f} s ({row['reference_seconds']:.1f} s at the reference speed); {res['reason']}",
                flush=True,
            )
            speed["after"] = machine_gflops()
            tmp = saved_file.with_suffix(".json.tmp")
            tmp.write_text(json.dumps({"rows": results, "speed": speed}, indent=2, default=str))
            tmp.replace(saved_file)

    t = Table(
        title=f"self-calibration on unseen cameras, 640x192 ({a.frames} synthetic frames at 10 fps; real clips as ingest "
        f"stores them); machine {speed.get('before', 0):.0f} GF/s before, {speed.get('after', 0):.0f} after (reference "
        f"{REFERENCE_GFLOPS:.0f})"
    )
    cols = (
        "video",
        "truth f/W",
        "truth k1",
        "turns",
        "answer",
        "error",
        "k1",
        "lens",
        "pp",
        "status",
        "by",
        "windows",
        "s",
        "GF/s",
        "ref. s",
        "twice",
        "plain COLMAP",
        "error",
        "registered",
        "s",
    )
    for c in cols:
        t.add_column(c)
    for r in results:
        c, tr, p = r["camless"], r["truth"], r.get("plain")
        e, pe = error(c["f_norm"], tr), error(None if not p else p["f_norm"], tr)
        t.add_row(
            r["name"],
            "-" if tr is None else f"{tr:.4f}",
            "-" if r["k1"] is None else f"{r['k1']:+.3f}",
            {True: "yes", False: "no"}.get(r["turns"], "?"),
            "-" if c["f_norm"] is None else f"{c['f_norm']:.4f}",
            "-" if e is None else f"{e:+.2f} %",
            "-" if c["f_norm"] is None else f"{c['k1']:+.3f}",
            c.get("lens", "-"),
            c.get("principal_point_from", "-") if c["f_norm"] is not None else "-",
            c["status"] + ("" if not c["reason"] else f" ({c['reason'].split(':')[0]})"),
            c.get("decided_by") or "-",
            f"{c['n_agreeing']}/{c['n_windows']}",
            f"{c['seconds']:.1f}",
            f"{r['gflops']:.0f}",
            f"{r['reference_seconds']:.1f}",
            {True: "same", False: "DIFFERENT"}.get(r.get("same_twice"), "-"),
            "-" if not p or p["f_norm"] is None else f"{p['f_norm']:.4f}",
            "-" if pe is None else f"{pe:+.2f} %",
            "-" if not p else f"{p['registered']}/{p['frames']} ({p.get('models', 0)} models)",
            "-" if not p or "seconds" not in p else f"{p['seconds']:.0f}",
        )
    Console(width=260).print(t)
    for line in bars(results):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
