"""The demo's configuration over seeds, with each camera mode (issue 23): `--camera video` (the street's
self-calibration from ingest), `--camera given` (the true K) and `--camera net` (the paper's camera net).

    python benchmarks/camera_modes.py [--seeds 0,1,2,3,4] [--modes video,given,net] [--steps 500] [--frames 200] [--val-frames 40]
        [--street k1=-0.25,fx_norm=0.9] [--out bench_modes]

A mode may end in +pinhole (`--lens pinhole`: frames as stored, the lens's k1 ignored). --street sets SynthConfig fields
of both streets (e.g. a lens that bends: `--street k1=-0.25,fx_norm=0.9,cx_norm=0.51,cy_norm=0.48 --modes
video,given,given+pinhole`, issue 38's trainer on a lens that bends); the held-out street is then undistorted with the
run's lens before the model sees it (eval.protocols.shard_lens), as the trainer undistorts its training street.

Per seed, the demo's world (`camless demo --seed S`: the training street of seed S rendered at 640x192 and calibrated at
ingest, the held-out street S + 100) is made once and every mode trains on it with the demo's recipe
(demo.demo_train_config: R18/R18, ESPCN, uncertainty, no auto-mask, 192x64, batch 4, 500 steps). Each row: the held-out abs_rel,
the best constant's, their ratio, the K the run used (video: cameras.json; net: the camera net's mean over held-out
pairs) against the truth, seconds. Runs are cached in --out (a rerun resumes or reuses them); writes camera_modes.json.
Bars (issue 23): video <= 0.5x the constant on every seed; video's mean abs_rel within 10 % of given's and <= net's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--modes", default="video,given,net")
    ap.add_argument("--steps", type=int, default=None, help="default: the demo's")
    ap.add_argument("--frames", type=int, default=None, help="frames of the training street; default: the demo's")
    ap.add_argument("--val-frames", type=int, default=None, help="frames of the held-out street; default: the demo's")
    ap.add_argument("--street", default="", help="NAME=VALUE,..: SynthConfig fields of both streets (e.g. k1=-0.25)")
    ap.add_argument("--out", type=Path, default=Path("bench_modes"))
    ap.add_argument("--set", action="append", default=[], help="NAME=VALUE: a training option on top of the demo's")
    ap.add_argument("--table", action="store_true", help="print the table of the last run (--out/camera_modes.json)")
    a = ap.parse_args()

    import numpy as np
    from rich.console import Console
    from rich.table import Table
    from speed import machine_gflops, reference_seconds

    from camless_wild import experiment, run_folder
    from camless_wild.config import set_option
    from camless_wild.demo import DemoOptions, demo_train_config
    from camless_wild.eval.protocols import shards as eval_shards
    from camless_wild.inference import load_model
    from camless_wild.world.synth import SynthConfig

    console = Console(stderr=True)
    saved = json.loads((a.out / "camera_modes.json").read_text()) if a.table else {}
    saved = {"rows": saved, "speed": {}} if isinstance(saved, list) else saved  # files written before the speed
    rows, speed = saved.get("rows", []), saved.get("speed", {})
    if not a.table:
        speed["before"] = machine_gflops()
    for seed in [] if a.table else [int(s) for s in a.seeds.split(",")]:
        sizes = {"steps": a.steps, "frames": a.frames, "val_frames": a.val_frames}
        base = DemoOptions(seed=seed, **{k: v for k, v in sizes.items() if v})
        t0 = time.time()
        street = {k: float(v) for k, _, v in (x.partition("=") for x in a.street.split(",") if x)}
        render = replace(SynthConfig(width=base.shard_width, height=base.shard_height), **street)
        sized = "" if (a.frames, a.val_frames) == (None, None) else f"_{base.frames}_{base.val_frames}"
        sized += "".join(f"_{k}{v:g}" for k, v in street.items())
        world = experiment.make_world(
            a.out / f"world_s{seed}{sized}",  # the demo's worlds keep their plain names (a cache of them is reused)
            replace(render, frames=base.frames, seed=seed),
            replace(render, frames=base.val_frames, seed=seed + 100),
            calibrate=True,
            workers=base.render_workers,
        )
        console.print(f"seed {seed}: world ready in {time.time() - t0:.0f} s")
        for mode in a.modes.split(","):
            camera, _, lens = mode.partition("+")
            o = replace(base, camera=camera)
            tag = "".join(f"_{x}" for x in a.set).replace("/", "")
            run = a.out / f"run_s{seed}_{mode}_{o.steps}{sized}{tag}"
            cfg = demo_train_config(o, world)
            cfg.model.lens = lens or "video"
            for item in a.set:
                name, _, value = item.partition("=")
                set_option(cfg, name, _value(value))
            t0, g0 = time.time(), machine_gflops()
            try:
                experiment.train(cfg, run)
            except Exception as e:  # a mode that cannot train on this world (e.g. its camera undetermined): say so
                console.print(f"seed {seed} {mode}: {type(e).__name__}: {e}")
                rows.append({"seed": seed, "mode": mode, "error": str(e)})
                continue
            seconds, gflops = time.time() - t0, (g0 + machine_gflops()) / 2
            res = eval_shards(load_model(run, "cpu"), [f"{experiment.VAL}={world.val}"])["datasets"][experiment.VAL]
            cams = run_folder.load_cameras(run)
            k1 = None
            if cams is not None:
                k = cams.videos[0].K_norm
                how = cams.videos[0].found_by
                k1 = cams.videos[0].k1
            else:
                k = [res["intrinsics"][x]["mean"] for x in ("fx", "fy", "cx", "cy")]
                how = "camera net, mean over held-out pairs"
            row = {
                "seed": seed,
                "mode": mode,
                "abs_rel": res["abs_rel"],
                "constant": world.constant_abs_rel,
                "ratio": res["abs_rel"] / world.constant_abs_rel,
                "K": list(k),
                "truth": list(world.truth),
                "fx_pct": 100 * (k[0] / world.truth[0] - 1),
                "fy_pct": 100 * (k[1] / world.truth[1] - 1),
                "K_from": how,
                "k1": k1,
                "truth_k1": render.k1,
                "seconds": seconds,
                "gflops": gflops,
                "reference_seconds": reference_seconds(seconds, gflops),
            }
            rows.append(row)
            console.print(
                f"seed {seed} {mode}: abs_rel {row['abs_rel']:.4f} ({row['ratio']:.2f}x constant), "
                f"fx {row['fx_pct']:+.2f} %"
            )
    a.out.mkdir(parents=True, exist_ok=True)
    if not a.table:
        speed["after"] = machine_gflops()
        (a.out / "camera_modes.json").write_text(json.dumps({"rows": rows, "speed": speed}, indent=2) + "\n")

    t = Table(
        title=f"camera modes over seeds: the demo's configuration ({a.out}); machine "
        + (f"{speed['before']:.0f} GF/s before, {speed['after']:.0f} after" if speed else "speed not read by this run")
        + " (reference 300)"
    )
    cols = ("seed", "mode", "abs_rel", "constant", "x constant", "fx/W err", "fy/H err", "k1", "truth k1", "K from")
    for c in (*cols, "train s", "GF/s", "ref. s"):
        t.add_column(c)
    for r in rows:
        if "error" in r:
            t.add_row(str(r["seed"]), r["mode"], "error", "", "", "", "", "", "", r["error"][:60], "", "", "")
            continue
        t.add_row(
            str(r["seed"]),
            r["mode"],
            f"{r['abs_rel']:.4f}",
            f"{r['constant']:.4f}",
            f"{r['ratio']:.2f}",
            f"{r['fx_pct']:+.2f} %",
            f"{r['fy_pct']:+.2f} %",
            "-" if r.get("k1") is None else f"{r['k1']:+.3f}",
            f"{r.get('truth_k1', 0.0):+.3f}",
            r["K_from"],
            f"{r['seconds']:.0f}",
            "-" if "gflops" not in r else f"{r['gflops']:.0f}",
            "-" if "gflops" not in r else f"{r['reference_seconds']:.0f}",
        )
    Console(width=200).print(t)
    ok = [r for r in rows if "error" not in r]
    mean = {m: np.mean([r["abs_rel"] for r in ok if r["mode"] == m]) for m in {r["mode"] for r in ok}}
    Console().print("mean abs_rel: " + ", ".join(f"{m} {v:.4f}" for m, v in sorted(mean.items())))
    video = [r for r in rows if r["mode"] == "video"]
    bars = []
    if video:
        bars.append(
            ("video <= 0.5x constant on every seed", all("error" not in r and r["ratio"] <= 0.5 for r in video))
        )
    if "video" in mean and "given" in mean:
        bars.append(("video within 10 % of given (mean)", mean["video"] <= 1.1 * mean["given"]))
    if "video" in mean and "net" in mean:
        bars.append(("video no worse than net (mean)", mean["video"] <= mean["net"]))
    for name, passed in bars:
        Console().print(f"{'PASS' if passed else 'FAIL'}: {name}")
    return 0


def _value(text: str):
    """'10' -> 10, '2e-4' -> 0.0002, 'true' -> True, else the text."""
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


if __name__ == "__main__":
    sys.exit(main())
