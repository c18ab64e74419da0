"""Radial distortion (lens.py) against hand computations, and the renderer's lens against its pinhole: a street seen
through k1 and undistorted with lens.undistortion_maps is the pinhole street."""

import math
from dataclasses import replace

import numpy as np
import pytest

from camless_wild.camera import lens
from camless_wild.errors import ConfigError
from camless_wild.world.synth import Renderer, SynthConfig


def test_distort_by_hand_and_undistort_inverts_it():
    # x_u = (0.3, 0.4): r^2 = 0.25; k1 -0.2, k2 0.04: factor 1 - 0.05 + 0.0025 = 0.9525
    xd, yd = lens.distort(np.array(0.3), np.array(0.4), -0.2, 0.04)
    assert float(xd) == pytest.approx(0.3 * 0.9525) and float(yd) == pytest.approx(0.4 * 0.9525)
    x, y = np.meshgrid(np.linspace(-0.7, 0.7, 57), np.linspace(-0.3, 0.3, 23))
    for k1, k2 in ((-0.25, 0.0), (-0.1, 0.0), (0.12, 0.02), (-0.2, 0.03)):
        xu, yu = lens.undistort(*lens.distort(x, y, k1, k2), k1, k2)
        assert np.abs(xu - x).max() < 1e-12 and np.abs(yu - y).max() < 1e-12
    xu, yu = lens.undistort(x, y, 0.0)
    assert np.array_equal(xu, x) and np.array_equal(yu, y)


def test_the_monotone_radius_by_hand():
    # r_d = r (1 + k1 r^2): d/dr = 1 + 3 k1 r^2 = 0 at r = sqrt(-1 / (3 k1)); r_d there = 2/3 of it
    assert lens.monotone_radius(-0.25) == pytest.approx(math.sqrt(4 / 3))
    assert lens.max_distorted_radius(-0.25) == pytest.approx(math.sqrt(4 / 3) * (1 - 0.25 * 4 / 3))
    assert math.isinf(lens.monotone_radius(0.1)) and math.isinf(lens.monotone_radius(0.0))
    # k2: 5 k2 s^2 + 3 k1 s + 1 = 0 with k1 -0.3, k2 0.02: s = (0.9 -+ sqrt(0.81 - 0.4)) / 0.2, the smaller root
    s = (0.9 - math.sqrt(0.41)) / 0.2
    assert lens.monotone_radius(-0.3, 0.02) == pytest.approx(math.sqrt(s))
    # a frame 640 wide at f/W 0.9: corner radius sqrt(320^2 + 96^2) / 576 (plus half a pixel)
    r = lens.frame_radius(640, 192, 576.0, 319.5, 95.5)
    assert r == pytest.approx(math.hypot(320, 96) / 576)
    assert lens.covers_frame(-0.25, 0.0, 640, 192, 576.0, 319.5, 95.5)
    assert not lens.covers_frame(-1.2, 0.0, 640, 192, 576.0, 319.5, 95.5)


def test_a_lens_that_folds_inside_the_frame_is_refused():
    with pytest.raises(ConfigError, match="folds back"):
        SynthConfig(width=640, height=192, fx_norm=0.5, k1=-0.6).validate()


def test_the_renderers_lens_undistorted_is_its_pinhole():
    base = replace(SynthConfig(), width=320, height=96, frames=3, seed=11, fx_norm=0.8, cx_norm=0.5, cy_norm=0.5)
    bent = replace(base, k1=-0.25)
    bent.validate()
    img_p, depth_p, _ = Renderer(base).render(1)
    img_b, depth_b, _ = Renderer(bent).render(1)
    assert np.abs(img_b.astype(int) - img_p.astype(int)).mean() > 5  # the lens moves the picture
    fx, _, cx, cy = bent.K_norm
    maps = lens.undistortion_maps((320, 96), fx * 320, cx * 320, cy * 96, bent.k1)
    back = lens.undistort_image(img_b, maps)
    # bilinear resampling of a textured picture: compare on the smooth, inner part, per channel level
    inner = (slice(8, -8), slice(16, -16))
    diff = np.abs(back.astype(int) - img_p.astype(int))[inner]
    assert np.median(diff) <= 3 and diff.mean() < 6
    # depth: camera z along each pixel's undistorted ray; the centre pixel sees the same point through both lenses
    assert depth_b[48, 160] == pytest.approx(depth_p[48, 160], rel=1e-3)


