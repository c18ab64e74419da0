"""Training step time including data loading, images/s and peak RSS, through the real Trainer on real shards.

    python benchmarks/train_step.py [--size 640x192] [--batch 2] [--steps 20] [--device cpu|cuda] [--amp]
    python benchmarks/train_step.py --against-model-step 3 [--only monodepth2|paper] [--workers W]

Ingests the real highway clip (../shared/data/videos; a rendered street where it is absent) at the size, then times `Trainer.fit` for the
monodepth2-shaped configuration (R18/R18, nearest, no uncertainty) and the paper's (RX50/R50, ESPCN, uncertainty,
learned K). The first 2 steps are warm-up.
--against-model-step R runs R rounds, each of benchmarks/model_step.py's child for the same configuration (random frames,
no loader, no Trainer) and this one back to back (which goes first alternates), and prints each round's pair and the median ratio: on a machine whose speed
drifts between minutes only pairs measured back to back compare. "of which compute" is the median time inside the step itself (forward, loss,
backward, optimizer), the rest of a step is waiting for the loader. Each configuration runs in its own process (peak RSS is its own).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# the clip is not self-calibrated here (--calibrate off: the step's time is the point), so K comes from the camera net,
# as in every row measured before --camera video
CONFIGS = {
    "monodepth2-shaped (R18/R18, nearest, no unc.)": dict(
        encoder="resnet18", pose_encoder="resnet18", upsample="nearest", uncertainty=False, camera="net"
    ),
    "paper (RX50/R50, ESPCN, unc., learned K)": dict(
        encoder="resnext50_32x4d", pose_encoder="resnet50", upsample="espcn", uncertainty=True, camera="net"
    ),
}


def child(name: str, data: str, w: int, h: int, batch: int, steps: int, device: str, amp: bool, workers: int) -> dict:
    import torch

    from camless_wild.config import configure
    from camless_wild.train.trainer import Trainer

    cfg = configure(
        data=[f"wild={data}"],
        mix="wild",
        width=w,
        height=h,
        batch_size=batch,
        pretrained="none",
        steps=steps,
        workers=workers,
        log_every=10**9,
        save_every=10**9,
        amp=amp,
        **CONFIGS[name],
    )
    times, compute = [], []
    state = {"t": None}

    def on_event(kind, d):
        if kind == "step":
            if device == "cuda":
                torch.cuda.synchronize()
            now = time.perf_counter()
            if state["t"] is not None:
                times.append(now - state["t"])
            state["t"] = now

    tmp = Path(tempfile.mkdtemp(prefix="camless-ts-"))  # removed at the end: a paper-model run leaves ~900 MB
    try:
        return _timed_fit(Trainer(cfg, tmp / "run", device=device, on_event=on_event), times, compute, batch, device)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _timed_fit(t, times: list, compute: list, batch: int, device: str) -> dict:
    """Trainer t's fit with each step's compute timed into `compute` (on_event fills `times`) -> the row's numbers."""
    import torch

    step_fn = t.train_step

    def timed_step(batch):  # forward + loss + backward + optimizer, without waiting for the loader
        t0 = time.perf_counter()
        out = step_fn(batch)
        if device == "cuda":
            torch.cuda.synchronize()
        compute.append(time.perf_counter() - t0)
        return out

    t.train_step = timed_step
    t.fit()
    steady = sorted(times[2:]) or sorted(times)
    med = steady[len(steady) // 2]
    comp = sorted(compute[3:]) or sorted(compute)
    return {
        "median_s": med,
        "compute_median_s": comp[len(comp) // 2],
        "images_per_s": batch / med,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "gpu_peak_mib": torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else None,
    }


def _child(argv: list[str]) -> dict | None:
    """A child process's last stdout line as JSON; None (its stderr printed) when it failed."""
    r = subprocess.run([sys.executable, *argv], capture_output=True, text=True)
    if r.returncode:
        print(r.stderr[-3000:], file=sys.stderr)
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


def run_child(a, name: str, wild) -> dict | None:
    """One configuration in its own process; None when it failed."""
    return _child(
        [__file__, "--child", name, "--data", str(wild), "--size", a.size, "--batch", str(a.batch)]
        + ["--steps", str(a.steps), "--device", a.device, "--workers", str(a.workers)]
        + (["--amp"] if a.amp else [])
    )


MODEL_STEP_ROWS = {  # model_step.py's row of the same configuration (K learned, as on shards without K)
    "monodepth2-shaped (R18/R18, nearest, no unc.)": "monodepth2-shaped, learned K (train_step.py's R18 row)",
    "paper (RX50/R50, ESPCN, unc., learned K)": "paper (RX50/R50, ESPCN, uncertainty, learned K)",
}


def model_step_child(a, name: str) -> float | None:
    """The median step of model_step.py's row for this configuration, in its own process; None when it failed."""
    m = _child(
        [str(Path(__file__).with_name("model_step.py")), "--child", MODEL_STEP_ROWS[name]]
        + ["--size", a.size, "--batch", str(a.batch), "--repeats", str(max(5, a.steps - 2)), "--device", a.device]
        + (["--amp"] if a.amp else [])
    )
    return None if m is None else m["median_s"]


def against_model_step(a, names: list[str], wild) -> int:
    """Rounds of (model step, train step) back to back per configuration; the median of the rounds' ratios."""
    import statistics

    from rich.console import Console
    from rich.table import Table
    from speed import Reading

    speed = Reading()
    t = Table(
        title=f"train step ({a.workers} loader workers) against the model step, back to back, {a.size}, batch "
        f"{a.batch}, {a.device}{' AMP' if a.amp else ''}, {platform.machine()}"
    )
    for c in ("configuration", "round (first)", "model step s", "train step s", "of which compute", "ratio"):
        t.add_column(c)
    for name in names:
        ratios = []
        for k in range(a.against_model_step):
            if k % 2 == 0:  # the order alternates: a machine that slows under sustained load favours neither
                ms = model_step_child(a, name)
                m = run_child(a, name, wild) if ms is not None else None
            else:
                m = run_child(a, name, wild)
                ms = model_step_child(a, name) if m is not None else None
            if m is None or ms is None:
                return 1
            ratios.append(m["median_s"] / ms)
            t.add_row(
                name,
                f"{k + 1} ({'model' if k % 2 == 0 else 'train'})",
                f"{ms:.3f}",
                f"{m['median_s']:.3f}",
                f"{m['compute_median_s']:.3f}",
                f"{ratios[-1]:.3f}",
            )
        t.add_row(name, "median", "", "", "", f"[bold]{statistics.median(ratios):.3f}[/bold]")
    t.title += f"; {speed.title()}"
    Console(width=200).print(t)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--amp", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", choices=["monodepth2", "paper"], help="time one configuration only")
    ap.add_argument("--against-model-step", type=int, default=0, metavar="R", help="R rounds against model_step.py")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    if a.child:
        print(json.dumps(child(a.child, a.data, w, h, a.batch, a.steps, a.device, a.amp, a.workers)))
        return 0
    from loader import ingested_clip  # the shared clip, or a rendered street where it is absent (a GPU machine)

    wild, _ = ingested_clip(None, w, h, "camless-ts-data-")
    try:
        return _table(a, wild)
    finally:
        shutil.rmtree(wild.parent, ignore_errors=True)


def _table(a, wild: Path) -> int:
    """Each configuration (or the rounds against model_step.py) on the ingested clip; the table printed."""
    from rich.console import Console
    from rich.table import Table
    from speed import Reading

    speed = Reading()
    t = Table(
        title=f"train step incl. data loading ({a.workers} workers), {a.size}, batch {a.batch}, {a.device}"
        f"{' AMP' if a.amp else ''}, {platform.machine()}"
    )
    for c in (
        "configuration",
        "median s/step",
        "ref. s/step",
        "of which compute",
        "images/s",
        "peak RSS MiB",
        "GPU peak MiB",
    ):
        t.add_column(c)
    names = [n for n in CONFIGS if not a.only or n.startswith(a.only)]
    if a.against_model_step:
        return against_model_step(a, names, wild)
    for name in names:
        m = run_child(a, name, wild)
        if m is None:
            return 1
        t.add_row(
            name,
            f"{m['median_s']:.2f}",
            f"{speed.ref(m['median_s']):.2f}",
            f"{m['compute_median_s']:.2f}",
            f"{m['images_per_s']:.2f}",
            f"{m['peak_rss_mib']:.0f}",
            "-" if m["gpu_peak_mib"] is None else f"{m['gpu_peak_mib']:.0f}",
        )
    t.title += f"; {speed.title()}"
    Console(width=200).print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
