"""The synthetic world: analytic road depth, consistent poses (library warping), faithful mp4, seeds, and ingest with ground truth."""

import sys
from pathlib import Path

import av
import cli_runner
import h5py
import numpy as np
import pytest
import torch

from camless_wild import geometry as g
from camless_wild.data import sidecar
from camless_wild.data.frames import decode_jpeg, plan_width_crop
from camless_wild.data.ingest import IngestOptions, make_shard
from camless_wild.data.sources import expand_sources
from camless_wild.losses import photometric_error
from camless_wild.world.street import CAM_HEIGHT, GROUND, SKY, Noise, PixelGrid
from camless_wild.world.synth import Renderer, SynthConfig, write_synthetic

CAMLESS = str(Path(sys.executable).with_name("camless"))


def plain_noise(table: np.ndarray, u: np.ndarray, v: np.ndarray, scale: float, octaves: int) -> np.ndarray:
    """Value noise as first written: bilinear with smoothstep on the periodic lattice `table` [S, S], indexed [j, i]."""
    size = len(table)
    total = np.zeros(u.shape, np.float32)
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        s = scale / (2**o)
        x, y = u / s, v / s
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        i0 = x0.astype(np.int64) % size
        j0 = (y0.astype(np.int64) + 37 * o) % size
        i1, j1 = (i0 + 1) % size, (j0 + 1) % size
        a = table[j0, i0] * (1 - fx) + table[j0, i1] * fx
        b = table[j1, i0] * (1 - fx) + table[j1, i1] * fx
        total += amp * (a * (1 - fy) + b * fy)
        norm += amp
        amp *= 0.5
    return total / norm


@pytest.mark.parametrize("size", [256, 100])
def test_value_noise_gives_the_plain_formulas_bits(size):
    rng = np.random.default_rng(3)
    noise = Noise(np.random.default_rng(0), size)
    u = np.concatenate([rng.uniform(-2000, 2000, 20000), rng.uniform(-3, 3, 5000), np.arange(-600, 600, 0.25)])
    v = rng.permutation(u) + 0.5
    for scale, octaves in [(1.5, 4), (0.25, 2), (2.0, 4), (1.0, 1), (0.8, 3)]:
        assert np.array_equal(noise(u, v, scale, octaves), plain_noise(noise.table, u, v, scale, octaves))


def test_road_depth_is_the_analytic_plane_intersection():
    # a level camera (no yaw, pitch, roll): on the road, depth = (h - y_cam) * fy / (v - cy), whatever the column
    cfg = SynthConfig(width=160, height=64, frames=3, seed=2, yaw_amplitude=0, pitch_amplitude=0, roll_amplitude=0)
    r = Renderer(cfg)
    _, depth, kind = r.render(1)
    fy, cy = cfg.K[1, 1], cfg.K[1, 2]
    h = CAM_HEIGHT - r.poses[1, 1, 3]
    v = np.arange(cfg.height)[:, None].repeat(cfg.width, 1)
    road = kind == GROUND
    assert road.sum() > 1000
    assert np.allclose(depth[road], h * fy / (v[road] - cy), rtol=1e-5)
    assert (depth[kind == SKY] == 0).all() and (kind == SKY).any()
    # a turning, pitching, rolling camera: the ray-plane intersection for every road pixel
    cfg2 = SynthConfig(width=160, height=64, frames=30, seed=2)
    r2 = Renderer(cfg2)
    _, depth2, kind2 = r2.render(17)
    R, c = r2.poses[17, :3, :3], r2.poses[17, :3, 3]
    u = np.arange(cfg2.width)[None, :].repeat(cfg2.height, 0)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cfg2.K).T
    dy = (rays @ R.T)[..., 1]
    m = kind2 == GROUND
    assert np.allclose(depth2[m], (CAM_HEIGHT - c[1]) / dy[m], rtol=1e-6)