def test_the_lens_culling_is_the_plain_formula():
    cfg = replace(SynthConfig(), width=160, height=64, frames=3, seed=3, fx_norm=0.7, k1=-0.2, bonnet=0.2, overlay=True)
    a = Renderer(cfg).render(2)
    b = Renderer(cfg, cull=False).render(2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_eval_undistorts_each_video_with_the_lens_it_was_trained_on():
    """eval's lens per shard (protocols.shard_lens) by hand: the run's camera of a video it trained on, else the data's
    (--camera given) or the shard's determined radial self-calibration; none for --lens pinhole, the camera net and a
    pinhole lens. The bent street's depth undistorted with nearest sampling is the pinhole street's depth."""
    from types import SimpleNamespace as NS

    from camless_wild.camera.video_cameras import centred_K
    from camless_wild.eval.protocols import _undistorter, run_lens, shard_lens

    cam = {"status": "determined", "lens": "radial", "k1": -0.2, "f_norm": 0.8, "principal_point_from": "centre"}
    shard = NS(metadata_K=(0.9, 3.0, 0.5, 0.5), metadata_k1=-0.25, video_camera=cam, size=(320, 96))
    cfg = lambda camera="video", lens="video": NS(model=NS(camera=camera, lens=lens))  # noqa: E731
    trained = NS(K_norm=(0.7, 7 / 3, 0.5, 0.5), k1=-0.1)
    assert shard_lens(cfg(), shard, trained) == ((0.7, 7 / 3, 0.5, 0.5), -0.1)
    assert shard_lens(cfg(), shard) == (centred_K(0.8, (320, 96)), -0.2)  # its principal point: the centre
    assert shard_lens(cfg("given"), shard) == ((0.9, 3.0, 0.5, 0.5), -0.25)
    assert shard_lens(cfg(lens="pinhole"), shard, trained) is None
    assert shard_lens(cfg("net"), shard) is None
    assert shard_lens(cfg(), NS(**{**vars(shard), "video_camera": {**cam, "lens": "pinhole"}})) is None
    held_out = NS(**{**vars(shard), "video_camera": {**cam, "status": "undetermined"}})
    assert shard_lens(cfg(), held_out) is None
    one = run_lens(NS(videos=[trained]))
    assert one == ((0.7, round(7 / 3, 6), 0.5, 0.5), -0.1) and shard_lens(cfg(), held_out, None, one) == one
    assert run_lens(NS(videos=[trained, NS(K_norm=(0.6, 2.0, 0.5, 0.5), k1=-0.1)])) is None  # two cameras

    base = replace(SynthConfig(), width=320, height=96, frames=3, seed=11, fx_norm=0.8, cx_norm=0.5, cy_norm=0.5)
    bent = replace(base, k1=-0.25)
    _, depth_p, _ = Renderer(base).render(1)
    _, depth_b, _ = Renderer(bent).render(1)
    back = _undistorter((bent.K_norm, bent.k1), (320, 96))(depth_b, 0)  # 0: cv2.INTER_NEAREST
    assert set(np.unique(back)) <= set(np.unique(depth_b))  # nearest sampling: only depths the shard holds
    inner = (slice(8, -8), slice(16, -16))
    close = np.isclose(back[inner], depth_p[inner], rtol=0.02)
    assert close.mean() > 0.9  # a pixel off at depth edges only
    assert np.isclose(depth_b[inner], depth_p[inner], rtol=0.02).mean() < close.mean() - 0.05  # the lens moved them
    assert _undistorter(None, (320, 96))(depth_b) is depth_b


def test_colmap_keypoints_undistorted_by_hand():
    """feature_store.undistort_keypoints: COLMAP's corner convention (centres at +0.5) in and out, the shape kept, the
    keypoints that land outside the frame dropped."""
    from camless_wild.camera.feature_store import undistort_keypoints

    f, pp, k1 = 400.0, (319.5, 95.5), -0.2
    # x_u = 0.3, y_u = -0.1: r^2 = 0.1, factor 1 - 0.02 = 0.98 -> x_d 0.294, y_d -0.098
    inside = [f * 0.294 + pp[0] + 0.5, f * -0.098 + pp[1] + 0.5, 1.5, 0.1, -0.1, 1.5]
    centre = [pp[0] + 0.5, pp[1] + 0.5, 2.0, 0.0, 0.0, 2.0]
    corner = [0.0, 0.0, 1.0, 0.0, 0.0, 1.0]  # barrel: the frame's corner lands further out, outside it
    out, keep = undistort_keypoints(np.array([inside, corner, centre], np.float32), (640, 192), f, pp, k1)
    assert keep.tolist() == [0, 2]
    assert out[0, :2] == pytest.approx([f * 0.3 + pp[0] + 0.5, f * -0.1 + pp[1] + 0.5], abs=1e-3)
    assert out[1, :2] == pytest.approx(centre[:2]) and np.array_equal(out[:, 2:], np.float32([inside[2:], centre[2:]]))
    assert out.dtype == np.float32
