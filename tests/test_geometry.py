"""Geometry against independent derivations: closed forms, matrix exponential, ray casting a textured plane."""

import math

import pytest
import torch
import torch.nn.functional as F

from camless_wild import geometry as g
from camless_wild.losses import photometric_error


@pytest.fixture(autouse=True)
def float64():
    """These derivations are checked in double precision; other test modules keep float32."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def test_disp_depth_range_and_round_trip():
    disp = torch.tensor([0.0, 1.0, 0.5])
    depth = g.disp_to_depth(disp, 0.1, 100.0)
    assert depth[0].item() == pytest.approx(100.0)
    assert depth[1].item() == pytest.approx(0.1)
    # hand: a = 1/0.1 - 1/100 = 9.99, b = 0.01 -> 1/(9.99*0.5 + 0.01) = 1/5.005
    assert depth[2].item() == pytest.approx(1 / 5.005)
    assert torch.allclose(g.depth_to_disp(depth, 0.1, 100.0), disp)


@pytest.mark.parametrize("size", [(192, 640), (64, 192), (375, 1242)])
def test_intrinsics_and_closed_form_inverse(size):
    h, w = size
    norm = torch.tensor([[0.58, 1.92, 0.5, 0.5], [0.7, 2.1, 0.48, 0.52]])
    K = g.intrinsics_matrix(norm, h, w)
    assert K[0, 0, 0].item() == pytest.approx(0.58 * w)
    assert K[0, 1, 1].item() == pytest.approx(1.92 * h)
    assert K[1, 0, 2].item() == pytest.approx(0.48 * w)
    assert K[1, 1, 2].item() == pytest.approx(0.52 * h)
    assert K[0, 2].tolist() == [0, 0, 1]
    inv = g.inverse_intrinsics_matrix(norm, h, w)
    assert torch.allclose(inv, torch.linalg.inv(K), atol=1e-12)


def test_rodrigues_matches_matrix_exponential():
    torch.manual_seed(0)
    vecs = torch.cat([torch.randn(20, 3), torch.zeros(1, 3), 1e-6 * torch.randn(3, 3)])
    R = g.axis_angle_to_matrix(vecs)
    R_exp = torch.linalg.matrix_exp(g._skew(vecs))
    assert torch.allclose(R, R_exp, atol=1e-10)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-10)
    # hand example: 90 degrees about z maps x to y
    Rz = g.axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    assert torch.allclose(Rz @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0]), atol=1e-12)


def test_axis_angle_round_trip_including_zero_and_pi():
    torch.manual_seed(1)
    axes = F.normalize(torch.randn(30, 3), dim=-1)
    angles = torch.cat([torch.rand(26) * 3.0, torch.tensor([0.0, 1e-7, math.pi - 1e-6, math.pi])])
    vecs = axes * angles[:, None]
    back = g.matrix_to_axis_angle(g.axis_angle_to_matrix(vecs))
    assert torch.allclose(g.axis_angle_to_matrix(back), g.axis_angle_to_matrix(vecs), atol=1e-6)
    assert torch.allclose(back[:26], vecs[:26], atol=1e-8)


def test_transformation_and_its_inverse():
    torch.manual_seed(2)
    aa, t = 0.3 * torch.randn(4, 3), torch.randn(4, 3)
    T = g.transformation_from_parameters(aa, t)
    Tinv = g.transformation_from_parameters(aa, t, invert=True)
    eye = torch.eye(4).expand(4, 4, 4)
    assert torch.allclose(Tinv @ T, eye, atol=1e-12)
    assert torch.allclose(g.invert_transformation(T), Tinv, atol=1e-12)
    x = torch.randn(3)
    assert torch.allclose(T[0, :3, :3] @ x + T[0, :3, 3], g.axis_angle_to_matrix(aa[0]) @ x + t[0])


def test_backproject_project_identity_returns_pixel_grid():
    h, w = 6, 9
    norm = torch.tensor([[0.6, 1.5, 0.47, 0.52]])
    depth = 1 + torch.rand(1, 1, h, w)
    pts = g.backproject(depth, g.inverse_intrinsics_matrix(norm, h, w))
    uv, z = g.project(pts, g.intrinsics_matrix(norm, h, w), torch.eye(4)[None])
    assert torch.allclose(uv, g.pixel_grid(h, w)[:2][None], atol=1e-9)
    assert torch.allclose(z.reshape(1, 1, h, w), depth)


# --- a textured plane seen from two known cameras, rendered by ray casting -------------------------

PLANE_N = torch.tensor([0.1, -0.2, 1.0], dtype=torch.float64)  # plane n.X = d in the target camera frame
PLANE_D = 6.0


def texture(X: torch.Tensor) -> torch.Tensor:
    """Smooth colour on 3D points [..., 3] -> [..., 3] in [0, 1]."""
    x, y = X[..., 0], X[..., 1]
    return torch.stack(
        [
            0.5 + 0.4 * torch.sin(1.3 * x + 0.4 * y),
            0.5 + 0.4 * torch.cos(0.9 * y - 0.5 * x),
            0.5 + 0.3 * torch.sin(0.7 * x + 1.1 * y),
        ],
        -1,
    )


def render(K: torch.Tensor, T_cam_from_target: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Image [1,3,H,W] and depth [1,1,H,W] of the plane seen by a camera at T_cam_from_target."""
    T_target_from_cam = torch.linalg.inv(T_cam_from_target)
    rays = torch.linalg.inv(K) @ g.pixel_grid(h, w)  # [3, N], z = 1
    R, c = T_target_from_cam[:3, :3], T_target_from_cam[:3, 3]
    dirs = R @ rays
    lam = (PLANE_D - PLANE_N @ c) / (PLANE_N @ dirs)  # ray c + lam * dirs hits the plane; lam = depth (z = 1 rays)
    X = c[:, None] + lam * dirs
    img = texture(X.T).T.reshape(1, 3, h, w)
    return img, lam.reshape(1, 1, h, w)


