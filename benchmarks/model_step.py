"""Forward+backward time and peak memory of one training step of the model (no data loading).

    python benchmarks/model_step.py [--size 640x192] [--batch 2] [--repeats 5] [--device cpu] [--amp]

(a) the monodepth2-shaped model: ResNet-18 depth + ResNet-18 pose, nearest upsampling, no uncertainty, given K;
(b) the same with K learned (the configuration of benchmarks/train_step.py's R18 row, which trains on shards without K);
(c) the paper's configuration: ResNeXt-50 depth + ResNet-50 pose, ESPCN, uncertainty, learned K.
Each configuration runs in its own process so that peak RSS is its own.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import time

CONFIGS = {
    "monodepth2-shaped (R18/R18, nearest, no unc., given K)": dict(
        encoder="resnet18", pose_encoder="resnet18", upsample="nearest", uncertainty=False, camera="given"
    ),
    "monodepth2-shaped, learned K (train_step.py's R18 row)": dict(
        encoder="resnet18", pose_encoder="resnet18", upsample="nearest", uncertainty=False, camera="net"
    ),
    "paper (RX50/R50, ESPCN, uncertainty, learned K)": dict(
        encoder="resnext50_32x4d", pose_encoder="resnet50", upsample="espcn", uncertainty=True, camera="net"
    ),
}


def measure(cfg: dict, width: int, height: int, batch: int, repeats: int, device: str, amp: bool = False) -> dict:
    import conv_flops
    import torch

    from camless_wild.config import TrainConfig
    from camless_wild.device import autocast_dtype
    from camless_wild.networks import ModelOptions
    from camless_wild.train.builders import build_model, build_optimizer

    dtype = autocast_dtype(torch.device(device)) if amp else torch.float32
    scaler = torch.amp.GradScaler("cuda", enabled=dtype == torch.float16)  # as the Trainer

    torch.manual_seed(0)
    train_cfg = TrainConfig(model=ModelOptions(**cfg), lr=1e-4)
    model = build_model(train_cfg.model, torch.device(device))  # the Trainer's own builders
    color = {k: torch.rand(batch, 3, height, width, device=device) for k in (-1, 0, 1)}
    b = {"color": color, "color_aug": color, "K_norm": torch.tensor([[0.58, 1.92, 0.5, 0.5]] * batch, device=device)}
    opt = build_optimizer(model, train_cfg, torch.device(device))
    times = []
    for i in range(repeats + 2):  # 2 warm-up steps
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast(torch.device(device).type, dtype=dtype, enabled=amp):
            out = model(b)
            loss = model.loss(b, out).total
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        if device == "cuda":
            torch.cuda.synchronize()
        if i >= 2:
            times.append(time.perf_counter() - t0)
    with conv_flops.counting() as flops, torch.autocast(torch.device(device).type, dtype=dtype, enabled=amp):
        model(b)  # one more forward, untimed: its convolutions' work (conv_flops.py; the loss has none)
    n_params = sum(p.numel() for p in model.parameters())
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB (Linux reports KiB)
    gpu_peak = torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else None
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "params_m": n_params / 1e6,
        "peak_rss_mib": peak,
        "gpu_peak_mib": gpu_peak,
        "threads": torch.get_num_threads(),
        "conv_gflop": (flops["forward"] + flops["backward"]) / 1e9,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--amp", action="store_true", help="autocast as train --amp: bfloat16 (float16 on older GPUs)")
    ap.add_argument("--first", type=int, default=None, help="only the first N configurations (a smoke run)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    w, h = map(int, a.size.lower().split("x"))
    if a.child:
        print(json.dumps(measure(CONFIGS[a.child], w, h, a.batch, a.repeats, a.device, a.amp)))
        return
    from rich.console import Console
    from rich.table import Table
    from speed import Reading

    speed = Reading()
    t = Table(
        title=f"model step (forward+backward+Adam), {a.size}, batch {a.batch}, {a.device}{' AMP' if a.amp else ''}, "
        f"{platform.processor() or platform.machine()}"
    )
    for col in (
        "configuration",
        "params (M)",
        "median s/step",
        "ref. s/step",
        "min s/step",
        "images/s",
        "peak RSS MiB",
        "GPU peak MiB",
    ):
        t.add_column(col)
    for name in list(CONFIGS)[: a.first]:
        r = subprocess.run(
            [
                sys.executable,
                __file__,
                "--child",
                name,
                "--size",
                a.size,
                "--batch",
                str(a.batch),
                "--repeats",
                str(a.repeats),
                "--device",
                a.device,
                *(["--amp"] if a.amp else []),
            ],
            capture_output=True,
            text=True,
            check=True,
        )
        m = json.loads(r.stdout.strip().splitlines()[-1])
        t.add_row(
            name,
            f"{m['params_m']:.1f}",
            f"{m['median_s']:.2f}",
            f"{speed.ref(m['median_s']):.2f}",
            f"{m['min_s']:.2f}",
            f"{a.batch / m['median_s']:.2f}",
            f"{m['peak_rss_mib']:.0f}",
            "-" if m["gpu_peak_mib"] is None else f"{m['gpu_peak_mib']:.0f}",
        )
    t.title += f"; {speed.title()}"
    Console(width=200).print(t)


if __name__ == "__main__":
    main()
