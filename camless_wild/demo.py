"""`camless demo`: the whole path on the synthetic world, with a report of pictures and numbers."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from camless_wild import viz
from camless_wild.eval.depth import METRIC_KEYS
from camless_wild.eval.report import write_json
from camless_wild.io import write_text_atomic
from camless_wild.model_card import record_evaluation
from camless_wild.world.synth import SynthConfig


@dataclass
class DemoOptions:
    out: Path = Path("demo")
    steps: int = 500
    width: int = 192
    height: int = 64
    frames: int = 200
    val_frames: int = 40
    batch_size: int = 4
    encoder: str = "resnet18"
    pose_encoder: str = "resnet18"
    lr: float = 1e-4
    seed: int = 0
    val_every: int = 100
    workers: int = 1
    # off by default here, on in `camless train` (monodepth2's protocol): the demo's street has no static frames
    # and no objects moving with the camera, which is what the mask is for, and from scratch the mask shut the
    # regions the first steps got wrong out of the loss for good (docs/history/learning.md, "The demo's recipe without
    # monodepth2's auto-mask")
    automask: bool = False
    # video: the training street is rendered at the shard size (self-calibration needs its pixels: docs/method.md 2c),
    # calibrated at ingest and trained at width x height with that camera; net: the paper's camera net learns K (free
    # model, learned principal point) from streets rendered at the training size
    camera: str = "video"
    camera_model: str = "free"
    principal_point: str = "learned"
    shard_width: int = 640
    shard_height: int = 192
    render_workers: int = 2

    @property
    def render_size(self) -> tuple[int, int]:
        return (self.shard_width, self.shard_height) if self.camera == "video" else (self.width, self.height)


def run_demo(o: DemoOptions, say: Callable[[str], None] = print, on_event=None) -> dict:
    from camless_wild import experiment, run_folder  # lazy: spares importing h5py
    from camless_wild.data.shards import ShardReader, list_shards  # lazy: spares importing h5py
    from camless_wild.eval.protocols import shards as eval_shards  # lazy: spares importing h5py, torch
    from camless_wild.inference import intrinsics_summary, load_model  # lazy: spares importing torch
    from camless_wild.networks.camera_net import initial_intrinsics  # lazy: spares importing torch
    from camless_wild.predict import predict_image  # lazy: spares importing av, torch

    out = Path(o.out)
    t0 = time.time()
    timings = {}
    rw, rh = o.render_size
    calibrate = o.camera == "video"
    say(
        f"1/4 rendering the synthetic world: {o.frames} + {o.val_frames} frames at {rw}x{rh}, then ingesting it "
        f"through camless ingest (decode, static filter, shards{', self-calibration of the camera' if calibrate else ''})"
    )
    base = SynthConfig(width=rw, height=rh)
    world = experiment.make_world(
        out,
        replace(base, frames=o.frames, seed=o.seed),
        replace(base, frames=o.val_frames, seed=o.seed + 100),
        calibrate=calibrate,
        workers=o.render_workers,
    )
    timings["render + ingest"] = time.time() - t0
    how = {"video": "the camera self-calibrated at ingest", "net": "K learned by the camera net", "given": "K given"}
    say(
        f"2/4 training the camless model ({o.encoder}/{o.pose_encoder}, ESPCN, uncertainty, auto-masking "
        f"{'on' if o.automask else 'off'}; {how[o.camera]}) at "
        f"{o.width}x{o.height} for {o.steps} steps"
    )
    run = out / "run"
    cfg = demo_train_config(o, world)
    recs, steps = experiment.train(cfg, run, on_event=on_event)
    timings["train"] = time.time() - t0 - timings["render + ingest"]
    say("3/4 evaluating on the held-out street (depth, ATE, intrinsics)")
    loaded = load_model(run, "cpu")
    res = eval_shards(loaded, [f"{experiment.VAL}={world.val}"])
    cams = run_folder.load_cameras(run)
    if cams is not None:  # the camera the run trained with, against the truth (the camera net's K means nothing here)
        k = cams.K_of(experiment.TRAIN, cams.videos[0].video)
        res = {"intrinsics": intrinsics_summary(np.array([k]), world.truth), "cameras": cams.to_dict(), **res}
    write_json(out / "eval.json", res)
    record_evaluation(run, "shards (held-out street)", res)
    say("4/4 pictures and report")
    metrics = json.loads((out / "eval.json").read_text())["datasets"][
        experiment.VAL
    ]  # the report reads the evaluator's JSON
    pics = out / "pictures"
    with ShardReader(list_shards(world.val)[0]) as r:
        n = r.n_frames
        picks = [int(i) for i in np.linspace(2, n - 3, 3).round()]
        panels = []
        for i in picks:
            rgb, gt = r.frame(i), r.row("depth", i)
            pred = predict_image(loaded, rgb)
            gt_disp = np.where(gt > 0, 1.0 / np.maximum(gt, 1e-6), 0.0)
            vmax = float(np.percentile(pred.disparity, 95))
            tmax = float(np.percentile(gt_disp[gt > 0], 95))
            tiles = [
                ("input", rgb, None),
                ("predicted disparity (relative)", viz.colorize(pred.disparity, 0, vmax), (0.0, vmax)),
                ("true disparity 1/m (sky black)", viz.colorize(gt_disp, 0, tmax), (0.0, tmax)),
            ]
            if pred.uncertainty is not None:
                umax = max(1e-3, float(pred.uncertainty.max()))
                tiles.append(("uncertainty", viz.gray(pred.uncertainty, 0, umax), None))
            viz.save_png(pics / f"frame{i:03d}.png", viz.labelled_panel(tiles, f"held-out frame {i}"))
            panels.append(i)
    tr = [r for r in recs if "loss" in r]
    va = [r for r in recs if "val/abs_rel" in r]
    steps_l = [r["step"] for r in tr]
    panels_l = {"training loss": (steps_l, [r["loss"] for r in tr])}
    if o.automask:
        panels_l["auto-mask fraction (scale 0)"] = (steps_l, [r.get("automask_0", float("nan")) for r in tr])
    viz.plot_grid(
        pics / "loss.png",
        panels_l,
        title="training loss and the share of pixels the auto-mask keeps" if o.automask else "training loss",
    )
    steps_k = [r["step"] for r in tr]
    if cams is None:  # K over the steps: only a camera that is learned moves
        viz.plot_grid(
            pics / "intrinsics.png",
            {
                name: (steps_k, [r[key] for r in tr])
                for name, key in (("fx/W", "fx"), ("fy/H", "fy"), ("cx/W", "cx"), ("cy/H", "cy"))
            },
            truth=dict(zip(("fx/W", "fy/H", "cx/W", "cy/H"), world.truth)),
            title=f"learned intrinsics during training ({cfg.model.camera_model} camera, principal point "
            f"{cfg.model.principal_point}; dashed: truth)",
        )
    if va:
        viz.plot_curves(
            pics / "abs_rel.png",
            {"held-out abs_rel": ([r["step"] for r in va], [r["val/abs_rel"] for r in va])},
            title="held-out depth abs_rel (median scaled)",
        )
    timings["total"] = time.time() - t0
    init = initial_intrinsics(cfg.model.camera_model, o.width / o.height)
    write_report(out, o, metrics, world.constant_abs_rel, world.truth, init, panels, bool(va), timings, steps, cams)
    return {
        "metrics": metrics,
        "intrinsics": res.get("intrinsics") if cams is not None else metrics.get("intrinsics"),
        "constant_abs_rel": world.constant_abs_rel,
        "timings": timings,
        "report": str(out / "report.md"),
    }


def demo_train_config(o: DemoOptions, world):
    """The demo's training configuration on a world (experiment.World): shared with benchmarks/camera_modes.py."""
    from camless_wild import experiment  # lazy: spares importing h5py

    return experiment.train_config(
        world,
        width=o.width,
        height=o.height,
        batch_size=o.batch_size,
        encoder=o.encoder,
        pose_encoder=o.pose_encoder,
        lr=o.lr,
        steps=o.steps,
        seed=o.seed,
        workers=o.workers,
        log_every=max(1, min(10, o.steps // 10)),
        val_every=o.val_every,
        keep_checkpoints=1,  # the demo needs the last one only (each is ~340 MB with the optimizer state)
        camera=o.camera,
        camera_model=o.camera_model,
        principal_point=o.principal_point,
        image_every=max(1, o.steps // 10),  # disparity / uncertainty pictures in TensorBoard
        automask=o.automask,
    )


def write_report(
    out: Path,
    o: DemoOptions,
    m: dict,
    constant: float,
    truth,
    init,
    panels,
    have_val: bool,
    timings: dict,
    steps: int,
    cams=None,
) -> None:

    k = m.get("intrinsics", {})
    lines = [
        "# camless demo",
        "",
        f"A synthetic street (known camera, depth and poses) rendered at {o.render_size[0]}x{o.render_size[1]}, ingested "
        f"with `camless ingest`{CAMERA_HOW[o.camera]}, trained from scratch at {o.width}x{o.height} for {steps} steps "
        f"({o.encoder} depth / {o.pose_encoder} pose encoder, ESPCN + ICNR decoder, uncertainty, monodepth2's "
        f"auto-masking {'on' if o.automask else 'off'}), evaluated on a "
        f"held-out street. Numbers below are read from `eval.json`, written by the evaluator (`camless eval shards`).",
        "",
        "## Depth on held-out frames (median scaled, 0 < depth < 80 m)",
        "",
        "| | " + " | ".join(METRIC_KEYS) + " |",
        "|---|" + "---|" * len(METRIC_KEYS),
        "| camless | " + " | ".join(f"{m[x]:.3f}" for x in METRIC_KEYS) + " |",
        "",
        f"Best constant depth (median scaled) on the same frames: abs_rel {constant:.3f}. "
        f"Images: {m['n_images']}. Scale ratio median {m.get('scale_median', float('nan')):.3f} ± {m.get('scale_std', float('nan')):.3f}.",
        "",
    ]
    if "ate_mean" in m:
        lines += [f"Trajectory: ATE over 5-frame windows {m['ate_mean']:.4f} ± {m['ate_std']:.4f} m.", ""]
    if cams is not None:
        lines += ["## The camera of each video (`run/cameras.json`)", ""] + camera_rows(cams, truth)
    elif k:
        lines += [
            "## Camera intrinsics (learned by the camera net, mean ± std over frame pairs)",
            "",
            "| | fx/W | fy/H | cx/W | cy/H |",
            "|---|---|---|---|---|",
            "| learned | "
            + " | ".join(f"{k[x]['mean']:.4f} ± {k[x]['std']:.4f}" for x in ("fx", "fy", "cx", "cy"))
            + " |",
            "| truth | " + " | ".join(f"{v:.4f}" for v in truth) + " |",
            "| at init | " + " | ".join(f"{v:.4f}" for v in init) + " |",
            "",
        ]
    lines += [
        "## Pictures",
        "",
        "Per held-out frame: input, predicted disparity, true disparity (1/depth; sky black) and "
        "uncertainty, with the colour scale of each disparity:",
        "",
    ]
    for i in panels:
        lines += [f"![frame {i}](pictures/frame{i:03d}.png)", ""]
    lines += [
        "## Training",
        "",
        "![loss](pictures/loss.png)",
        "",
        (
            "The loss can rise while the depth gets better: it is the mean over all pixels of the auto-mask times the "
            "photometric error, and the auto-mask keeps more pixels as the warp starts to beat the unwarped frame "
            "(the right panel), so more, harder pixels enter the mean."
            if o.automask
            else "The loss is not the reconstruction error alone: with the uncertainty it is eq. 3's weighted error "
            "plus the uncertainty's own term, and it can rise while the depth gets better (it did in the runs of "
            "BENCHMARKS.md); the held-out abs_rel is the measure."
        ),
        "",
    ]
    if cams is None:
        lines += ["![intrinsics](pictures/intrinsics.png)", ""]
    if have_val:
        lines += ["![abs_rel](pictures/abs_rel.png)", ""]
    lines += [
        "## Time",
        "",
        " | ".join(f"{a}: {b:.0f} s" for a, b in timings.items()),
        "",
        # no claim that more steps give a better model: that is not measured at this size
        "`camless demo --steps N` trains longer"
        + (" (the held-out abs_rel over the steps is the picture above)" if have_val else "")
        + "; the run folder is `run/` (TensorBoard: `tensorboard --logdir run/tb`).",
        "",
    ]
    write_text_atomic(out / "report.md", "\n".join(lines))


CAMERA_HOW = {
    "video": " (which self-calibrates its camera by structure from motion: `camless calibrate`)",
    "net": " (its camera learned by the paper's camera net, `--camera net`)",
    "given": " (the camera given: `--camera given`)",
}


def camera_rows(cams, truth) -> list[str]:
    """The report's table: each video's K (normalised to its stored frames) against the truth, and how it was found."""
    rows = [
        "| video | fx/W | fy/H | cx/W | cy/H | fx/W error | found by | status | windows agreeing |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for v in cams.videos:
        err = 100.0 * (v.K_norm[0] / truth[0] - 1.0)
        rows.append(
            f"| {v.video} | " + " | ".join(f"{x:.4f}" for x in v.K_norm) + f" | {err:+.2f} % | {v.found_by}"
            f"{f' (refined x{v.refined_scale:.4f})' if v.refined_scale is not None else ''} | "
            f"{v.status}{' (' + v.reason + ')' if v.reason else ''} | {v.windows} |"
        )
    rows += [
        "| truth | " + " | ".join(f"{x:.4f}" for x in truth) + " | | | | |",
        "",
        "Square pixels and the principal point at the image centre (self-calibration finds f only); the network trains "
        "at its own size with this K scaled by the resize's stretch.",
        "",
    ]
    if cams.pooled_from and any(v.found_by == "pooled" for v in cams.videos):
        rows += [
            f"Undetermined videos train on the pooled f/W {cams.pooled_f_norm:.4f} (median of the determined).",
            "",
        ]
    return rows
