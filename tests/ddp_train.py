"""Run under torchrun by test_train.py: a few DDP steps, then every rank writes its parameters."""

import sys
from pathlib import Path

import torch

from camless_wild.config import configure
from camless_wild.train.trainer import Trainer


def main() -> None:
    data, out = sys.argv[1], Path(sys.argv[2])
    cfg = configure(
        data=[f"wild={data}"],
        mix="wild",
        width=192,
        height=64,
        batch_size=2,
        encoder="resnet18",
        pose_encoder="resnet18",
        pretrained="none",
        camera="net",
        steps=3,
        workers=0,
        log_every=1,
    )
    t = Trainer(cfg, out / "run", device="cpu")
    t.fit()
    torch.save(
        {n: p.detach() for n, p in t.model.named_parameters()}, out / f"rank{t.info.rank}.pt"
    )  # buffers (BN statistics) stay per rank
    from camless_wild.train.distributed import cleanup

    cleanup()


if __name__ == "__main__":
    main()