@pytest.mark.parametrize("align_corners", [True, False])
def test_warp_reproduces_textured_plane(align_corners):
    h, w = 96, 160
    K = g.intrinsics_matrix(torch.tensor([0.7, 1.4, 0.5, 0.48]), h, w)
    T = g.transformation_from_parameters(torch.tensor([[0.01, -0.03, 0.005]]), torch.tensor([[0.2, -0.05, -0.4]]))[0]
    target, depth = render(K, torch.eye(4), h, w)
    source, _ = render(K, T, h, w)
    warped = g.warp(source, depth, T[None], K[None], align_corners=align_corners)
    uv, z = g.project(g.backproject(depth, torch.linalg.inv(K)[None]), K[None], T[None])
    inside = ((uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1) & (z[:, 0] > 0)).reshape(
        1, 1, h, w
    )
    assert inside.float().mean() > 0.6
    pe = photometric_error(warped, target)
    assert pe[inside].mean().item() < 1e-3
    # the trap: normalising for one align_corners and sampling with the other misplaces pixels
    grid = g.pixels_to_grid(uv, h, w, align_corners)
    wrong = F.grid_sample(source, grid, padding_mode="border", align_corners=not align_corners)
    assert photometric_error(wrong, target)[inside].mean().item() > 3 * pe[inside].mean().item()


def test_warp_with_identity_pose_returns_source():
    h, w = 24, 40
    src = torch.rand(2, 3, h, w)
    depth = 0.5 + 10 * torch.rand(2, 1, h, w)
    K = g.intrinsics_matrix(torch.tensor([[0.6, 1.9, 0.5, 0.5]] * 2), h, w)
    for ac in (True, False):
        out = g.warp(src, depth, torch.eye(4).expand(2, 4, 4), K, align_corners=ac)
        assert torch.allclose(out, src, atol=1e-5)  # the 1e-7 in the perspective division


def test_adjust_intrinsics_hand_computation():
    # 1242x375 resized by 640/1242 then cropped (0, y0=(193.2-192)/2 ...) -> a hand computation
    fx, fy, cx, cy = 721.5377, 721.5377, 609.5593, 172.854
    w0, h0 = 1242, 375
    s = 640 / 1242
    hr = 375 * s  # 193.24
    y0 = 0
    out = g.adjust_intrinsics((fx / w0, fy / h0, cx / w0, cy / h0), (w0, h0), s, (0, y0, 640, 192))
    assert out[0] == pytest.approx(fx * s / 640)
    assert out[1] == pytest.approx(fy * s / 192)
    assert out[2] == pytest.approx((s * (cx + 0.5) - 0.5) / 640)  # pixel centres at integers: u -> s(u + 1/2) - 1/2
    assert out[3] == pytest.approx((s * (cy + 0.5) - 0.5) / 192)
    out2 = g.adjust_intrinsics((0.5, 0.5, 0.5, 0.5), (100, 50), (2.0, 4.0), (10, 20, 180, 160))
    # cx = 50 px -> 2 * 50.5 - 0.5 - 10 = 90.5; cy = 25 px -> 4 * 25.5 - 0.5 - 20 = 81.5
    assert out2 == pytest.approx((100 / 180, 100 / 160, 90.5 / 180, 81.5 / 160))
    assert hr > 192