def test_poses_depth_and_K_are_consistent_under_the_library_warp():
    cfg = SynthConfig(width=192, height=64, frames=8, seed=1)
    r = Renderer(cfg)
    K = torch.tensor(cfg.K)[None]
    for i in (1, 5):
        tgt_img, tgt_depth, _ = r.render(i + 1)
        src_img, src_depth, _ = r.render(i)
        T = torch.tensor(np.linalg.inv(r.poses[i]) @ r.poses[i + 1])[None]  # target (t+1) -> source (t)
        tgt = torch.tensor(tgt_img).permute(2, 0, 1)[None].double() / 255
        src = torch.tensor(src_img).permute(2, 0, 1)[None].double() / 255
        depth = torch.tensor(tgt_depth).double()[None, None]
        warped = g.warp(src, depth.clamp_min(1e-3), T, K, align_corners=True)
        pts = g.backproject(depth.clamp_min(1e-3), torch.linalg.inv(K))
        uv, z = g.project(pts, K, T)
        grid = g.pixels_to_grid(uv, 64, 192, True)
        seen = torch.nn.functional.grid_sample(
            torch.tensor(src_depth).double()[None, None], grid, mode="nearest", align_corners=True
        )
        z = z.reshape(1, 1, 64, 192)
        inside = ((uv[:, 0] >= 0) & (uv[:, 0] <= 191) & (uv[:, 1] >= 0) & (uv[:, 1] <= 63)).reshape(1, 1, 64, 192)
        visible = inside & (depth > 0) & ((seen - z).abs() < 0.05 * z)  # not occluded in the source
        assert visible.float().mean() > 0.7
        # geometry: the source camera's own ray through the projected point hits the same 3D point
        Ps = (T[0, :3, :3] @ pts[0] + T[0, :3, 3:]).numpy().T
        vv = visible.reshape(-1).numpy()
        t, _, _, _ = r.world.intersect(r.poses[i][:3, 3], (Ps / Ps[:, 2:3]) @ r.poses[i][:3, :3].T)
        assert np.mean(np.abs(t[vv] - Ps[vv, 2]) < 1e-5 * Ps[vv, 2]) > 0.995
        # photometry: the warp reproduces the target up to texture resampling
        pe, ident = photometric_error(warped, tgt), photometric_error(src, tgt)
        assert pe[visible].median() < 0.04
        assert pe[visible].mean() < 0.4 * ident[visible].mean()


def test_mp4_round_trip_and_seeds(tmp_path):
    cfg = SynthConfig(width=128, height=64, frames=6, seed=5)
    mp4, npz = write_synthetic(tmp_path, cfg)
    r = Renderer(cfg)
    with av.open(str(mp4)) as c:
        decoded = [f.to_ndarray(format="rgb24").astype(np.float32) for f in c.decode(video=0)]
    assert len(decoded) == 6
    for i, d in enumerate(decoded):
        ref = r.render(i)[0].astype(np.float32)
        mse = ((d - ref) ** 2).mean()
        assert 10 * np.log10(255**2 / mse) > 35  # PSNR: H.264 4:4:4 at crf 12 (39 dB measured)
    z = np.load(npz)
    assert z["depth"].shape == (6, 64, 128) and z["poses"].shape == (6, 4, 4)
    assert np.allclose(z["K_normalized"], cfg.K_norm) and np.allclose(z["depth"][3], r.render(3)[1])
    same = Renderer(SynthConfig(width=128, height=64, frames=6, seed=5))
    other = Renderer(SynthConfig(width=128, height=64, frames=6, seed=6))
    assert np.array_equal(same.render(4)[0], r.render(4)[0]) and np.array_equal(same.poses, r.poses)
    assert not np.array_equal(other.render(4)[0], r.render(4)[0])


