"""What never moves (static_mask.py): found on frames made by hand and on a rendered street with a bonnet and an
overlay; kept out of the photometric loss (losses.total_loss's valid) by hand."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from camless_wild.losses import LossOptions, total_loss
from camless_wild.static_mask import find_static
from camless_wild.world.car import bonnet_mask, overlay_box
from camless_wild.world.synth import Renderer, SynthConfig


def moving_frames(n=30, h=48, w=96, seed=0):
    """Textured frames that slide 3 px a frame, a static textured band in the bottom 10 rows and a flat sky on top."""
    rng = np.random.default_rng(seed)
    world = (rng.random((h, w + 3 * n)) * 255).astype(np.uint8)
    band = (rng.random((10, w)) * 255).astype(np.uint8)
    frames = []
    for i in range(n):
        f = world[:, 3 * i : 3 * i + w].copy()
        f[:8] = 200  # a uniform sky: it does not change either, but it is scene
        f[-10:] = band
        frames.append(f)
    return frames


def test_the_static_band_is_found_and_the_flat_sky_is_not():
    frames = moving_frames()
    m = find_static(lambda i: frames[i], len(frames))
    assert m is not None and m.shape == (48, 96)
    assert m[-10:].all()  # the band
    assert not m[:8].any()  # the sky: static but without texture
    assert m[10:-12].mean() < 0.02  # the moving scene (the mask reaches 2 px over the band's edge)


def test_a_camera_that_stands_still_has_no_static_part():
    frames = [moving_frames()[0]] * 20
    assert find_static(lambda i: frames[i], len(frames)) is None


def test_the_bonnet_and_the_overlay_of_the_renderer_are_found():
    cfg = replace(SynthConfig(), width=192, height=64, frames=24, seed=5, bonnet=0.2, overlay=True, supersample=1)
    r = Renderer(cfg)
    gray = [r.render(i)[0].mean(2).astype(np.uint8) for i in range(cfg.frames)]
    m = find_static(lambda i: gray[i], len(gray))
    truth = bonnet_mask(192, 64, 0.2)
    assert m is not None and m[truth].mean() > 0.95
    x, y, bw, bh = overlay_box(192, 64)
    assert m[y : y + bh, x : x + bw].mean() > 0.9
    scene = ~truth
    scene[max(0, y - 3) : y + bh + 3, max(0, x - 3) : x + bw + 3] = False
    assert m[scene].mean() < 0.05


def test_the_loss_leaves_out_what_is_not_valid_by_hand():
    g = torch.Generator().manual_seed(0)
    t = torch.rand(1, 3, 16, 24, generator=g)
    src = {-1: torch.rand(1, 3, 16, 24, generator=g), 1: torch.rand(1, 3, 16, 24, generator=g)}
    warped = [{k: torch.rand(1, 3, 16, 24, generator=g) for k in (-1, 1)}]
    disp = [torch.rand(1, 1, 16, 24, generator=g)]
    opts = replace(LossOptions(), automask=False, smoothness_weight=0.0)
    full = total_loss(t, src, warped, disp, [None], opts, kernels="reference")
    valid = torch.ones(1, 1, 16, 24)
    valid[..., 8:, :] = 0
    half = total_loss(t, src, warped, disp, [None], opts, kernels="reference", valid=valid)
    ones = total_loss(t, src, warped, disp, [None], opts, kernels="reference", valid=torch.ones(1, 1, 16, 24))
    assert ones.total.item() == full.total.item()
    zero = total_loss(t, src, warped, disp, [None], opts, kernels="reference", valid=torch.zeros(1, 1, 16, 24))
    assert zero.total.item() == 0.0
    assert 0 < half.total.item() < full.total.item()
    top = total_loss(
        t[..., :8, :],
        {k: v[..., :8, :] for k, v in src.items()},
        [{k: v[..., :8, :] for k, v in warped[0].items()}],
        [disp[0][..., :8, :]],
        [None],
        opts,
        kernels="reference",
    )
    # SSIM's windows reach one row over the edge: the top half alone differs from the masked whole only there
    assert half.total.item() == pytest.approx(top.total.item() / 2, rel=0.1)


def test_colmap_takes_no_feature_where_the_bonnet_never_moves(tmp_path):
    """Real pycolmap (feature_store.FrameStore with the static mask): SIFT keypoints everywhere on the moving scene,
    none on the bonnet and the overlay; without the mask the textured bonnet gets some."""
    import sqlite3

    import cv2

    from camless_wild.camera.feature_store import FrameStore

    cfg = replace(SynthConfig(), width=320, height=96, frames=2, seed=5, bonnet=0.25, overlay=True, supersample=1)
    r = Renderer(cfg)
    frames = [cv2.imencode(".jpg", r.render(i)[0][..., ::-1])[1].tobytes() for i in range(2)]
    still = bonnet_mask(320, 96, 0.25)
    x, y, bw, bh = overlay_box(320, 96)
    still[y : y + bh, x : x + bw] = True

    def keypoints(mask):
        with FrameStore(lambda i: frames[i], (320, 96), range(2), threads=1, mask=mask) as store:
            store.extract(range(2))
            with sqlite3.connect(store.db) as db:
                rows = db.execute("select rows, cols, data from keypoints").fetchall()
        return np.concatenate([np.frombuffer(d, np.float32).reshape(n, c)[:, :2] for n, c, d in rows])

    def on_still(xy):
        px = np.clip(np.floor(xy).astype(int), 0, [319, 95])
        return still[px[:, 1], px[:, 0]]

    masked, plain = keypoints(still), keypoints(None)
    assert len(masked) > 100 and not on_still(masked).any()
    assert on_still(plain).sum() > 10  # the mask is what keeps them off
