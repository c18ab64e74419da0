"""Networks: ICNR, encoder sizes, the conv1 rule, the camera net at init, the full model end to end, weights loading."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from camless_wild import CamlessError
from camless_wild.networks import CameraNet, CamLessModel, DepthDecoder, ESPCNUpsample, ModelOptions, ResnetEncoder
from camless_wild.networks.camera_net import INIT_INTRINSICS


def n_params(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def test_icnr_block_equals_conv_plus_nearest_upsampling():
    torch.manual_seed(0)
    block = ESPCNUpsample(16, 16)
    x = torch.randn(2, 16, 7, 9)
    with torch.no_grad():
        z = F.relu(block.s2conv(F.relu(block.s1conv(x))))
        espcn = block.shuffle(F.relu(block.upconv(z)))
        sub_w, sub_b = block.upconv.weight[::4], block.upconv.bias[::4]
        nearest = F.interpolate(F.relu(F.conv2d(z, sub_w, sub_b, padding=1)), scale_factor=2, mode="nearest")
        assert (block(x) - espcn).abs().max() == 0
    assert espcn.shape == (2, 16, 14, 18)
    assert (espcn - nearest).abs().max().item() < 1e-6
    # a randomly initialised sub-pixel conv is not nearest-neighbour (the test can fail)
    torch.nn.init.kaiming_normal_(block.upconv.weight)
    with torch.no_grad():
        rand = block.shuffle(F.relu(block.upconv(z)))
        near2 = F.interpolate(
            F.relu(F.conv2d(z, block.upconv.weight[::4], block.upconv.bias[::4], padding=1)), scale_factor=2
        )
    assert (rand - near2).abs().max().item() > 1e-2


@pytest.mark.parametrize(
    "name,expected", [("resnext50_32x4d", 22_979_904), ("resnet50", 23_508_032), ("resnet18", 11_176_512)]
)
def test_encoder_parameter_counts(name, expected):
    import torchvision.models as tvm  # here: torch 2.13's CPU build has no torchvision (torch_versions.py)

    enc = ResnetEncoder(name, "none")
    ref = getattr(tvm, name)(weights=None)
    assert n_params(enc) == expected == n_params(ref) - n_params(ref.fc)


@pytest.mark.parametrize(
    "name", ["resnet18", "resnet34", "resnet50", "resnet101", "resnext50_32x4d", "resnext101_32x8d"]
)
def test_our_resnets_are_torchvisions_weight_for_weight(name):
    """networks/resnet.py against torchvision's constructor: the same seed gives the same state dict (names, shapes and
    values: the same modules built and initialised in the same order), the RNG left in the same state (so a run's later
    draws are unchanged too), and the same output and gradients bit for bit (the shortcut's place in the graph decides
    the order autograd sums x's gradients in: the other order trained the demo to 0.1777 instead of 0.1817)."""
    import torchvision.models as tvm  # here: torch 2.13's CPU build has no torchvision (torch_versions.py)

    from camless_wild.networks.matmul_conv import set_matmul
    from camless_wild.networks.resnet import resnet

    torch.manual_seed(7)
    ours = resnet(name)
    set_matmul(ours, False)  # oneDNN, as torchvision: the matrix products round differently (their own test below)
    after_ours = torch.rand(3)
    torch.manual_seed(7)
    ref = getattr(tvm, name)(weights=None)
    after_ref = torch.rand(3)
    a, b = ours.state_dict(), ref.state_dict()
    assert list(a) == list(b)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert torch.equal(after_ours, after_ref)
    if name in ("resnet18", "resnext50_32x4d"):  # forward and backward as the U-Net uses it, training mode, bit for bit

        def features(n, x):  # every level also feeds the decoder: a block's input then has three gradients to sum
            out = [n.relu(n.bn1(n.conv1(x)))]
            for layer in (n.layer1, n.layer2, n.layer3, n.layer4):
                out.append(layer(n.maxpool(out[-1]) if layer is n.layer1 else out[-1]))
            return out

        x = torch.rand(2, 3, 64, 96)
        xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
        fa, fb = features(ours, xa), features(ref, xb)
        assert all(torch.equal(a, b) for a, b in zip(fa, fb))
        sum((f**2).mean() for f in fa).backward()
        sum((f**2).mean() for f in fb).backward()
        assert torch.equal(xa.grad, xb.grad)
        assert all(
            p.grad is q.grad is None or torch.equal(p.grad, q.grad) for p, q in zip(ours.parameters(), ref.parameters())
        )


def test_the_commands_do_not_import_torchvision():
    """Importing torchvision imports torch._dynamo (~2 s of every process's start on 2 cores): the library's training,
    evaluation, inference and export paths do without it; only an ImageNet download and the plain colour jitter's
    fallback import it, when they run."""
    code = (
        "import sys\n"
        "import camless_cli.app, camless_cli.train, camless_cli.eval, camless_cli.predict, camless_cli.demo\n"
        "import camless_wild.train.trainer, camless_wild.eval.protocols, camless_wild.inference, camless_wild.export\n"
        "import camless_wild.data.augment, camless_wild.networks\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'torchvision' or m == 'torch._dynamo'))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "[]", r.stdout


def test_pose_encoder_six_channels():
    assert n_params(ResnetEncoder("resnet50", "none", num_input_images=2)) == 23_517_440


def test_conv1_rule_and_identical_pair():
    import torchvision.models as tvm  # here: torch 2.13's CPU build has no torchvision (torch_versions.py)

    torch.manual_seed(0)
    ref = tvm.resnet18(weights=None)
    sd = ref.state_dict()
    enc2 = ResnetEncoder("resnet18", "none", num_input_images=2)
    enc2.load_pretrained(sd)
    w = sd["conv1.weight"]
    assert torch.equal(enc2.conv1.weight, torch.cat([w, w], 1) / 2)
    enc1 = ResnetEncoder("resnet18", "none")
    enc1.load_pretrained(sd)
    enc1.eval(), enc2.eval()
    img = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        f1 = enc1(img)
        f2 = enc2(torch.cat([img, img], 1))
    for a, b in zip(f1, f2):
        assert torch.allclose(a, b, atol=1e-5)


def test_encoder_features_shapes():
    enc = ResnetEncoder("resnext50_32x4d", "none")
    feats = enc(torch.rand(1, 3, 64, 192))
    assert [f.shape[1] for f in feats] == [64, 256, 512, 1024, 2048]
    assert [tuple(f.shape[-2:]) for f in feats] == [(32, 96), (16, 48), (8, 24), (4, 12), (2, 6)]


def test_camera_net_initial_intrinsics_for_any_input_and_positive_focals():
    torch.manual_seed(0)
    net = CameraNet(512, "free", "learned")  # the paper's camera
    for scale in (0.0, 1.0, 100.0):
        out = net(scale * torch.randn(3, 512, 2, 6))
        assert torch.allclose(out, torch.tensor(INIT_INTRINSICS).expand(3, 4), atol=1e-6)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn_like(p) * 10)
        net.inconv1.bias.fill_(-1e4)
    out = net(torch.randn(8, 512, 2, 6) * 100)
    assert (out[:, :2] > 0).all()


def test_depth_decoder_variants_shapes():
    ch = [64, 64, 128, 256, 512]
    feats = [torch.rand(2, c, 64 // 2 ** (i + 1), 96 // 2 ** (i + 1)) for i, c in enumerate(ch)]
    for up in ("espcn", "nearest"):
        for unc in (True, False):
            out = DepthDecoder(ch, up, unc)(feats)
            assert [tuple(d.shape) for d in out["disp"]] == [
                (2, 1, 64, 96),
                (2, 1, 32, 48),
                (2, 1, 16, 24),
                (2, 1, 8, 12),
            ]
            assert (out["uncertainty"] is None) == (not unc)
            assert all(((d > 0) & (d < 1)).all() for d in out["disp"])


def _batch(b, h, w, seed=0):
    g = torch.Generator().manual_seed(seed)
    color = {k: torch.rand(b, 3, h, w, generator=g) for k in (-1, 0, 1)}
    return {"color": color, "color_aug": {k: v.clone() for k, v in color.items()}}


def test_full_paper_model_forward_backward_640x192():
    torch.manual_seed(0)
    # RX50 depth, R50 pose, ESPCN, uncertainty, learned K with the paper's camera (fx, fy, cx, cy all learned)
    model = CamLessModel(ModelOptions(camera="net", camera_model="free", principal_point="learned"))
    assert model.depth.encoder.name == "resnext50_32x4d" and model.pose_camera.encoder.name == "resnet50"
    batch = _batch(2, 192, 640)
    out = model(batch)
    assert [tuple(d.shape) for d in out["disp"]] == [(2, 1, 192, 640), (2, 1, 96, 320), (2, 1, 48, 160), (2, 1, 24, 80)]
    assert [tuple(u.shape) for u in out["uncertainty"]] == [tuple(d.shape) for d in out["disp"]]
    assert all(tuple(d.shape) == (2, 1, 192, 640) for d in out["depth"])
    assert all(tuple(wp[k].shape) == (2, 3, 192, 640) for wp in out["warped"] for k in (-1, 1))
    assert out["T"][-1].shape == (2, 4, 4) and out["K"].shape == (2, 3, 3) and out["K_norm"].shape == (2, 4)
    assert torch.allclose(out["K_norm"], torch.tensor(INIT_INTRINSICS).expand(2, 4), atol=1e-6)
    loss = model.loss(batch, out)
    assert torch.isfinite(loss.total)
    loss.total.backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert not no_grad, no_grad[:5]
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())
    # every module reached: the camera heads' weights start at zero but get gradients at once
    for mod in (
        model.depth.encoder,
        model.depth.decoder,
        model.pose_camera.encoder,
        model.pose_camera.pose,
        model.pose_camera.camera.inconv1,
        model.pose_camera.camera.inconv2,
    ):
        assert sum(p.grad.abs().sum().item() for p in mod.parameters()) > 0, mod.__class__.__name__


def test_given_intrinsics_and_pose_are_used():
    model = CamLessModel(
        ModelOptions(
            encoder="resnet18",
            pose_encoder="resnet18",
            camera="given",
            pose="given",
            upsample="nearest",
            uncertainty=False,
        )
    )
    batch = _batch(1, 64, 96)
    batch["K_norm"] = torch.tensor([[0.6, 1.8, 0.5, 0.5]])
    batch["T"] = {k: torch.eye(4)[None] for k in (-1, 1)}
    out = model(batch)
    assert torch.equal(out["K_norm"], batch["K_norm"])
    assert out["uncertainty"] is None
    for wp in out["warped"]:  # identity pose: the warped sources are the sources
        assert torch.allclose(wp[1], batch["color"][1], atol=1e-4)
    # pose and K both given: the pose-camera net is not run (no outputs, no gradient); the depth net is
    assert out["axisangle"] == {} and out["K_pairs"] == {}
    model.loss(batch, out).total.backward()
    assert all(p.grad is None for p in model.pose_camera.parameters())
    assert all(p.grad is not None for p in model.depth.decoder.parameters())


def test_given_depth_is_not_predicted():
    """--depth given: the depth net is not run; "disp" is the true depth's disparity at the decoder's four sizes, and
    the camera net still learns from the warp."""
    model = CamLessModel(
        ModelOptions(encoder="resnet18", pose_encoder="resnet18", pretrained="none", depth="given", camera="net")
    )
    batch = _batch(2, 64, 96)
    batch["depth"] = torch.full((2, 1, 64, 96), 10.0)
    batch["depth"][:, :, :8] = 0  # a hole: the far limit
    out = model(batch)
    assert [tuple(d.shape[-2:]) for d in out["disp"]] == [(64, 96), (32, 48), (16, 24), (8, 12)]
    want = (1 / 10.0 - 1 / 100) / (1 / 0.1 - 1 / 100)  # depth_to_disp(10) for the range [0.1, 100], by hand
    assert out["disp"][0][0, 0, 20, 20].item() == pytest.approx(want, rel=1e-6)
    assert out["disp"][0][0, 0, 0, 0].item() == pytest.approx(0.0, abs=1e-7) and out["uncertainty"] is None
    assert torch.equal(out["depth"][0][:, :, 8:], batch["depth"][:, :, 8:])
    model.loss(batch, out).total.backward()
    assert all(p.grad is None for p in model.depth.parameters())
    assert model.pose_camera.camera.inconv1.bias.grad.abs().sum() > 0


def test_bad_options_are_clear_errors():
    with pytest.raises(CamlessError, match="unknown encoder 'resnet19'"):
        CamLessModel(ModelOptions(encoder="resnet19"))
    with pytest.raises(CamlessError, match="upsample must be one of"):
        CamLessModel(ModelOptions(encoder="resnet18", upsample="bicubic"))


def test_pretrained_from_local_file(tmp_path):
    import torchvision.models as tvm  # here: torch 2.13's CPU build has no torchvision (torch_versions.py)

    torch.manual_seed(3)
    ref = tvm.resnet18(weights=None)
    path = tmp_path / "r18.pth"
    torch.save(ref.state_dict(), path)
    enc = ResnetEncoder("resnet18", str(path))
    assert torch.equal(enc.layer3[0].conv1.weight, ref.layer3[0].conv1.weight)
    pose = ResnetEncoder("resnet18", str(path), num_input_images=2)
    assert torch.equal(pose.conv1.weight, torch.cat([ref.conv1.weight] * 2, 1) / 2)
    with pytest.raises(CamlessError, match="does not fit encoder resnet50"):
        ResnetEncoder("resnet50", str(path))
    with pytest.raises(CamlessError, match="not found"):
        ResnetEncoder("resnet18", str(tmp_path / "missing.pth"))
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(CamlessError, match="cannot read weights file"):
        ResnetEncoder("resnet18", str(tmp_path / "junk.pth"))


def test_pretrained_imagenet_without_network_fails_fast(tmp_path):
    # no network: an empty weights cache and every request sent to a closed port on loopback
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    env = dict(
        os.environ,
        TORCH_HOME=str(tmp_path),
        https_proxy=f"http://127.0.0.1:{port}",
        http_proxy=f"http://127.0.0.1:{port}",
        HTTPS_PROXY=f"http://127.0.0.1:{port}",
        no_proxy="",
        NO_PROXY="",
    )
    code = (
        "from camless_wild.networks import ResnetEncoder\n"
        "from camless_wild import CamlessError\n"
        "try:\n    ResnetEncoder('resnet18', 'imagenet')\nexcept CamlessError as e:\n    print('CAMLESS', e)\n"
    )
    t0 = time.time()
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert time.time() - t0 < 30
    assert "CAMLESS could not download ImageNet weights for resnet18" in r.stdout, r.stdout + r.stderr
    assert "--pretrained PATH" in r.stdout


def test_the_readmes_library_example_runs_as_written():
    """README's "The model (library)" block, executed as it stands (it broke quietly once: the default camera became
    `video`, which needs K_norm in the batch)."""
    import re

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme[readme.index("## The model (library)") :]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["out"]["K_norm"].shape == (2, 4) and torch.isfinite(scope["loss"].total)
    assert scope["K_learned"].shape == (2, 4)
