"""How strongly does the photometric loss pin down the focal lengths on the synthetic street? No networks involved.

    python benchmarks/k_observability.py [--yaw A --pitch A --roll A] [--pairs 9] [--fit-steps 150]

For target frames of a rendered street (192x64), with the TRUE depth and the pose re-fitted by Adam for each camera
(the pose can absorb part of a wrong K, e.g. a rotation scaled by f/f'), prints
1. the best photometric error (pe, docs/method.md eq. 1) with fx or fy scaled by 0.6 ... 1.5 (the loss landscape), and
2. the gradient of pe w.r.t. (fx/W, fy/H) at the paper's init (0.5, 0.5) and at 0.9 / 1.1 x the truth, with the true
   pose and with the re-fitted one: the fraction of targets where it points towards the truth.
Focal lengths are observable only through rotation: raise --yaw/--pitch/--roll to see the landscape sharpen.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    from camless_wild.world.synth import Renderer, SynthConfig

    for axis in ("yaw", "pitch", "roll"):
        ap.add_argument(
            f"--{axis}", type=float, default=getattr(SynthConfig, f"{axis}_amplitude"), help=f"{axis} amplitude (rad)"
        )
    ap.add_argument("--pairs", type=int, default=9)
    ap.add_argument("--fit-steps", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    from rich.console import Console
    from rich.table import Table

    from camless_wild import geometry as G
    from camless_wild.losses import photometric_error

    cfg = SynthConfig(
        frames=4 * a.pairs + 4, seed=a.seed, yaw_amplitude=a.yaw, pitch_amplitude=a.pitch, roll_amplitude=a.roll
    )
    rend = Renderer(cfg)
    targets = list(range(2, 4 * a.pairs + 2, 4))
    img, dep = {}, {}
    for i in sorted(set(targets) | {t + 1 for t in targets}):
        rgb, d, _ = rend.render(i)
        img[i] = torch.tensor(rgb).permute(2, 0, 1)[None].float() / 255
        d = torch.tensor(d)[None, None]
        dep[i] = torch.where(d > 0, d, torch.full_like(d, 1000.0))  # sky: far away
    H, W = cfg.height, cfg.width
    truth = torch.tensor([cfg.K_norm], dtype=torch.float32)

    def fit(kn0: torch.Tensor, t: int, steps: int) -> tuple[float, np.ndarray]:
        """pe after `steps` Adam steps on the pose (true depth, K fixed), and d pe / d K there."""
        s = t + 1
        T0 = torch.tensor(np.linalg.inv(rend.poses[s]) @ rend.poses[t], dtype=torch.float32)[None]
        aa = G.matrix_to_axis_angle(T0[:, :3, :3]).clone().requires_grad_(True)
        tr = T0[:, :3, 3].clone().requires_grad_(True)
        opt = torch.optim.Adam([aa, tr], lr=2e-3)
        kn = kn0.clone().requires_grad_(True)
        for k in range(steps + 1):
            K, iK = G.intrinsics_matrix(kn, H, W), G.inverse_intrinsics_matrix(kn, H, W)
            loss = photometric_error(
                G.warp(img[s], dep[t], G.transformation_from_parameters(aa, tr), K, iK), img[t]
            ).mean()
            opt.zero_grad()
            kn.grad = None
            loss.backward()
            if k < steps:
                opt.step()
        return float(loss.detach()), kn.grad[0].numpy()

    console = Console()
    land = Table(
        title=f"best pe over {len(targets)} pairs, pose re-fitted ({a.fit_steps} steps), true depth; "
        f"yaw/pitch/roll {a.yaw:g}/{a.pitch:g}/{a.roll:g} rad"
    )
    for c in ("K scale", "fx scaled: pe", "rise", "fy scaled: pe", "rise"):
        land.add_column(c)
    rows = {}
    for sc in (0.6, 0.8, 0.9, 1.0, 1.1, 1.25, 1.5):
        for j in (0, 1):
            kn = truth.clone()
            kn[0, j] *= sc
            rows[(sc, j)] = float(np.mean([fit(kn, t, a.fit_steps)[0] for t in targets]))
    for sc in (0.6, 0.8, 0.9, 1.0, 1.1, 1.25, 1.5):
        cells = []
        for j in (0, 1):
            v, base = rows[(sc, j)], rows[(1.0, j)]
            cells += [f"{v:.5f}", f"{100 * (v / base - 1):+.2f} %"]
        land.add_row(f"x{sc:g}", *cells)
    console.print(land)

    grad = Table(
        title="-d pe / d K (positive: towards larger focal length); share of targets pointing towards the truth"
    )
    for c in ("K", "pose", "fx/W: -grad", "towards truth", "fy/H: -grad", "towards truth"):
        grad.add_column(c)
    for name, kn in (
        ("init (0.5, 0.5)", torch.tensor([[0.5, 0.5, *truth[0, 2:].tolist()]])),
        ("0.9 x truth", truth * torch.tensor([[0.9, 0.9, 1, 1]])),
        ("1.1 x truth", truth * torch.tensor([[1.1, 1.1, 1, 1]])),
    ):
        for steps, pname in ((0, "true"), (a.fit_steps, "re-fitted")):
            g = -np.array([fit(kn, t, steps)[1] for t in targets])
            sign = np.sign(truth[0, :2].numpy() - kn[0, :2].numpy())
            grad.add_row(
                name,
                pname,
                f"{g[:, 0].mean():+.4f}",
                f"{np.mean(np.sign(g[:, 0]) == sign[0]):.0%}",
                f"{g[:, 1].mean():+.4f}",
                f"{np.mean(np.sign(g[:, 1]) == sign[1]):.0%}",
            )
    console.print(grad)
    return 0


if __name__ == "__main__":
    sys.exit(main())