def test_resize_moves_the_principal_point_as_a_rendered_image_does():
    """The one-pixel question, answered by the renderer (rays through integer pixel centres): a 384x128 render shrunk 2x
    with INTER_AREA matches a 192x64 render with adjust_intrinsics' K (u -> s(u + 1/2) - 1/2) much better than with the
    edge convention's K (u -> s u), which is off by a quarter pixel."""
    from dataclasses import replace

    import cv2
    import numpy as np

    from camless_wild.world.synth import Renderer, SynthConfig

    big = SynthConfig(width=384, height=128, frames=3, seed=3)
    shrunk = cv2.resize(Renderer(big).render(1)[0], (192, 64), interpolation=cv2.INTER_AREA).astype(np.float64)
    k = g.adjust_intrinsics(big.K_norm, (384, 128), 0.5, (0, 0, 192, 64))
    assert k[0] == pytest.approx(big.fx_norm) and k[2] == pytest.approx(big.cx_norm - 0.25 / 192)

    def rmse(cx: float, cy: float) -> float:
        img = Renderer(replace(big, width=192, height=64, cx_norm=cx, cy_norm=cy)).render(1)[0].astype(np.float64)
        return float(np.sqrt(((img - shrunk) ** 2).mean()))

    ours, edges = rmse(k[2], k[3]), rmse(big.cx_norm, big.cy_norm)
    assert ours < 0.8 * edges, (ours, edges)


def test_flipping_image_depth_pose_and_intrinsics_flips_the_warp():
    """warp(flip(I_s), flip(D), F T F, flip(K)) == flip(warp(I_s, D, T, K)) exactly when cx -> W - 1 - cx (cx -> W - cx,
    the edge convention, is a pixel off)."""
    torch.manual_seed(0)
    b, h, w = 2, 12, 20
    src = torch.rand(b, 3, h, w, dtype=torch.float64)
    depth = 2 + torch.rand(b, 1, h, w, dtype=torch.float64)
    T = g.transformation_from_parameters(
        0.02 * torch.randn(b, 3, dtype=torch.float64), 0.05 * torch.randn(b, 3, dtype=torch.float64)
    )
    kn = torch.tensor([[0.6, 1.8, 0.47, 0.52]] * b, dtype=torch.float64)
    F_ = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    ref = g.warp(src, depth, T, g.intrinsics_matrix(kn, h, w)).flip(-1)
    flipped = g.warp(src.flip(-1), depth.flip(-1), F_ @ T @ F_, g.intrinsics_matrix(g.flip_intrinsics(kn, w), h, w))
    inside = (slice(None), slice(None), slice(2, -2), slice(2, -2))  # away from the border padding
    assert torch.allclose(flipped[inside], ref[inside], atol=1e-9)
    edge = kn.clone()
    edge[:, 2] = 1 - kn[:, 2]
    off = g.warp(src.flip(-1), depth.flip(-1), F_ @ T @ F_, g.intrinsics_matrix(edge, h, w))
    assert (off[inside] - ref[inside]).abs().max() > 1e-3  # vs the 1e-9 above
    assert g.flip_intrinsics((0.6, 1.8, 0.47, 0.52), 20) == pytest.approx((0.6, 1.8, 1 - 0.47 - 1 / 20, 0.52))


@pytest.mark.parametrize("align_corners", [True, False])
def test_reprojection_equals_backproject_then_project(align_corners):
    """D (K R K^-1 p) + K t against K (R D K^-1 p + t), i.e. project(backproject(D, K^-1), K, T): float64 values and
    the gradients to depth, pose and intrinsics to 1e-12 (relative); float32 values to 1e-5 of the image range."""
    gen = torch.Generator().manual_seed(4)
    h, w = 24, 40
    source = torch.rand(2, 3, h, w, generator=gen)
    depth = (1 + 9 * torch.rand(2, 1, h, w, generator=gen)).requires_grad_()
    aa = (0.02 * torch.randn(2, 3, generator=gen)).requires_grad_()
    tr = (0.2 * torch.randn(2, 3, generator=gen)).requires_grad_()
    norm = torch.tensor([[0.6, 1.9, 0.5, 0.45], [0.8, 2.1, 0.52, 0.5]]).requires_grad_()
    up = torch.rand(2, 3, h, w, generator=gen)
    runs = []
    for folded in (False, True):
        T = g.transformation_from_parameters(aa, tr)
        K, inv_K = g.intrinsics_matrix(norm, h, w), g.inverse_intrinsics_matrix(norm, h, w)
        if folded:
            out = g.Reprojection(K, T, inv_K, h, w).warp(source, depth, align_corners)
        else:
            uv, _ = g.project(g.backproject(depth, inv_K), K, T)
            grid = g.pixels_to_grid(uv, h, w, align_corners)
            out = F.grid_sample(source, grid, padding_mode="border", align_corners=align_corners)
        runs.append((out, torch.autograd.grad(out, (depth, aa, tr, norm), up)))
    (a, ga), (b, gb) = runs
    assert (a - b).abs().max().item() <= 1e-12
    for x, y in zip(ga, gb):
        assert x.abs().max() > 0 and (x - y).abs().max().item() <= 1e-12 * x.abs().max().item()
    with torch.no_grad():
        T32 = g.transformation_from_parameters(aa.float(), tr.float())
        K32, iK32 = g.intrinsics_matrix(norm.float(), h, w), g.inverse_intrinsics_matrix(norm.float(), h, w)
        b32 = g.Reprojection(K32, T32, iK32, h, w).warp(source.float(), depth.float(), align_corners)
    assert (b32.double() - a).abs().max().item() <= 1e-5
