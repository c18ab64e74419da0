"""`camless calibrate` on cameras a run has never seen: the camera net's K and the test-time fit (--fit) against the truth.

    python benchmarks/calibrate.py [--run RUN] [--size 640x192] [--frames 80] [--cameras 0.55,0.48,0.53:0.70,0.52,0.46:0.90,0.50,0.50]
        [--street 500] [--out bench_calibrate]

Renders one held-out street per camera (fx/W, cx/W, cy/H; square pixels) as H.264 through PyAV, then runs the calibrate
path on each video: with --run, the camera net's mean K over frame pairs and the fit; without, the fit alone.
Prints a table with the relative fx error of each; writes calibrate.json into --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, default=None)
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--cameras", default="0.55,0.48,0.53:0.70,0.52,0.46:0.90,0.50,0.50")
    ap.add_argument("--street", type=int, default=500, help="seed of the first street (one street per camera: +1 each)")
    ap.add_argument("--out", type=Path, default=Path("bench_calibrate"))
    a = ap.parse_args()

    from rich.console import Console
    from rich.table import Table

    from camless_wild import experiment
    from camless_wild.data.frames import CropPlan
    from camless_wild.data.synth import write_synthetic
    from camless_wild.data.video import DecodeStats, iter_subsampled, probe
    from camless_wild.selfcalib import self_calibrate

    w, h = (int(v) for v in a.size.split("x"))
    loaded = None
    if a.run is not None:
        from camless_wild.inference import load_model

        loaded = load_model(a.run, "cpu")
    rows = []
    for i, spec in enumerate(a.cameras.split(":")):
        fx, cx, cy = (float(v) for v in spec.split(","))
        cfg = experiment.camera(a.street + i, fx, cx, cy, width=w, height=h, frames=a.frames)
        video = a.out / f"street{a.street + i}_fx{fx:g}_{w}x{h}_{a.frames}.mp4"
        if not video.exists():
            write_synthetic(a.out, cfg, video.stem)
        t0 = time.time()
        row = {"video": str(video), "truth": list(cfg.K_norm)}
        if loaded is not None:
            from camless_wild.calibrate import calibrate_video

            res = calibrate_video(loaded, video, fit=True, reference=cfg.K_norm)
            row["net_fx"] = res["normalized"]["fx"]["mean"]
            row["net_fx_std"] = res["normalized"]["fx"]["std"]
            fit = res["fit"]
        else:
            info = probe(video)
            plan = CropPlan(info.width, info.height, info.width, info.height, 0, 0, info.width, info.height)
            frames = [bgr[..., ::-1].copy() for _, _, bgr in iter_subsampled(video, 10.0, plan, DecodeStats())]
            fit = self_calibrate(frames)
        row["fit_fx"], row["fit_fx_std"], row["fit_windows"] = fit["f_norm"], fit.get("f_norm_std"), fit["windows"]
        row["seconds"] = time.time() - t0
        rows.append(row)
        Console().print(
            f"fx/W {fx}: fit {row['fit_fx']:.4f}"
            + (f", camera net {row['net_fx']:.4f}" if loaded else "")
            + f" [{row['seconds']:.0f} s]"
        )
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "calibrate.json").write_text(json.dumps(rows, indent=2))
    t = Table(
        title=f"calibrate on unseen cameras: {a.size}, {a.frames} frames at 10 fps, streets {a.street}..; run {a.run or '-'}"
    )
    for c in ("truth fx/W", "cx/W", "cy/H", "camera net fx/W", "error", "fit fx/W (± windows)", "error", "s"):
        t.add_column(c)
    for r in rows:
        tr = r["truth"]
        net = (
            (f"{r['net_fx']:.4f} ± {r['net_fx_std']:.4f}", f"{100 * (r['net_fx'] / tr[0] - 1):+.1f} %")
            if "net_fx" in r
            else ("-", "-")
        )
        t.add_row(
            f"{tr[0]:.3f}",
            f"{tr[2]:.2f}",
            f"{tr[3]:.2f}",
            *net,
            f"{r['fit_fx']:.4f} ± {r['fit_fx_std'] or 0:.4f}",
            f"{100 * (r['fit_fx'] / tr[0] - 1):+.1f} %",
            f"{r['seconds']:.0f}",
        )
    Console().print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
