"""Test-time self-calibration: the bundle adjustment's residual by hand, and the focal length recovered from exact and
noisy tracks of a known scene and trajectory (independent of the tracker)."""

import numpy as np
import pytest
import torch

from camless_wild import selfcalib
from camless_wild.data.synth import rotation


def _scene(f=448.0, size=(640, 192), n=30, seed=0):
    """Random points along a street and a forward drive with a yaw weave -> exact tracks (continuous pixels)."""
    rng = np.random.default_rng(seed)
    w, h = size
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    pts = np.stack(
        [rng.choice([-1, 1], 600) * rng.uniform(3, 12, 600), rng.uniform(-6, 1.5, 600), rng.uniform(2, 80, 600)], 1
    )
    world_to_cam = []
    x = z = 0.0
    for i in range(n):
        yaw = 0.12 * np.sin(2 * np.pi * i / 45)
        R = rotation(yaw, 0.02 * np.sin(2 * np.pi * i / 20), 0.015 * np.sin(2 * np.pi * i / 27))  # camera -> world
        c = np.array([x, 0.0, z])
        world_to_cam.append((R.T, -R.T @ c))
        x += 1.2 * np.sin(yaw)
        z += 1.2 * np.cos(yaw)
    frame, track, uv = [], [], []
    for j, p in enumerate(pts):
        seen = []
        for i, (R, t) in enumerate(world_to_cam):
            q = R @ p + t
            if q[2] < 1.0:
                continue
            u = K @ q
            u = u[:2] / u[2]
            if 0 <= u[0] < w and 0 <= u[1] < h:
                seen.append((i, u))
        runs = [s for s in seen]
        if len(runs) >= 4 and all(b[0] - a[0] == 1 for a, b in zip(runs, runs[1:])):
            for i, u in runs:
                frame.append(i)
                track.append(j)
                uv.append(u)
    track = np.unique(track, return_inverse=True)[1]
    return selfcalib.Tracks(np.array(frame), track, np.array(uv), n, int(track.max()) + 1, size), world_to_cam


def test_residual_is_zero_at_the_truth_by_hand():
    """An anchor pixel at inverse depth q seen from a camera moved by (R, t) projects where the pinhole formula says."""
    f, centre = 300.0, torch.tensor([320.0, 96.0], dtype=torch.float64)
    uv_a = torch.tensor([400.0, 120.0], dtype=torch.float64)
    z = 12.0
    X = np.array([(400 - 320) / f * z, (120 - 96) / f * z, z])  # the point in the anchor camera (frame 0, identity)
    rv = np.array([0.01, -0.03, 0.005])
    Rm = rotation(0, 0, 0)  # identity
    theta = np.linalg.norm(rv)
    k = rv / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    Rm = np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx
    t = np.array([0.2, -0.05, -1.1])
    q = Rm @ X + t
    uv_o = torch.tensor([f * q[0] / q[2] + 320, f * q[1] / q[2] + 96], dtype=torch.float64)
    pose_i = torch.tensor([*rv, *t], dtype=torch.float64)
    r = selfcalib._residual(
        torch.tensor(np.log(f), dtype=torch.float64),
        pose_i,
        torch.zeros(6, dtype=torch.float64),
        torch.tensor(np.log(1 / z), dtype=torch.float64),
        uv_a,
        uv_o,
        centre,
    )
    assert r.abs().max().item() < 1e-9


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_bundle_adjustment_recovers_the_focal_length(noise):
    tr, _ = _scene()
    assert tr.n_tracks > 150
    rng = np.random.default_rng(1)
    noisy = selfcalib.Tracks(
        tr.frame, tr.track, tr.uv + rng.normal(0, noise, tr.uv.shape), tr.n_frames, tr.n_tracks, tr.size
    )
    for start in (0.45, 1.1):
        fit = selfcalib.bundle_adjust(noisy, start * 640)
        assert fit.f / 448.0 == pytest.approx(1.0, abs=0.005 if noise == 0 else 0.02), (start, fit)


def test_windows_whose_starts_agree_decide_the_focal_length():
    """By hand: the median over the determined windows; over all of them when none is determined."""
    from camless_wild.selfcalib import combine_windows

    w = [
        {"f_norm": 0.569, "determined": True},
        {"f_norm": 1.067, "determined": False},
        {"f_norm": 0.580, "determined": True},
    ]
    f, used = combine_windows(w)
    assert f == pytest.approx(0.5745) and used == [w[0], w[2]]
    loose = [dict(x, determined=False) for x in w]
    f, used = combine_windows(loose)
    assert f == pytest.approx(0.580) and used == loose
