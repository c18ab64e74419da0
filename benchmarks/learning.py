"""Does the full camless model learn depth, pose and K from scratch? On the synthetic world, at a small size.

    python benchmarks/learning.py [--steps 2000] [--size 192x64] [--batch 4] [--out bench_learning]
        [--yaw A --pitch A --roll A] [--camera-lr LR] [--camera-warmup STEPS] [--encoder NAME --pose-encoder NAME]
        [--camera net|given] [--camera-model square|free] [--principal-point centre|learned] [--pose-reading plain|focal]

    the run recorded in docs/history/learning.md, with the paper's camera:
        --steps 1300 --camera-lr 3e-3 --camera-warmup 600 --camera-model free --principal-point learned

Renders a training street (seed 0) and a held-out one (seed 100), ingests both through the real ingest path, trains the
paper's model (RX50 depth, R50 pose, ESPCN + ICNR, uncertainty, learned K) from scratch with --pretrained none, and
evaluates median-scaled depth on the held-out frames every --val-every steps. Prints a table, writes the curves
(loss, abs_rel, learned fx/W fy/H) as PNG and the numbers as JSON into --out.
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
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--size", default="192x64")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--camera-lr", type=float, default=None, help="lr of the camera heads' biases (default: --lr)")
    ap.add_argument("--camera-warmup", type=int, default=0, help="steps with K frozen at its init before it learns")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--val-every", type=int, default=100)
    ap.add_argument("--encoder", default="resnext50_32x4d")
    ap.add_argument("--pose-encoder", default="resnet50")
    ap.add_argument("--camera", default="net", choices=("net", "given"), help="net: the paper's camera net | given")
    ap.add_argument(
        "--camera-model", default="square", help="the camera net's model: square (default) | free (the paper)"
    )
    ap.add_argument("--principal-point", default="centre", help="centre (default) | learned (the paper)")
    ap.add_argument("--pose-reading", default="plain", help="plain (default, the paper) | focal")
    ap.add_argument("--pose", default="learned")
    ap.add_argument("--out", type=Path, default=Path("bench_learning"))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    ap.add_argument("--amp", action="store_true")
    from camless_wild.world.synth import SynthConfig

    for axis in ("yaw", "pitch", "roll"):
        ap.add_argument(
            f"--{axis}",
            type=float,
            default=getattr(SynthConfig, f"{axis}_amplitude"),
            help=f"amplitude (rad) of the synthetic camera's {axis} oscillation (focal lengths are observable only through rotation)",
        )
    a = ap.parse_args()

    from rich.console import Console
    from rich.table import Table
    from speed import Reading

    speed = Reading()

    from camless_wild import experiment, viz
    from camless_wild.data.frames import parse_size

    w, h = parse_size(a.size)
    out = a.out
    t0 = time.time()
    base = SynthConfig(width=w, height=h)
    turns = dict(yaw_amplitude=a.yaw, pitch_amplitude=a.pitch, roll_amplitude=a.roll)
    world = experiment.make_world(
        out, replace(base, frames=a.frames, seed=0, **turns), replace(base, frames=40, seed=100, **turns)
    )
    truth, constant = world.truth, world.constant_abs_rel
    run = out / (
        f"run_{a.encoder}_{a.pose}_{a.camera}_{a.camera_model}_pp{a.principal_point}_{a.pose_reading}_lr{a.lr:g}"
        f"_cam{a.camera_lr or a.lr:g}_warm{a.camera_warmup}"
    )
    cfg = experiment.train_config(
        world,
        width=w,
        height=h,
        batch_size=a.batch,
        encoder=a.encoder,
        pose_encoder=a.pose_encoder,
        camera=a.camera,
        camera_model=a.camera_model,
        principal_point=a.principal_point,
        pose_reading=a.pose_reading,
        pose=a.pose,
        lr=a.lr,
        camera_lr=a.camera_lr,
        camera_warmup=a.camera_warmup,
        steps=a.steps,
        workers=a.workers,
        amp=a.amp,
        val_every=a.val_every,
        save_every=500,
    )
    console = Console()

    def on_event(kind, d):
        if kind == "val":
            console.print(
                f"step {d['step']:5d}  abs_rel {d['val/abs_rel']:.4f}  (constant {constant:.4f})  "
                f"[{time.time() - t0:.0f} s]"
            )

    recs, steps = experiment.train(cfg, run, device=a.device, on_event=on_event)
    tr = [r for r in recs if "loss" in r]
    va = [r for r in recs if "val/abs_rel" in r]
    viz.plot_curves(
        out / "learning_loss.png",
        {"training loss": ([r["step"] for r in tr], [r["loss"] for r in tr])},
        title=f"training loss, {a.encoder} / {a.pose_encoder}, {a.size}, batch {a.batch}",
    )
    viz.plot_curves(
        out / "learning_abs_rel.png",
        {"held-out abs_rel": ([r["step"] for r in va], [r["val/abs_rel"] for r in va])},
        hlines={"best constant": constant, "30% better": 0.7 * constant},
        title="depth abs_rel (median scaled), held-out street",
    )
    viz.plot_curves(
        out / "learning_intrinsics.png",
        {
            "fx/W": ([r["step"] for r in tr], [r["fx"] for r in tr]),
            "fy/H": ([r["step"] for r in tr], [r["fy"] for r in tr]),
        },
        hlines={"true fx/W": truth[0], "true fy/H": truth[1]},
        title="learned focal lengths",
    )
    from camless_wild.networks.camera_net import initial_intrinsics

    init = initial_intrinsics(a.camera_model, w / h)
    last, best = va[-1], min(va, key=lambda r: r["val/abs_rel"])
    k = tr[-1]
    res = {
        "steps": steps,
        "seconds": time.time() - t0,
        "constant_abs_rel": constant,
        "final_abs_rel": last["val/abs_rel"],
        "best_abs_rel": best["val/abs_rel"],
        "best_step": best["step"],
        "fx": k["fx"],
        "fy": k["fy"],
        "cx": k["cx"],
        "cy": k["cy"],
        "truth": truth,
        "init": list(init),
        "trajectory": turns,
        "config": cfg.to_dict(),
    }
    res["bars"] = {
        "depth_60_percent_better": last["val/abs_rel"] <= 0.4 * constant,  # issue 11, bar 3
        "fx_within_5_percent": abs(k["fx"] / truth[0] - 1) <= 0.05,
        "fy_within_5_percent": abs(k["fy"] / truth[1] - 1) <= 0.05,
    }
    (out / "learning.json").write_text(json.dumps(res, indent=2, default=str))
    t = Table(
        title=f"learning on the synthetic world: {a.encoder}/{a.pose_encoder}, pose {a.pose}, K {a.camera}, {a.size}"
    )
    for c in ("quantity", "value"):
        t.add_column(c)
    t.add_row("steps / wall time", f"{steps} / {res['seconds'] / 60:.1f} min")
    t.add_row("wall time at the reference speed", f"{speed.ref(res['seconds']) / 60:.1f} min ({speed.title()})")
    t.add_row("street: yaw / pitch / roll amplitude", f"{a.yaw:g} / {a.pitch:g} / {a.roll:g} rad")
    t.add_row("K frozen for / camera lr", f"{a.camera_warmup} steps / {a.camera_lr or a.lr:g}")
    t.add_row("camera / principal point / pose reading", f"{a.camera_model} / {a.principal_point} / {a.pose_reading}")
    t.add_row("held-out abs_rel: best constant", f"{constant:.4f}")
    t.add_row(
        "held-out abs_rel: final (best, step)", f"{last['val/abs_rel']:.4f} ({best['val/abs_rel']:.4f}, {best['step']})"
    )
    t.add_row("improvement over constant", f"{100 * (1 - last['val/abs_rel'] / constant):.1f} %")
    for i, name in enumerate(("fx/W", "fy/H", "cx/W", "cy/H")):
        t.add_row(
            f"{name}: init -> learned (truth)",
            f"{init[i]:.4f} -> {[k['fx'], k['fy'], k['cx'], k['cy']][i]:.4f} ({truth[i]:.4f})",
        )
    for bar, ok in res["bars"].items():
        t.add_row(f"issue bar: {bar.replace('_', ' ')}", "met" if ok else "NOT met")
    console.print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
