"""Run under torchrun by test_train.py: a few DDP steps, then every rank writes its parameters. Mode `net`: the paper's
camera net; mode `refine`: --camera video with one focal length for every video and --refine-focal from the first step
(the per-video scales are outside the DDP module: the trainer averages their gradient itself)."""

import sys
from pathlib import Path

import torch

from camless_wild.config import configure
from camless_wild.train.trainer import Trainer


def main() -> None:
    data, out, mode = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
    camera = (
        dict(camera="net")
        if mode == "net"
        else dict(camera="video", focal=0.9, refine_focal=True, refine_focal_warmup=0, refine_focal_lr=1e-2)
    )
    cfg = configure(
        data=[f"wild={data}"],
        mix="wild",
        width=192,
        height=64,
        batch_size=2,
        encoder="resnet18",
        pose_encoder="resnet18",
        pretrained="none",
        **camera,
        steps=3,
        workers=0,
        log_every=1,
    )
    t = Trainer(cfg, out / "run", device="cpu")
    t.fit()
    params = {n: p.detach() for n, p in t.model.named_parameters()}  # buffers (BN statistics) stay per rank
    if t.refinement is not None:
        params["refinement.log_scale"] = t.refinement.log_scale.detach()
    torch.save(params, out / f"rank{t.info.rank}.pt")
    from camless_wild.train.distributed import cleanup

    cleanup()


if __name__ == "__main__":
    main()
