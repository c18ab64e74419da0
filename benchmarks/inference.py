"""Depth inference latency per backend, the way `camless predict` / `eval` run it, beside monodepth2's own depth net.

    python benchmarks/inference.py [--monodepth2 DIR] [--size 640x192] [--batch 1] [--repeats 15] [--device cuda]

Ours goes through `LoadedModel.use_backend` + `run_depth` (the one inference path): "eager" is the plain NCHW module,
"torch" the NHWC module (`--backend torch`), "onnxruntime" the exported graph on onnxruntime's CPU provider
(`--backend onnxruntime`, the default `auto` when it is installed). Two depth nets: the monodepth2-shaped one (R18,
nearest upsampling, no uncertainty) and the paper's decoder on R18 (ESPCN, uncertainty). Random weights (the time does
not depend on them). With --monodepth2 DIR (a checkout of nianticlabs/monodepth2, imported at run time), their
ResnetEncoder(18) + DepthDecoder run as their test_simple.py runs them (eager, NCHW). Median of --repeats after 3
warm-up calls, all in one process; the max difference is against the eager output of the same net. With --device cuda:
eager and --backend torch on the GPU (synchronised), no onnxruntime (its CPU provider is the one set up here).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

NETS = {
    "monodepth2-shaped (R18, nearest, no unc.)": dict(encoder="resnet18", upsample="nearest", uncertainty=False),
    "paper decoder on R18 (ESPCN, unc.)": dict(encoder="resnet18", upsample="espcn", uncertainty=True),
}


def _time(f, repeats: int, cuda: bool = False) -> float:
    import torch

    for _ in range(min(3, repeats)):
        f()
    ts = []
    for _ in range(repeats):
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        f()
        if cuda:
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def monodepth2_depth_ms(root: Path, x, repeats: int) -> float:
    import torch
    import torchvision.models as tvm

    for name in ("resnet18", "resnet34", "resnet50", "resnet101", "resnet152"):
        original = getattr(tvm, name)

        def compat(*args, _f=original, **kw):  # their positional `pretrained`; torchvision takes keywords only now
            if args:
                kw.setdefault("weights", None)
            return _f(**kw)

        setattr(tvm, name, compat)
    sys.path.insert(0, str(root))
    import networks  # their package

    enc = networks.ResnetEncoder(18, False).eval()
    dec = networks.DepthDecoder(num_ch_enc=enc.num_ch_enc, scales=range(4)).eval()
    with torch.no_grad():
        return _time(lambda: dec(enc(x)), repeats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--monodepth2", type=Path, default=None)
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backends", default="torch,onnxruntime", help="of ours, beside eager (CPU): torch, onnxruntime")
    a = ap.parse_args()
    if not set(a.backends.split(",")) <= {"torch", "onnxruntime"}:
        ap.error(f"--backends: a comma-separated list of torch, onnxruntime, not '{a.backends}'")
    w, h = map(int, a.size.lower().split("x"))
    import warnings

    import torch
    from rich.console import Console
    from rich.table import Table
    from speed import Reading

    from camless_wild.config import TrainConfig
    from camless_wild.inference import LoadedModel
    from camless_wild.networks.model import CamLessModel, ModelOptions

    warnings.simplefilter("ignore")
    torch.manual_seed(0)
    dev = torch.device(a.device)
    cuda = dev.type == "cuda"
    x = torch.rand(a.batch, 3, h, w, device=dev)
    speed = Reading()
    rows = []
    if a.monodepth2 is not None and not cuda:
        rows.append(
            (
                "monodepth2's own depth net (R18, their decoder)",
                "eager (theirs)",
                monodepth2_depth_ms(a.monodepth2, x, a.repeats),
                None,
            )
        )
    for label, net in NETS.items():
        opts = ModelOptions(pose_encoder="resnet18", pretrained="none", **net)
        cfg = TrainConfig(width=w, height=h, model=opts)
        model = CamLessModel(opts).eval().to(dev)
        with torch.no_grad():
            ref = model.depth(x)["disp"][0]
            rows.append((label, "eager (NCHW)", _time(lambda m=model: m.depth(x), a.repeats, cuda), 0.0))
        for backend in [b for b in a.backends.split(",") if b and not (cuda and b == "onnxruntime")]:
            loaded = LoadedModel(CamLessModel(opts).eval().to(dev), cfg, Path("-"), 0, dev)
            loaded.model.load_state_dict(model.state_dict())
            loaded.use_backend(backend)
            diff = (loaded.run_depth(x)[0] - ref).abs().max().item()
            rows.append((label, f"--backend {backend}", _time(lambda m=loaded: m.run_depth(x), a.repeats, cuda), diff))
    base = rows[0][2] if a.monodepth2 is not None and not cuda else None
    t = Table(
        title=f"depth inference, {a.size}, batch {a.batch}, {a.device} ({torch.get_num_threads()} CPU threads), median of {a.repeats}"
    )
    for col in ("depth net", "how", "ms", "ref. ms", "x monodepth2", "max diff vs eager"):
        t.add_column(col)
    for label, how, ms, diff in rows:
        t.add_row(
            label,
            how,
            f"{ms:.1f}",
            f"{speed.ref(ms):.1f}",
            "-" if base is None else f"{base / ms:.2f}x",
            "-" if diff is None else f"{diff:.0e}",
        )
    t.title += f"; {speed.title()}"
    Console(width=200).print(t)


if __name__ == "__main__":
    main()
