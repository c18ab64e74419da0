"""RUN/MODEL_CARD.md: what a trained model is, what it was trained on, how it scored, and what it cannot do.

Written by the trainer at the end of a run and rewritten whenever the run is evaluated (the evaluations are kept in
RUN/evaluations.json, one entry per protocol), so a run folder or its exported weights can be shared with its card.
"""

from __future__ import annotations

import json
from pathlib import Path

from camless_wild.io import write_text_atomic
from camless_wild.run_folder import load_cameras as load
from camless_wild.run_folder import read_config_dict

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")


def record_evaluation(run: Path, protocol: str, result: dict) -> Path:
    """Keep one protocol's result (metrics only) in RUN/evaluations.json and rewrite the card."""
    run = Path(run)
    path = run / "evaluations.json"
    evals = json.loads(path.read_text()) if path.is_file() else {}
    keep = {
        k: v for k, v in result.items() if k in METRICS or k in ("n_images", "ate_mean", "ate_std", "step", "split")
    }
    if "datasets" in result:
        keep["datasets"] = {
            n: {k: v for k, v in d.items() if k in METRICS or k in ("n_images", "ate_mean")}
            for n, d in result["datasets"].items()
        }
    evals[protocol] = keep
    write_text_atomic(path, json.dumps(evals, indent=2) + "\n")
    return write_model_card(run)


def _datasets(specs: list[str]) -> list[str]:
    lines = []
    for spec in specs:
        name, _, folder = spec.partition("=") if "=" in spec else (Path(spec).name, "", spec)
        stats = Path(folder) / "stats.json"
        if stats.is_file():
            s = json.loads(stats.read_text())
            kind = (s.get("options") or {}).get("kind", "video")
            lines.append(
                f"- `{name}` ({folder}): {s.get('n_frames', '?')} frames from {s.get('by_status', {}).get('ok', '?')} "
                f"sources ({kind})"
            )
        else:
            lines.append(f"- `{name}` ({folder})")
    return lines


def _camera_lines(run: Path, m: dict) -> list[str]:

    mode = m.get("camera", "net") if "intrinsics" not in m else {"given": "given"}.get(m["intrinsics"], "net")
    if mode == "net":
        model = m.get("camera_model", m.get("camera"))
        return [
            f"- camera: the paper's camera net (`--camera net`), `{model}` model, principal point "
            f"`{m.get('principal_point')}`, pose reading `{m.get('pose_reading')}`"
        ]
    cams = load(run)
    if cams is None:
        return [f"- camera: `--camera {mode}`"]
    lines = [f"- camera: `--camera {mode}`, the K of each video (`cameras.json`):"]
    for v in cams.videos:
        how = v.found_by + (f", {v.status} ({v.reason or 'windows ' + v.windows})" if v.status else "")
        if v.refined_scale is not None:
            how += f", refined x{v.refined_scale:.4f} by --refine-focal"
        lines.append(f"  - `{v.dataset}/{v.video}`: f/W {v.f_norm:.4f} ({how})")
    if cams.pooled_from and any(v.found_by == "pooled" for v in cams.videos):
        lines.append(f"  - pooled f/W {cams.pooled_f_norm:.4f}: the median of {', '.join(cams.pooled_from)}")
    return lines


def write_model_card(run: Path) -> Path:
    """Render RUN/MODEL_CARD.md from config.json, metrics.jsonl and evaluations.json."""
    run = Path(run)

    cfg = read_config_dict(run)
    m = cfg.get("model", {})
    recs = (
        [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        if (run / "metrics.jsonl").is_file()
        else []
    )
    last = next((r for r in reversed(recs) if "loss" in r), None)
    evals = json.loads((run / "evaluations.json").read_text()) if (run / "evaluations.json").is_file() else {}
    lines = [
        f"# Model card: {run.name}",
        "",
        "A CamLessMonoDepth model trained with camless: monocular depth (relative scale), ego-motion and pixel-wise uncertainty, "
        "trained from video without a calibrated camera.",
        "",
        "## Model",
        "",
        f"- depth encoder `{m.get('encoder')}`, pose encoder `{m.get('pose_encoder')}`, decoder upsampling `{m.get('upsample')}`, "
        f"uncertainty head: {m.get('uncertainty')}",
        *_camera_lines(run, m),
        f"- input {cfg.get('width')}x{cfg.get('height')}; initial weights `{m.get('pretrained')}`",
        "",
        "## Training data",
        "",
        f"Mix `{cfg.get('mix')}`:",
        *_datasets(cfg.get("data", [])),
        "",
        f"Recipe: batch {cfg.get('batch_size')}, lr {cfg.get('lr')} (camera lr {cfg.get('camera_lr') or cfg.get('lr')}, "
        f"warm-up {cfg.get('camera_warmup')} steps), seed {cfg.get('seed')}; the full configuration is `config.json`.",
        "",
    ]
    if last:
        lines += [
            f"Trained for {last['step']} steps; last training loss {last['loss']:.4f}; K of the last batch (normalised) "
            f"fx/W {last['fx']:.4f}, fy/H {last['fy']:.4f}, cx/W {last['cx']:.4f}, cy/H {last['cy']:.4f}.",
            "",
        ]
    lines += ["## Evaluation", ""]
    if evals:
        lines += ["| protocol | " + " | ".join(METRICS) + " | images |", "|---|" + "---|" * (len(METRICS) + 1)]
        for name, e in evals.items():
            rows = e.get("datasets") or {name: e}
            for sub, r in rows.items():
                label = name if sub == name else f"{name}: {sub}"
                if all(k in r for k in METRICS):
                    lines.append(
                        f"| {label} | " + " | ".join(f"{r[k]:.3f}" for k in METRICS) + f" | {r.get('n_images', '')} |"
                    )
        lines += [
            "",
            "Depth metrics are median scaled (monocular: the scale is unknown), as the published protocols.",
            "",
        ]
    else:
        lines += [
            "Not evaluated yet: `camless eval kitti-eigen RUN --kitti ROOT` (or `eval shards` with ground truth) "
            "records its numbers here.",
            "",
        ]
    lines += [
        "## Limits",
        "",
        "- Depth is relative: multiply by a known scale (`camless predict --scale`) for metres.",
        "- Trained on the data above; other cameras, weather and scenes may need fine-tuning. Moving objects that keep pace "
        "with the camera get wrong (too far) depth, as in every self-supervised monocular method.",
        "- A camera is found only from a video that turns (self-calibration by structure from motion, README: "
        "Measured); a video that drives straight trains on the pooled focal length of the others, or on --focal.",
        "",
        "## Licence of the data",
        "",
        "The model inherits the terms of its training data: KITTI is CC BY-NC-SA 3.0 (non-commercial); internet videos "
        "carry their own licences (manifest.csv of each dataset lists the sources; a URL table's licence column travels "
        "into it). The camless code is MIT.",
        "",
    ]
    return write_text_atomic(run / "MODEL_CARD.md", "\n".join(lines))
