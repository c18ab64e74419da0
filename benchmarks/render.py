"""The synthetic world's renderer: culled (each object against the rays of its projected rectangle, the default) against
every ray against every object (the plain formula), per frame, and that both give the same frames bit for bit.

    python benchmarks/render.py [--frames 10]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=10, help="frames timed per size (spread over a 100-frame street)")
    a = ap.parse_args()
    from rich.console import Console
    from rich.table import Table
    from speed import Reading

    from camless_wild.world.synth import Renderer, SynthConfig

    speed = Reading()
    t = Table(title=f"render ms/frame (2x2 supersampling + depth), {os.cpu_count()} cores {platform.machine()}")
    for col in ("size", "plain ms", "culled ms", "ref. culled ms", "speed-up", "identical"):
        t.add_column(col)
    for w, h in ((192, 64), (320, 96), (640, 192)):
        cfg = SynthConfig(width=w, height=h, frames=100, seed=0)
        culled, plain = Renderer(cfg), Renderer(cfg, cull=False)
        frames = np.linspace(0, cfg.frames - 1, a.frames).astype(int)
        same, tc, tp = True, [], []
        for i in frames:
            t0 = time.perf_counter()
            x = culled.render(int(i))
            t1 = time.perf_counter()
            y = plain.render(int(i))
            t2 = time.perf_counter()
            tc.append(t1 - t0)
            tp.append(t2 - t1)
            same &= all(np.array_equal(p, q) for p, q in zip(x, y))
        c, p = 1000 * np.median(tc), 1000 * np.median(tp)
        t.add_row(f"{w}x{h}", f"{p:.0f}", f"{c:.0f}", f"{speed.ref(c):.0f}", f"{p / c:.1f}x", str(same))
    t.title += f"; {speed.title()}"
    Console(width=200).print(t)


if __name__ == "__main__":
    sys.exit(main())
