"""monodepth2's own training step beside ours, in one run: the baseline of the model-step table.

    python benchmarks/monodepth2_step.py --monodepth2 DIR [--size 640x192] [--batch 2] [--repeats 5]

DIR is a checkout of https://github.com/nianticlabs/monodepth2 (not shipped here: its licence allows non-commercial use
only; this script imports it at run time and copies none of it). Timed is their step as their `Trainer.run_epoch` runs
it: `process_batch` (depth and pose forward, `generate_images_pred`, `compute_losses`), `zero_grad`, `backward`, Adam.
Their defaults: ResNet-18 depth and a separate ResNet-18 pose encoder on pairs, four scales, automasking, SSIM,
smoothness 1e-3, from scratch. The Trainer's constructor needs their KITTI files and writers, so the object is built
here with the attributes the constructor would set (models, optimizer, SSIM, back-projection layers), the lines
mirrored from theirs. Modules their trainer imports only for logging and data (tensorboardX, IPython, six, datasets)
are given empty stand-ins when they are not installed; nothing timed touches them. torchvision >= 0.13 takes its
ResNet constructors' arguments by keyword only: their positional `pretrained` is passed on as `weights=None`.

Then ours: benchmarks/model_step.py's monodepth2-shaped configuration in its own process, so that both rows come from
the same machine in the same minute. Each configuration runs in its own process (peak RSS is its own).

`conv GFLOP` is the work of one step's convolutions, forward and backward (conv_flops.py), the same network's in both;
`conv floor s` that work at the machine's float32 matmul rate (the GF/s read before and after: a dense matmul is the
fastest this machine computes), and `floor x monodepth2` that time against monodepth2's step: a step cannot be faster
than its convolutions at that rate, whatever else it saves.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path


def _monodepth2_trainer(root: Path, width: int, height: int, batch: int):
    import importlib

    import torch
    import torchvision.models as tvm

    for name in ("resnet18", "resnet34", "resnet50", "resnet101", "resnet152"):
        original = getattr(tvm, name)

        def compat(*args, _f=original, **kw):  # their `models.resnet18(pretrained)`; from scratch here
            if args:
                kw.setdefault("weights", None)
            return _f(**kw)

        setattr(tvm, name, compat)
    for missing in ("tensorboardX", "IPython", "six", "six.moves", "datasets"):
        try:
            importlib.import_module(missing)
        except ImportError:
            stub = types.ModuleType(missing)
            stub.SummaryWriter = stub.embed = stub.urllib = None
            sys.modules[missing] = stub
    sys.path.insert(0, str(root))
    sys.argv = [sys.argv[0], "--height", str(height), "--width", str(width), "--batch_size", str(batch)]
    sys.argv += ["--weights_init", "scratch", "--no_cuda"]
    import networks  # their package
    from layers import SSIM, BackprojectDepth, Project3D
    from options import MonodepthOptions
    from trainer import Trainer

    opt = MonodepthOptions().parse()
    t = object.__new__(Trainer)  # their constructor, less the datasets, writers and files
    t.opt = opt
    t.device = torch.device("cpu")
    t.num_scales = len(opt.scales)
    t.num_input_frames = len(opt.frame_ids)
    t.num_pose_frames = 2 if opt.pose_model_input == "pairs" else t.num_input_frames
    t.use_pose_net = True
    t.models = {
        "encoder": networks.ResnetEncoder(opt.num_layers, False),
        "pose_encoder": networks.ResnetEncoder(opt.num_layers, False, num_input_images=t.num_pose_frames),
    }
    t.models["depth"] = networks.DepthDecoder(t.models["encoder"].num_ch_enc, opt.scales)
    t.models["pose"] = networks.PoseDecoder(
        t.models["pose_encoder"].num_ch_enc, num_input_features=1, num_frames_to_predict_for=2
    )
    params = [p for m in t.models.values() for p in m.parameters()]
    t.parameters_to_train = params
    t.model_optimizer = torch.optim.Adam(params, opt.learning_rate)
    t.ssim = SSIM()
    t.backproject_depth = {s: BackprojectDepth(batch, height // 2**s, width // 2**s) for s in opt.scales}
    t.project_3d = {s: Project3D(batch, height // 2**s, width // 2**s) for s in opt.scales}
    for m in t.models.values():
        m.train()
    return t, opt


def measure_monodepth2(root: Path, width: int, height: int, batch: int, repeats: int) -> dict:
    import conv_flops
    import numpy as np
    import torch

    torch.manual_seed(0)
    t, opt = _monodepth2_trainer(root, width, height, batch)
    K = np.array([[0.58, 0, 0.5, 0], [0, 1.92, 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float32)  # their KITTI K
    inputs = {}
    for i in opt.frame_ids:
        img = torch.rand(batch, 3, height, width)
        for s in opt.scales:
            inputs[("color", i, s)] = torch.nn.functional.interpolate(img, scale_factor=0.5**s, mode="area")
        inputs[("color_aug", i, 0)] = img
    for s in opt.scales:
        k = K.copy()
        k[0, :] *= width // 2**s
        k[1, :] *= height // 2**s
        inputs[("K", s)] = torch.from_numpy(k)[None].repeat(batch, 1, 1)
        inputs[("inv_K", s)] = torch.from_numpy(np.linalg.pinv(k))[None].repeat(batch, 1, 1)
    times = []
    for i in range(repeats + 2):  # 2 warm-up steps
        t0 = time.perf_counter()
        outputs, losses = t.process_batch(dict(inputs))
        t.model_optimizer.zero_grad()
        losses["loss"].backward()
        t.model_optimizer.step()
        if i >= 2:
            times.append(time.perf_counter() - t0)
    with conv_flops.counting() as flops:
        t.process_batch(dict(inputs))  # one more forward, untimed: its convolutions' work
    return {
        "conv_gflop": (flops["forward"] + flops["backward"]) / 1e9,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "params_m": sum(p.numel() for p in t.parameters_to_train) / 1e6,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "threads": torch.get_num_threads(),
    }


OURS = "monodepth2-shaped (R18/R18, nearest, no unc., given K)"  # the row of model_step.CONFIGS it is compared with
ROW_KEYS = ("median_s", "min_s", "params_m", "peak_rss_mib", "conv_gflop")  # what the table reads of each row


def measure_ours(common: list[str]) -> dict:
    """benchmarks/model_step.py's OURS configuration in its own process (its JSON line)."""
    ours = Path(__file__).with_name("model_step.py")
    r = subprocess.run([sys.executable, str(ours), "--child", OURS, *common], capture_output=True, text=True)
    if r.returncode:
        sys.exit(f"error: our step failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--monodepth2", type=Path, required=True, help="a checkout of nianticlabs/monodepth2")
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    w, h = map(int, a.size.lower().split("x"))
    if a.child:
        print(json.dumps(measure_monodepth2(a.monodepth2.resolve(), w, h, a.batch, a.repeats)))
        return
    if not (a.monodepth2 / "trainer.py").is_file():
        sys.exit(
            f"error: {a.monodepth2} is not a monodepth2 checkout (no trainer.py); git clone nianticlabs/monodepth2"
        )
    from rich.console import Console
    from rich.table import Table
    from speed import Reading

    speed = Reading()
    common = ["--size", a.size, "--batch", str(a.batch), "--repeats", str(a.repeats)]
    rows = []
    r = subprocess.run(
        [sys.executable, __file__, "--child", "--monodepth2", str(a.monodepth2), *common],
        capture_output=True,
        text=True,
    )
    if r.returncode:
        sys.exit(f"error: monodepth2's step failed:\n{r.stderr[-2000:]}")
    rows.append(
        ("monodepth2's own code (R18/R18, separate pose, their trainer's step)", json.loads(r.stdout.split("\n")[-2]))
    )
    rows.append(("camless " + OURS, measure_ours(common)))
    t = Table(
        title=f"training step (forward+loss+backward+Adam), {a.size}, batch {a.batch}, CPU, median of {a.repeats}"
    )
    cols = ("code", "params (M)", "median s/step", "ref. s/step", "min s/step", "x monodepth2", "conv GFLOP")
    for col in (*cols, "conv floor s", "floor x monodepth2", "peak RSS MiB"):
        t.add_column(col)
    base = rows[0][1]["median_s"]
    for label, m in rows:
        floor = m["conv_gflop"] / speed.gflops  # the convolutions' work at the machine's matmul rate
        t.add_row(
            label,
            f"{m['params_m']:.1f}",
            f"{m['median_s']:.2f}",
            f"{speed.ref(m['median_s']):.2f}",
            f"{m['min_s']:.2f}",
            f"{m['median_s'] / base:.2f}",
            f"{m['conv_gflop']:.1f}",
            f"{floor:.2f}",
            f"{floor / base:.2f}",
            f"{m['peak_rss_mib']:.0f}",
        )
    t.title += f"; {speed.title()}"
    Console(width=200).print(t)


if __name__ == "__main__":
    main()