def test_culled_rendering_equals_every_ray_against_every_object():
    """The renderer tests each object only against the rays of its projected rectangle; the plain formula (every ray
    against every object) must give the same image, depth and surfaces bit for bit, also with objects beside and behind
    the camera (passing boxes, the facades at the turns) and with another lens."""
    for cfg in (
        SynthConfig(width=128, height=48, frames=120, seed=11),
        SynthConfig(width=96, height=64, frames=60, seed=4, fx_norm=0.25),
    ):
        culled, plain = Renderer(cfg), Renderer(cfg, cull=False)
        for i in range(0, cfg.frames, 7):
            for a, b in zip(culled.render(i), plain.render(i)):
                assert np.array_equal(a, b), (cfg, i)
    # the culling by hand: wholly behind the camera -> none; across the camera plane -> the rectangle of its part in
    # front: the cut at z = 0+ projects to infinity towards (-3/7, -3/7) (the segment's point at z = 0), so from the
    # image's corner (0, 0) to the projection of the corner ahead (1, 1, 5), one pixel of margin; off the image -> none
    grid = PixelGrid(cfg.K, np.eye(3), cfg.width, cfg.height)
    across = np.array([[[-1.0, -1.0, -2.0], [1.0, 1.0, 5.0]]])
    behind, aside = across - [0, 0, 10.0], np.array([[[50.0, 0.0, 5.0], [60.0, 1.0, 6.0]]])
    u1, v1 = cfg.K[0, 2] + cfg.K[0, 0] * 0.2, cfg.K[1, 2] + cfg.K[1, 1] * 0.2
    cut = grid.candidates(np.concatenate([across, behind, aside]), np.zeros(3))
    assert [len(c) for c in cut] == [(int(np.ceil(u1)) + 2) * (int(np.ceil(v1)) + 2), 0, 0]
    assert cut[0].max() == (int(np.ceil(v1)) + 1) * 96 + int(np.ceil(u1)) + 1  # the far corner of the rectangle
    sets = PixelGrid(cfg.K, np.eye(3), cfg.width, cfg.height, sets=3).candidates(across, np.zeros(3))[0]
    assert np.array_equal(sets, np.concatenate([cut[0] + k * 96 * 64 for k in range(3)]))  # each sub-pixel set alike
    (ahead,) = grid.candidates(np.array([[[0.0, 0.0, 10.0], [0.5, 0.25, 10.0]]]), np.zeros(3))
    u, v = cfg.K[0, 2] + cfg.K[0, 0] * np.array([0, 0.05]), cfg.K[1, 2] + cfg.K[1, 1] * np.array([0, 0.025])
    assert set(ahead % 96) == set(range(int(u[0]) - 1, int(np.ceil(u[1])) + 2))
    assert set(ahead // 96) == set(range(int(v[0]) - 1, int(np.ceil(v[1])) + 2))


def test_the_same_world_encodes_to_the_same_bytes(tmp_path):
    """write_synthetic is reproducible, whatever ran before in the process (x264's macroblock tree read uninitialised
    memory: three encodes of one world decoded to three different videos, and calibrate --fit's test moved by 40 %)."""
    cfg = SynthConfig(width=192, height=64, frames=30, seed=7)
    first, _ = write_synthetic(tmp_path / "a", cfg)
    write_synthetic(tmp_path / "b", SynthConfig(width=96, height=64, frames=30, seed=3))  # other heap contents
    again, _ = write_synthetic(tmp_path / "c", cfg)
    assert first.read_bytes() == again.read_bytes()


def test_synth_then_ingest_carries_the_ground_truth(tmp_path):
    r = cli_runner.run(
        [
            CAMLESS,
            "synth",
            "--out",
            str(tmp_path / "video"),
            "--frames",
            "14",
            "--size",
            "256x96",
            "--seed",
            "4",
            "--pitch",
            "0.05",
            "--roll",
            "0.04",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    r = cli_runner.run(
        [
            CAMLESS,
            "ingest",
            str(tmp_path / "video"),
            "--out",
            str(tmp_path / "data"),
            "--size",
            "192x64",
            "--calibrate",
            "off",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    shard = next((tmp_path / "data" / "shards").glob("*.h5"))
    cfg = SynthConfig(width=256, height=96, frames=14, seed=4, pitch_amplitude=0.05, roll_amplitude=0.04)
    rend = Renderer(cfg)
    with h5py.File(shard, "r") as f:
        assert f.attrs["kind"] == "synthetic"
        # hand: width 256 -> 192 (s = 0.75), 96 rows -> 72, centre crop from row 4; pixel centres: u -> s(u + 1/2) - 1/2
        fx, fy, cx, cy = cfg.K_norm
        assert tuple(f.attrs["intrinsics_normalized"]) == pytest.approx(
            (
                fx * 256 * 0.75 / 192,
                fy * 96 * 0.75 / 64,
                (0.75 * (cx * 256 + 0.5) - 0.5) / 192,
                (0.75 * (cy * 96 + 0.5) - 0.5 - 4) / 64,
            ),
            rel=1e-9,
        )
        idx = f["source_index"][:]
        assert len(idx) >= 10
        plan = plan_width_crop(256, 96, 192, 64)
        for k in (0, len(idx) // 2, len(idx) - 1):
            img, depth, _ = rend.render(int(idx[k]))
            assert np.array_equal(f["depth"][k], sidecar.crop_depth(depth, plan))
            assert np.allclose(f["pose"][k], rend.poses[idx[k]])
            stored = decode_jpeg(f["frames"][k]).astype(np.float32)
            from camless_wild.data.frames import apply_plan

            assert np.abs(stored - apply_plan(img, plan).astype(np.float32)).mean() < 6.0
        frames = [bytes(x) for x in f["frames"][:]]
    # calibrate's shard: the same frames, no ground truth (IngestOptions.ground_truth)
    (src,) = expand_sources([str(next((tmp_path / "video").glob("*.mp4")))])
    row = make_shard(src, tmp_path / "plain", IngestOptions(width=192, height=64, ground_truth=False))
    assert row.status == "ok", row.error
    with h5py.File(tmp_path / "plain" / row.shard, "r") as f:
        assert "depth" not in f and "pose" not in f and f.attrs.get("kind") != "synthetic"
        assert [bytes(x) for x in f["frames"][:]] == frames


def test_synth_cli_errors(tmp_path):
    r = cli_runner.run(
        [CAMLESS, "synth", "--out", str(tmp_path), "--size", "15x9"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and "even and at least 16" in r.stderr
