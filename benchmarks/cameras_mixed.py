"""Several cameras in one run (issue 23): three turning streets with cameras fx/W 0.55, 0.70, 0.90 (principal points
off the centre) and one street that does not turn, ingested into one dataset (self-calibrated at ingest) and mixed in
one `camless train`; the same data with `--camera net` (the paper's camera) beside it, and with --modes refine, `--camera
video --refine-focal` (each video's focal length refined photometrically from its self-calibration or the pooled one).

    python benchmarks/cameras_mixed.py [--modes video,net,refine] [--steps 1000] [--frames 200] [--val-frames 40]
        [--out bench_mixed]

Each camera also has a held-out street (seed + 100, --val-frames frames) evaluated on its own. The table: per video the K the
run used against the truth and how it was found (video) or the camera net's mean over that camera's held-out pairs
(net); per held-out street abs_rel against its best constant. Bars: every determined video's K within 3 %, the straight
street on the pooled f/W (stated in cameras.json), every held-out abs_rel <= 0.5x its constant. Cached in --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

CAMERAS = {
    "fx0.55": dict(seed=701, fx_norm=0.55, cx_norm=0.52, cy_norm=0.48),
    "fx0.70": dict(seed=702, fx_norm=0.70, cx_norm=0.48, cy_norm=0.51),
    "fx0.90": dict(seed=703, fx_norm=0.90, cx_norm=0.50, cy_norm=0.53),
    "straight": dict(
        seed=704, fx_norm=0.80, cx_norm=0.50, cy_norm=0.50, yaw_amplitude=0.0, pitch_amplitude=0.0, roll_amplitude=0.0
    ),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modes", default="video,net")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--val-frames", type=int, default=40, help="frames of each held-out street")
    ap.add_argument("--out", type=Path, default=Path("bench_mixed"))
    a = ap.parse_args()

    from rich.console import Console
    from rich.table import Table
    from speed import Reading, reference_seconds

    from camless_wild import experiment, run_folder
    from camless_wild.config import configure
    from camless_wild.data.ingest import IngestOptions, ingest
    from camless_wild.data.shards import ShardReader, list_shards
    from camless_wild.data.sources import expand_sources
    from camless_wild.demo import DemoOptions
    from camless_wild.eval.protocols import shards as eval_shards
    from camless_wild.inference import load_model
    from camless_wild.world.synth import SynthConfig, write_synthetic

    console = Console(stderr=True)
    out = a.out
    speed = Reading()
    t0 = time.time()
    base = SynthConfig(width=640, height=192)
    videos = out / "videos"
    for name, kw in CAMERAS.items():  # rendered in render_workers(cfg) processes: 2 at 200 frames, 1 for a few
        if not (videos / "train" / f"{name}.mp4").exists():
            write_synthetic(videos / "train", replace(base, frames=a.frames, **kw), name)
        if name != "straight" and not (videos / "val" / name / f"{name}.mp4").exists():
            val = {**kw, "seed": kw["seed"] + 100}
            write_synthetic(videos / "val" / name, replace(base, frames=a.val_frames, **val), name)
    if not (out / "data" / "wild" / "stats.json").exists():
        ingest(expand_sources([str(videos / "train")]), out / "data" / "wild", IngestOptions())
    constants = {}
    for name in CAMERAS:
        if name == "straight":
            continue
        folder = out / "data" / f"val_{name}"
        if not (folder / "stats.json").exists():
            ingest(expand_sources([str(videos / "val" / name)]), folder, IngestOptions(calibrate=False))
        with ShardReader(list_shards(folder)[0]) as r:
            constants[name] = experiment.best_constant(list(r.array("depth")))
    wall = time.time() - t0
    console.print(
        f"data ready in {wall:.0f} s ({reference_seconds(wall, speed.before):.0f} s at the reference speed, at {speed.before:.0f} GF/s)"
    )
    truth = {}
    for s in list_shards(out / "data" / "wild"):
        with ShardReader(s) as r:
            truth[Path(r.attrs["source"]).stem] = r.intrinsics

    demo = DemoOptions()
    results = {}
    for mode in a.modes.split(","):
        run = out / f"run_{mode}_{a.steps}"
        cfg = configure(
            data=[f"wild={out / 'data' / 'wild'}"],
            mix="wild",
            pretrained="none",
            width=demo.width,
            height=demo.height,
            batch_size=demo.batch_size,
            encoder=demo.encoder,
            pose_encoder=demo.pose_encoder,
            lr=demo.lr,
            automask=demo.automask,
            steps=a.steps,
            workers=demo.workers,
            lr_step_epochs=10**9,
            save_every=10**9,
            image_every=0,
            keep_checkpoints=1,
            camera="video" if mode == "refine" else mode,
            refine_focal=mode == "refine",
            **({"camera_model": demo.camera_model, "principal_point": demo.principal_point} if mode == "net" else {}),
        )
        t1 = time.time()
        experiment.train(cfg, run)
        loaded = load_model(run, "cpu")
        ev = eval_shards(loaded, [f"{n}={out / 'data' / f'val_{n}'}" for n in constants])["datasets"]
        cams = run_folder.load_cameras(run)
        results[mode] = {"seconds": time.time() - t1, "eval": ev, "cameras": None if cams is None else cams.to_dict()}
    (out / "cameras_mixed.json").write_text(json.dumps(results, indent=2, default=float) + "\n")

    t = Table(title=f"several cameras in one run: 4 streets, {a.steps} steps at 192x64 ({out}); {speed.title()}")
    for c in (
        "mode",
        "camera",
        "truth f/W",
        "K used / learned f/W",
        "error",
        "found by",
        "held-out abs_rel",
        "constant",
        "x",
    ):
        t.add_column(c)
    bars = []
    for mode, res in results.items():
        by = {}
        if res["cameras"]:
            for v in res["cameras"]["videos"]:
                by[Path(v["source_video"]).stem] = v
        for name in CAMERAS:
            tr = truth[name][0]
            if mode != "net":
                v = by[name]
                f, how = v["K_norm"][0], f"{v['found_by']} ({v['status']}{', ' + v['reason'] if v['reason'] else ''})"
                if v.get("refined_scale") is not None:
                    how += f", refined x{v['refined_scale']:.4f}"
                if v["found_by"] == "self-calibration":
                    bars.append((f"{mode} {name}: K within 3 %", abs(f / tr - 1) <= 0.03))
                if name == "straight":
                    bars.append((f"{mode} straight on the pooled f/W", v["found_by"] == "pooled"))
            else:
                f = res["eval"][name]["intrinsics"]["fx"]["mean"] if name in res["eval"] else float("nan")
                how = "camera net, held-out pairs"
            e = res["eval"].get(name)
            ratio = e["abs_rel"] / constants[name] if e else float("nan")
            if e:
                bars.append((f"{mode} {name}: held-out <= 0.5x constant", ratio <= 0.5))
            t.add_row(
                mode,
                name,
                f"{tr:.4f}",
                f"{f:.4f}",
                f"{100 * (f / tr - 1):+.2f} %",
                how,
                f"{e['abs_rel']:.4f}" if e else "-",
                f"{constants[name]:.4f}" if e else "-",
                f"{ratio:.2f}" if e else "-",
            )
    Console().print(t)
    for mode, res in results.items():  # a run found trained in --out takes only its evaluation here
        Console().print(
            f"{mode}: {res['seconds']:.0f} s wall, {speed.ref(res['seconds']):.0f} s at the reference speed"
        )
    for name, passed in bars:
        Console().print(f"{'PASS' if passed else 'FAIL'}: {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
