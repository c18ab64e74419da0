"""Camera models (docs/method.md 2b): square pixels kept exactly, the paper's free camera at its init, the focal-scaled pose
reading against the hand formula, and the stretch of a direct resize carried as the pixel aspect."""

import numpy as np
import pytest
import torch

from camless_wild import geometry
from camless_wild.data.frames import crop_to_source
from camless_wild.networks import CamLessModel, ModelOptions
from camless_wild.networks.camera_net import CameraNet, initial_intrinsics
from camless_wild.networks.model import PoseCameraNet


def _randomise(net: torch.nn.Module, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.5)


@pytest.mark.parametrize(
    "camera,pp,expected",
    [
        ("free", "learned", (0.5, 0.5, 0.5, 0.5)),
        ("square", "centre", (0.5, 0.5 * 640 / 192, 0.5, 0.5)),
        ("square", "learned", (0.5, 0.5 * 640 / 192, 0.5, 0.5)),
        ("free", "centre", (0.5, 0.5, 0.5, 0.5)),
    ],
)
def test_initial_camera_for_any_input(camera, pp, expected):
    net = CameraNet(512, camera, pp)
    for scale in (0.0, 1.0, 50.0):
        out = net(scale * torch.randn(3, 512, 2, 6), 640 / 192)
        assert torch.allclose(out, torch.tensor(expected).expand(3, 4), rtol=1e-6, atol=0), out
    assert initial_intrinsics(camera, 640 / 192) == pytest.approx(expected)


def test_free_camera_starts_exactly_at_the_papers_values():
    model = CamLessModel(
        ModelOptions(
            encoder="resnet18", pose_encoder="resnet18", camera="net", camera_model="free", principal_point="learned"
        )
    )
    color = {k: torch.rand(2, 3, 64, 192) for k in (-1, 0, 1)}
    out = model({"color": color, "color_aug": color})
    assert torch.allclose(
        out["K_norm"], torch.full((2, 4), 0.5), rtol=1e-6, atol=0
    )  # softplus^-1 round trip: float32 ulps


@pytest.mark.parametrize("aspect", [1.0, 10 / 9])
def test_square_camera_keeps_fy_equal_fx_in_pixels(aspect):
    """Random weights: fy_px = fx_px * pixel_aspect for every pair, in the model's K at every decoder scale's warp, and in the
    original frame after calibrate's resize/crop mapping (uniform scale, centre crop)."""
    torch.manual_seed(1)
    model = CamLessModel(
        ModelOptions(encoder="resnet18", pose_encoder="resnet18", upsample="nearest", uncertainty=False, camera="net")
    )
    _randomise(model.pose_camera.camera)
    h, w = 64, 192
    color = {k: torch.rand(3, 3, h, w) for k in (-1, 0, 1)}
    out = model({"color": color, "color_aug": color, "pixel_aspect": torch.full((3,), aspect)})
    K = out["K"]
    assert not torch.allclose(out["K_norm"][:, 0], torch.tensor(0.5))  # the weights moved fx away from its init
    assert torch.allclose(K[:, 1, 1], K[:, 0, 0] * aspect, rtol=2e-7, atol=0)
    for kp in out["K_pairs"].values():
        Kp = geometry.intrinsics_matrix(kp, h, w)
        assert torch.allclose(Kp[:, 1, 1], Kp[:, 0, 0] * aspect, rtol=2e-7, atol=0)
    assert torch.equal(out["K_norm"][:, 2:], torch.full((3, 2), 0.5))  # principal point at the centre
    # one K at the input size serves all four scales (disparities are upsampled before warping)
    assert len(out["warped"]) == 4 and all(d.shape[-2:] == (h, w) for d in out["depth"])
    if aspect == 1.0:
        # a 1280x720 frame resized by 0.15 to 192x108, centre crop 192x64 at y0 = 22
        k = out["K_norm"].detach().double().numpy()
        src = crop_to_source(k, (1280, 720), (0.15, 0.15), (0, 22, 192, 64))
        assert np.allclose(src[:, 1] * 720, src[:, 0] * 1280, rtol=1e-6)


def test_focal_pose_reading_is_the_hand_formula_and_keeps_first_order_motion():
    """omega_x = rho_x fy0/fy, omega_y = rho_y fx0/fx, t_x = tau_x fx0/fx, t_y = tau_y fy0/fy; roll and t_z as output.
    Then f * omega (the first-order image motion of a rotation) does not depend on the learned focal length."""
    torch.manual_seed(2)
    pair = torch.rand(2, 6, 64, 192)
    plain = PoseCameraNet("resnet18", "none", "free", "centre", "plain").eval()
    _randomise(plain.pose, 3)
    focal = PoseCameraNet("resnet18", "none", "free", "centre", "focal").eval()
    motion = []
    for fbias in (0.0, 0.4, -0.3):
        with torch.no_grad():
            plain.camera.inconv1.bias.add_(fbias)
        focal.load_state_dict(plain.state_dict())
        with torch.no_grad():
            rho, tau, k = plain(pair)
            aa, tr, k2 = focal(pair)
            plain.camera.inconv1.bias.sub_(fbias)
        assert torch.equal(k, k2)
        sx, sy = 0.5 / k[:, 0], 0.5 / k[:, 1]
        assert torch.allclose(aa, rho * torch.stack([sy, sx, torch.ones(2)], 1), rtol=1e-6)
        assert torch.allclose(tr, tau * torch.stack([sx, sy, torch.ones(2)], 1), rtol=1e-6)
        motion.append(torch.stack([aa[:, 0] * k[:, 1], aa[:, 1] * k[:, 0], tr[:, 0] * k[:, 0], tr[:, 1] * k[:, 1]], 1))
    for m in motion[1:]:
        assert torch.allclose(m, motion[0], rtol=1e-5)


def test_direct_resize_stretch_is_the_pixel_aspect(tmp_path):
    """640x192 stored pixels trained at 192x64: rows shrink by 1/3, columns by 0.3, so square pixels get fy/fx = 10/9."""
    import cv2

    from camless_wild.data.datasets import ShardTriplets
    from camless_wild.data.shards import ShardWriter

    rng = np.random.default_rng(0)
    jpegs = [cv2.imencode(".jpg", rng.integers(0, 255, (192, 640, 3), dtype=np.uint8))[1] for _ in range(3)]
    path = tmp_path / "s.h5"
    wr = ShardWriter(path, {"kind": "wild", "crop": [0, 0, 640, 192]})
    wr.add_segment(jpegs, [0.0, 0.1, 0.2], [0, 1, 2], [1.0, 1.0, 1.0])
    wr.commit()
    sample = ShardTriplets(path).load(0, 192, 64)
    assert sample["pixel_aspect"].item() == pytest.approx(10 / 9, rel=1e-6)
    assert ShardTriplets(path).load(0, 640, 192)["pixel_aspect"].item() == 1.0
