"""oneDNN against the matrix-product convolution (networks/matmul_conv.py): every stride-1 "same" convolution of a model
at one size, forward + backward, and the whole training step with the products on and off.

    python benchmarks/matmul_conv.py [--size 192x64] [--batch 4] [--repeats 5] [--rows-max 100000]

The first table lists each distinct convolution (input shape, kernel, channels) with its output pixels over the batch
(rows; the model takes the products where out ch >= OUT_PER_ROW x rows), oneDNN's and the products' time, and their ratio; `--rows-max` times convolutions the
model's own rule would leave to oneDNN, to see the crossover. Times are medians of interleaved repeats (the machine's
speed drifts). The second table is one training step (R18/R18, ESPCN, uncertainty, as the demo) with the products off
and on, interleaved.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time


def conv_shapes(model, batch: dict) -> list[tuple]:
    """(module, input shape) of every eligible Conv2d the model's forward runs, one per distinct shape."""
    import torch

    from camless_wild.networks.matmul_conv import Conv2d

    seen: dict[tuple, tuple] = {}

    def hook(m, inp, _out):
        x = inp[0]
        key = (tuple(x.shape), tuple(m.weight.shape), m.bias is not None)
        if m.computable() and key not in seen:
            seen[key] = (m, tuple(x.shape))

    hooks = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, Conv2d)]
    with torch.no_grad():
        model(batch)
    for h in hooks:
        h.remove()
    return list(seen.values())


def time_conv(m, shape: tuple, repeats: int) -> tuple[float, float]:
    """Median seconds of forward + backward of m on a channels_last input of shape: oneDNN, products."""
    import torch

    from camless_wild.networks.matmul_conv import MatmulConv2dFunction

    x = torch.randn(shape).to(memory_format=torch.channels_last).requires_grad_()
    w = m.weight.detach().clone().to(memory_format=torch.channels_last).requires_grad_()
    b = None if m.bias is None else m.bias.detach().clone().requires_grad_()
    pad = m.kernel_size[0] // 2

    def one(fast: bool) -> float:
        t0 = time.perf_counter()
        y = MatmulConv2dFunction.apply(x, w, b) if fast else torch.nn.functional.conv2d(x, w, b, padding=pad)
        y.backward(torch.ones_like(y))
        return time.perf_counter() - t0

    for f in (False, True, False, True):
        one(f)
    n = max(3, min(50, int(2e-2 / max(one(False), 1e-6))))
    got = {False: [], True: []}
    for _ in range(repeats):
        for f in (False, True):
            got[f].append(statistics.median(one(f) for _ in range(n)))
    return statistics.median(got[False]), statistics.median(got[True])


def main() -> None:
    import torch

    from camless_wild.config import TrainConfig
    from camless_wild.cpu_memory import keep_freed_memory
    from camless_wild.networks import ModelOptions, matmul_conv
    from camless_wild.train.builders import build_model, build_optimizer

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="192x64")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rows-max", type=int, default=100_000, help="time convolutions up to this many rows")
    ap.add_argument("--steps", type=int, default=3, help="training steps per repeat of the step table (0: none)")
    a = ap.parse_args()
    width, height = (int(v) for v in a.size.split("x"))
    keep_freed_memory()  # as the Trainer on the CPU
    torch.manual_seed(0)
    cfg = TrainConfig(
        model=ModelOptions(encoder="resnet18", pose_encoder="resnet18", upsample="espcn", uncertainty=True),
        lr=1e-4,
    )
    model = build_model(cfg.model, torch.device("cpu"))
    opt = build_optimizer(model, cfg, torch.device("cpu"))
    color = {k: torch.rand(a.batch, 3, height, width) for k in (-1, 0, 1)}
    batch = {"color": color, "color_aug": color, "K_norm": torch.tensor([[0.7, 2.1, 0.5, 0.5]] * a.batch)}

    from rich.console import Console
    from rich.table import Table
    from speed import Reading

    speed = Reading()
    console = Console(width=200)
    where = f"{os.cpu_count()} cores {platform.machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads"
    t = Table(
        title=f"stride-1 convolutions of the R18/R18 model at {width}x{height}, batch {a.batch}: forward + backward "
        f"({where}; OUT_PER_ROW {matmul_conv.OUT_PER_ROW}, ROWS_MAX {matmul_conv.ROWS_MAX}, WEIGHT_MIN {matmul_conv.WEIGHT_MIN})"
    )
    for col in (
        "input (B, C, H, W)",
        "kernel",
        "out ch",
        "rows",
        "oneDNN ms",
        "products ms",
        "ref. products ms",
        "ratio",
        "the model takes",
    ):
        t.add_column(col)
    for m, shape in sorted(conv_shapes(model, batch), key=lambda t: (t[1][0] * t[1][2] * t[1][3], -t[1][1])):
        rows = shape[0] * shape[2] * shape[3]
        if rows > a.rows_max:
            continue
        dnn, mm = time_conv(m, shape, a.repeats)
        t.add_row(
            str(shape),
            f"{m.kernel_size[0]}x{m.kernel_size[1]}",
            str(m.out_channels),
            str(rows),
            f"{dnn * 1e3:.2f}",
            f"{mm * 1e3:.2f}",
            f"{speed.ref(mm * 1e3):.2f}",
            f"{mm / dnn:.2f}",
            "products" if m.faster(shape) else "oneDNN",
        )
    if a.steps <= 0:
        t.title += f"; {speed.title()}"
        console.print(t)
        return
    console.print(t)

    def step() -> None:
        out = model(batch)
        loss = model.loss(batch, out).total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    got = {False: [], True: []}
    for on in (False, True):
        matmul_conv.set_matmul(model, on)
        step()  # warm-up
    for _ in range(a.repeats):
        for on in (False, True):
            matmul_conv.set_matmul(model, on)
            ts = []
            for _ in range(a.steps):
                t0 = time.perf_counter()
                step()
                ts.append(time.perf_counter() - t0)
            got[on].append(statistics.median(ts))
    off, on = statistics.median(got[False]), statistics.median(got[True])
    t = Table(title=f"one training step (R18/R18, ESPCN, uncertainty; {where}); {speed.title()}")
    for col in ("size", "oneDNN only s", "with the products s", "ref. with the products s", "ratio"):
        t.add_column(col)
    t.add_row(
        f"{width}x{height}, batch {a.batch}", f"{off:.3f}", f"{on:.3f}", f"{speed.ref(on):.3f}", f"{on / off:.3f}"
    )
    console.print(t)


if __name__ == "__main__":
    main()
