"""The K-learning ladder (issue 11): how far each rung is from learning the camera, for each camera model.

    python benchmarks/k_learning.py [--rungs 1,2,3] [--cameras square,free] [--steps 150,400,700] [--size 192x64]
        [--batch 4] [--camera-lr 1e-2] [--camera-warmup 0,0,300] [--pose-reading plain] [--seed 0] [--out bench_k]

rung 1: true depth and true pose fed, only the camera learned (`--depth given --pose given`);
rung 2: true pose fed, depth and camera learned;
rung 3: everything learned (the demo's configuration: R18/R18, ESPCN, uncertainty).
Each row: steps, seconds, the first logged step from which every learned focal length stays within 2 % of the truth,
final fx/W fy/H cx/W cy/H, held-out abs_rel and the best constant's. Writes k_learning.json and one K-over-steps picture
per row into --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

RUNGS = {1: dict(depth="given", pose="given"), 2: dict(pose="given"), 3: {}}


def settled_step(recs: list[dict], truth, keys, tol: float = 0.02) -> int | None:
    """The first logged step from which every key stays within tol (relative) of its truth."""
    idx = {"fx": 0, "fy": 1, "cx": 2, "cy": 3}
    ok = [all(abs(r[k] / truth[idx[k]] - 1) <= tol for k in keys) for r in recs]
    for i in range(len(ok)):
        if all(ok[i:]):
            return recs[i]["step"]
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rungs", default="1,2,3")
    ap.add_argument("--cameras", default="square,free")
    ap.add_argument("--steps", default="150,400,700", help="steps for rungs 1,2,3")
    ap.add_argument("--camera-warmup", default="0,0,300", help="steps with K frozen, for rungs 1,2,3")
    ap.add_argument("--camera-lr", type=float, default=1e-2)
    ap.add_argument("--pose-reading", default="plain")
    ap.add_argument("--principal-point", default="centre")
    ap.add_argument("--size", default="192x64")
    ap.add_argument("--render-size", default=None, help="render and ingest at this size (default --size)")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--street", type=int, default=0, help="seed of the training street (held out: +100)")
    ap.add_argument("--fx", type=float, default=0.70, help="the street camera's fx/W (square pixels)")
    ap.add_argument("--encoder", default="resnet18")
    ap.add_argument("--pose-encoder", default="resnet18")
    ap.add_argument("--val-every", type=int, default=100)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", type=Path, default=Path("bench_k"))
    ap.add_argument("--tag", default="", help="appended to the run name")
    a = ap.parse_args()

    from rich.console import Console
    from rich.table import Table
    from speed import Reading

    speed = Reading()

    from camless_wild import experiment, viz
    from camless_wild.data.frames import parse_size

    w, h = parse_size(a.size)
    rw, rh = parse_size(a.render_size) if a.render_size else (w, h)
    steps = dict(zip((1, 2, 3), (int(x) for x in a.steps.split(","))))
    warm = dict(zip((1, 2, 3), (int(x) for x in a.camera_warmup.split(","))))
    world_dir = a.out / f"world_s{a.street}_fx{a.fx:g}_{rw}x{rh}"
    world = experiment.make_world(
        world_dir,
        experiment.camera(a.street, a.fx, width=rw, height=rh, frames=a.frames),
        experiment.camera(a.street + 100, a.fx, width=rw, height=rh, frames=40),
        (w, h),
    )
    truth = world.truth
    console = Console()
    rows = []
    store = a.out / "k_learning.json"  # every row run into this --out, by run name (reruns replace their row)
    for cam in a.cameras.split(","):
        for rung in (int(x) for x in a.rungs.split(",")):
            name = (
                f"s{a.street}fx{a.fx:g}_{rw}x{rh}_{cam}_rung{rung}_{a.pose_reading}_pp{a.principal_point}_lr{a.camera_lr:g}"
                f"_warm{warm[rung]}_seed{a.seed}{a.tag}"
            )
            cfg = experiment.train_config(
                world,
                width=w,
                height=h,
                batch_size=a.batch,
                encoder=a.encoder,
                pose_encoder=a.pose_encoder,
                camera="net",
                camera_model=cam,
                principal_point=a.principal_point,
                pose_reading=a.pose_reading,
                camera_lr=a.camera_lr,
                camera_warmup=warm[rung],
                steps=steps[rung],
                seed=a.seed,
                workers=a.workers,
                log_every=5,
                val_every=a.val_every,
                **RUNGS[rung],
            )
            t0 = time.time()
            recs, _ = experiment.train(cfg, a.out / name, device=a.device)
            secs = time.time() - t0
            tr = [r for r in recs if "fx" in r]
            va = [r for r in recs if "val/abs_rel" in r]
            keys = ["fx"] + (["fy"] if cam == "free" else []) + (["cx", "cy"] if a.principal_point == "learned" else [])
            k = tr[-1]
            row = {
                "name": name,
                "street": a.street,
                "street_fx": a.fx,
                "size": a.size,
                "render_size": f"{rw}x{rh}",
                "pose_reading": a.pose_reading,
                "camera_lr": a.camera_lr,
                "camera_warmup": warm[rung],
                "seed": a.seed,
                "camera": cam,
                "rung": rung,
                "steps": k["step"],
                "seconds": secs,
                "settled_2pc_step": settled_step(tr, truth, keys),
                "fx": k["fx"],
                "fy": k["fy"],
                "cx": k["cx"],
                "cy": k["cy"],
                "truth": truth,
                "abs_rel": va[-1]["val/abs_rel"] if va else None,
                "constant_abs_rel": world.constant_abs_rel,
                "curve": [[r["step"], r["fx"], r["fy"], r["cx"], r["cy"]] for r in tr],
                "config": cfg.to_dict(),
            }
            rows.append(row)
            s = [r["step"] for r in tr]
            viz.plot_grid(
                a.out / f"{name}_K.png",
                {
                    "fx/W": (s, [r["fx"] for r in tr]),
                    "fy/H": (s, [r["fy"] for r in tr]),
                    "cx/W": (s, [r["cx"] for r in tr]),
                    "cy/H": (s, [r["cy"] for r in tr]),
                },
                truth={"fx/W": truth[0], "fy/H": truth[1], "cx/W": truth[2], "cy/H": truth[3]},
                title=f"{cam} camera, rung {rung}: K over steps (dashed: truth)",
            )
            console.print(
                f"{name}: fx/W {k['fx']:.4f} fy/H {k['fy']:.4f} (truth {truth[0]:.3f} {truth[1]:.3f}) "
                f"abs_rel {row['abs_rel']} [{secs:.0f} s]"
            )
            saved = json.loads(store.read_text()) if store.exists() else {}  # re-read: another run may share --out
            saved[name] = row
            tmp = store.with_suffix(".tmp")
            tmp.write_text(json.dumps(saved, indent=2, default=str))
            tmp.replace(store)
    t = Table(
        title=f"K ladder: street {a.street}, camera fx/W {a.fx:g}, {a.size} (rendered {rw}x{rh}), batch {a.batch}, "
        f"{a.encoder}/{a.pose_encoder}, pose reading {a.pose_reading}, camera lr {a.camera_lr:g}"
    )
    for c in (
        "camera",
        "rung",
        "steps",
        "s",
        "ref. s",
        "within 2 % from",
        "fx/W",
        "fy/H",
        "cx/W",
        "cy/H",
        "abs_rel",
        "constant",
    ):
        t.add_column(c)
    for r in rows:
        t.add_row(
            r["camera"],
            str(r["rung"]),
            str(r["steps"]),
            f"{r['seconds']:.0f}",
            f"{speed.ref(r['seconds']):.0f}",
            str(r["settled_2pc_step"] or "never"),
            f"{r['fx']:.4f}",
            f"{r['fy']:.4f}",
            f"{r['cx']:.4f}",
            f"{r['cy']:.4f}",
            "-" if r["abs_rel"] is None else f"{r['abs_rel']:.4f}",
            f"{r['constant_abs_rel']:.4f}",
        )
    t.add_row("truth", "", "", "", "", "", *(f"{v:.4f}" for v in truth), "", "")
    t.title += f"; {speed.title()}"
    console.print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
