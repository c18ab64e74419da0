"""demo (small), predict on real images and video, calibrate round trip, export parity (ONNX via onnxruntime, TorchScript)."""

import json
import re
import shutil
import sys
from pathlib import Path

import cli_runner
import cv2
import numpy as np
import pytest
import torch
from conftest import built_once, shared_data

from camless_wild.data.frames import crop_to_source, plan_width_crop
from camless_wild.geometry import adjust_intrinsics

CAMLESS = str(Path(sys.executable).with_name("camless"))


def camless(*args, **kw):
    return cli_runner.run([CAMLESS, *map(str, args)], capture_output=True, text=True, timeout=900, **kw)


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """A small demo run (24 s), built once for all xdist workers; the tests only read it."""

    def build(out: Path) -> None:
        r = camless(
            "demo",
            "--out",
            out,
            "--steps",
            "6",
            "--size",
            "192x64",
            "--frames",
            "24",
            "--camera",
            "net",
            "--camera-model",
            "square",
        )
        assert r.returncode == 0, r.stderr[-3000:]

    return built_once(tmp_path_factory, "demo", build)


def test_demo_writes_the_report_from_the_evaluator_json(demo):
    report = (demo / "report.md").read_text()
    pics = re.findall(r"\]\((pictures/[^)]+\.png)\)", report)
    assert len(pics) >= 5 and all((demo / p).is_file() for p in pics)
    frames = [p for p in pics if re.fullmatch(r"pictures/frame\d{3}\.png", p)]
    assert len(frames) == 3  # one labelled panel per frame: input, predicted, true, uncertainty, with colour bars
    panel = cv2.imread(str(demo / frames[0]))
    assert panel.shape[1] > 4 * 192 and panel.shape[0] > 64
    assert "auto-mask" in report
    # the demo trains without monodepth2's auto-mask (its default, measured in BENCHMARKS.md); camless train keeps it
    assert json.loads((demo / "run" / "config.json").read_text())["loss"]["automask"] is False
    assert "auto-masking off" in report
    ev = json.loads((demo / "eval.json").read_text())["datasets"]["held_out"]
    assert f"| camless | {ev['abs_rel']:.3f} | {ev['sq_rel']:.3f} |" in report  # numbers come from the evaluator's JSON
    assert f"{ev['intrinsics']['fx']['mean']:.4f}" in report
    img = cv2.imread(str(demo / "pictures" / "loss.png"))
    assert img is not None and img.std() > 1
    # the run is shareable: a model card with the evaluator's numbers, and one checkpoint, not three
    card = (demo / "run" / "MODEL_CARD.md").read_text()
    assert f"| {ev['abs_rel']:.3f} | {ev['sq_rel']:.3f} |" in card and "resnet18" in card and "CC BY-NC-SA" in card
    assert len(list((demo / "run" / "checkpoints").glob("*.pt"))) == 1


def test_predict_on_wild_frames_and_a_real_video(demo, tmp_path):
    wild = shared_data("wild_frames")
    inputs = tmp_path / "in"
    inputs.mkdir()
    for f in wild.glob("*.jpg"):
        shutil.copy(f, inputs / f.name)
    (inputs / "broken.jpg").write_bytes(b"\xff\xd8\xff not a jpeg at all")
    video = shared_data("videos", "udacity_vehicle_detection_test_video.mp4")
    r = camless("predict", demo / "run", inputs, video, "--out", tmp_path / "out", "--fps", "5")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "broken.jpg" in r.stderr and "skipped" in r.stderr
    none = camless("predict", demo / "run", inputs / "broken.jpg", "--out", tmp_path / "nothing")  # nothing to predict
    assert none.returncode == 2 and "error: nothing predicted" in none.stderr, none.stderr[-2000:]
    for f in wild.glob("*.jpg"):
        h, w = cv2.imread(str(f)).shape[:2]
        d = np.load(tmp_path / "out" / f"{f.stem}_depth.npy")
        # the spread in float32: float16's squares underflow, and a short run's depth varies by well under 1 %
        assert d.shape == (h, w) and np.isfinite(d).all() and d.astype(np.float32).std() > 0
        disp = cv2.imread(str(tmp_path / "out" / f"{f.stem}_disp.png"))
        assert disp.shape[:2] == (h, w)
        assert cv2.imread(str(tmp_path / "out" / f"{f.stem}_uncertainty.png")).shape[:2] == (h, w)
        assert d.dtype == np.float16 and cv2.imread(str(tmp_path / "out" / f"{f.stem}_side_by_side.png")).shape == (
            h,
            3 * w,
            3,
        )
    depth = np.load(tmp_path / "out" / f"{video.stem}_depth.npy")  # one float16 array per video
    assert depth.shape == (8, 720, 1280) and depth.dtype == np.float16  # 1.52 s at 5 fps
    assert len(list((tmp_path / "out" / video.stem).glob("*_disp.png"))) == 8
    assert "ok: 8 frames" in " ".join(r.stderr.split())  # (rich wraps long paths at 80 columns off a terminal)
    bar = [line for line in r.stderr.splitlines() if line.startswith("predict")]
    assert bar and "8/8" in bar[-1], bar  # the bar's last state off a terminal: the video's count, not 0/8
    import av

    with av.open(str(tmp_path / "out" / f"{video.stem}_side_by_side.mp4")) as c:
        s = c.streams.video[0]  # input | disparity | uncertainty
        assert (s.width, s.height) == (3840, 720) and sum(1 for _ in c.decode(s)) == 8
    # only what --save asks for; a file that is neither an image nor a video is refused with one line
    r = camless(
        "predict", demo / "run", inputs / "broken.jpg", video, "--out", tmp_path / "o2", "--fps", "5", "--save", "disp"
    )
    assert (
        r.returncode == 0 and not list((tmp_path / "o2").rglob("*.npy")) and list((tmp_path / "o2").rglob("*_disp.png"))
    )
    (tmp_path / "calib.txt").write_text("P2: 1 0 0\n")
    r = camless("predict", demo / "run", tmp_path / "calib.txt", "--out", tmp_path / "o3")
    assert r.returncode == 2 and "neither an image" in r.stderr and r.stderr.count("error:") == 1
    r = camless("predict", demo / "run", video, "--out", tmp_path / "o3", "--save", "disp,normals")
    assert r.returncode == 2 and "--save takes" in r.stderr


def test_predict_has_no_seams(demo):
    """A tall vertical gradient (720 rows -> 216 at the train width, where crops of the train height would need four
    windows): the whole-frame pass has no steps; the windowed average it replaced, computed here as the control, has."""
    import math

    import torch

    from camless_wild.data.frames import image_to_tensor
    from camless_wild.inference import load_model, scaled_disparity
    from camless_wild.predict import predict_image

    loaded = load_model(demo / "run", "cpu")
    g = np.linspace(0, 255, 720)[:, None, None].repeat(640, 1).repeat(3, 2).astype(np.uint8)
    rows = predict_image(loaded, g).disparity.mean(1).astype(np.float64)
    w, h = loaded.size
    rh = round(720 * w / 640)
    resized = cv2.resize(g, (w, rh), interpolation=cv2.INTER_AREA)
    n = math.ceil(rh / h)
    starts = [round(i * (rh - h) / (n - 1)) for i in range(n)]
    with torch.no_grad():
        out = loaded.model.depth(torch.stack([image_to_tensor(resized[s : s + h]) for s in starts]))
    disp = scaled_disparity(out["disp"][0], loaded.model.options.min_depth, loaded.model.options.max_depth)[
        :, 0
    ].numpy()
    acc, cnt = np.zeros((rh, w)), np.zeros((rh, 1))
    for i, s in enumerate(starts):
        acc[s : s + h] += disp[i]
        cnt[s : s + h] += 1
    windowed = cv2.resize((acc / cnt).astype(np.float32), (640, 720)).mean(1).astype(np.float64)
    assert np.abs(np.diff(rows)).max() < 0.2 * np.abs(np.diff(windowed)).max()


def test_calibrate_round_trip_and_output(demo, tmp_path):
    # hand computation: 256x96 resized to 192 wide (s = 0.75 -> 72 rows), crop rows 4..67
    plan = plan_width_crop(256, 96, 192, 64)
    k_src = (0.7, 1.9, 0.52, 0.46)
    k_crop = adjust_intrinsics(k_src, (256, 96), plan.scale, plan.crop)
    assert k_crop == pytest.approx(
        (
            0.7 * 256 * 0.75 / 192,
            1.9 * 96 * 0.75 / 64,
            (0.75 * (0.52 * 256 + 0.5) - 0.5) / 192,
            (0.75 * (0.46 * 96 + 0.5) - 0.5 - 4) / 64,
        )
    )
    back = crop_to_source(np.array([k_crop]), (256, 96), plan.scale, plan.crop)[0]
    assert back == pytest.approx(k_src, rel=1e-12)
    video = next((demo / "videos" / "val").glob("*.mp4"))
    r = camless("calibrate", demo / "run", video, "--json", tmp_path / "c.json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "pixels" in r.stdout and "±" in r.stdout
    c = json.loads((tmp_path / "c.json").read_text())
    assert c["source_size"] == [192, 64] and c["n_pairs"] >= 30
    assert c["pixels"]["fx"]["mean"] == pytest.approx(c["normalized"]["fx"]["mean"] * 192)
    assert c["pixels"]["cy"]["std"] == pytest.approx(c["normalized"]["cy"]["std"] * 64)


def test_calibrate_json_to_every_stdout(demo, tmp_path):
    from helpers import json_on_every_stdout

    video = next((demo / "videos" / "val").glob("*.mp4"))
    c = json_on_every_stdout(
        [CAMLESS, "calibrate", str(demo / "run"), str(video), "--json", "-"], tmp_path, modes=("file",)
    )
    assert c["source_size"] == [192, 64] and c["n_pairs"] >= 30


@pytest.mark.parametrize(
    "size,crop", [((320, 64), [64, 0, 192, 64]), ((192, 128), [0, 32, 192, 64]), ((640, 192), [10, 0, 192, 64])]
)
def test_calibrate_any_aspect(demo, tmp_path, size, crop):
    """A wider, a taller and a 640x192 video (the shard size) for a run trained at 192x64: resize to cover, centre crop,
    K mapped back to the video's own pixels, where the square camera keeps fx = fy."""
    from camless_wild.world.synth import SynthConfig, write_synthetic

    video, _ = write_synthetic(tmp_path, SynthConfig(width=size[0], height=size[1], frames=8, seed=5))
    r = camless("calibrate", demo / "run", video, "--json", tmp_path / "c.json")
    assert r.returncode == 0, r.stderr[-2000:]
    c = json.loads((tmp_path / "c.json").read_text())
    assert c["source_size"] == list(size) and c["crop"] == crop and c["n_pairs"] == 7
    s = c["resize_scale"]
    assert c["pixels"]["fx"]["mean"] == pytest.approx(c["crop_normalized"]["fx"]["mean"] * 192 / s[0], rel=1e-6)
    assert c["pixels"]["fy"]["mean"] == pytest.approx(
        c["pixels"]["fx"]["mean"] * s[0] / s[1], rel=1e-5
    )  # square pixels
    # the centred principal point of the crop is the frame's centre, up to the crop's whole-pixel offset
    assert c["pixels"]["cx"]["mean"] == pytest.approx(size[0] / 2, abs=0.5 / s[0] + 1e-6)
    assert c["pixels"]["cy"]["mean"] == pytest.approx(size[1] / 2, abs=0.5 / s[1] + 1e-6)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_export_parity(demo, tmp_path, fmt):
    from camless_wild.inference import load_model

    loaded = load_model(demo / "run", "cpu")
    ext = ".onnx" if fmt == "onnx" else ".pt"
    r = camless("export", demo / "run", "--format", fmt, "--out", tmp_path / f"camless{ext}", "--what", "all")
    assert r.returncode == 0, r.stderr[-2000:]
    torch.manual_seed(0)
    img = torch.rand(2, 3, 64, 192)
    pair = torch.rand(2, 6, 64, 192)
    with torch.no_grad():
        d = loaded.model.depth(img)
        ref_depth = [d["disp"][0].numpy(), d["uncertainty"][0].numpy()]
        ref_pose = [t.numpy() for t in loaded.model.pose_camera(pair)]
    if fmt == "onnx":
        import onnxruntime as ort

        got_depth = ort.InferenceSession(str(tmp_path / "camless_depth.onnx")).run(None, {"image": img.numpy()})
        got_pose = ort.InferenceSession(str(tmp_path / "camless_pose.onnx")).run(None, {"pair": pair.numpy()})
    else:
        with torch.no_grad():
            got_depth = [t.numpy() for t in torch.jit.load(str(tmp_path / "camless_depth.pt"))(img)]
            got_pose = [t.numpy() for t in torch.jit.load(str(tmp_path / "camless_pose.pt"))(pair)]
    for a, b in zip(got_depth + got_pose, ref_depth + ref_pose):
        assert a.shape == b.shape and np.abs(a - b).max() < 1e-4


def test_export_wrong_format_is_a_clear_error(demo, tmp_path):
    r = camless("export", demo / "run", "--format", "tflite", "--out", tmp_path / "x")
    # the choices are an enum: the usage error lists them, and --help does too
    assert r.returncode == 2 and "tflite" in r.stderr and "onnx" in r.stderr and "weights" in r.stderr, r.stderr
    from camless_wild.errors import CamlessError
    from camless_wild.export import check_options

    with pytest.raises(CamlessError, match="--format must be one of onnx, torchscript, weights"):
        check_options("tflite", "depth")


def test_weights_export_round_trip_and_the_onnx_extra(demo, tmp_path):
    """--format weights: a fraction of the training checkpoint, loads wherever a run does, predicts the same."""
    import torch

    from camless_wild import run_folder
    from camless_wild.inference import load_model
    from camless_wild.predict import predict_image

    r = camless("export", demo / "run", "--format", "weights", "--out", tmp_path / "w.pt")
    assert r.returncode == 0, r.stderr[-1500:]
    full = run_folder.latest(demo / "run")
    assert (tmp_path / "w.pt").stat().st_size < 0.6 * full.stat().st_size  # no optimizer state
    a, b = load_model(demo / "run", "cpu"), load_model(tmp_path / "w.pt", "cpu")
    assert b.config == a.config and b.step == a.step
    img = (np.random.default_rng(0).random((64, 192, 3)) * 255).astype(np.uint8)
    assert np.array_equal(predict_image(a, img).disparity, predict_image(b, img).disparity)
    assert all(torch.equal(a.model.state_dict()[k], v) for k, v in b.model.state_dict().items())
    video = next((demo / "videos" / "val").glob("*.mp4"))
    r = camless("calibrate", tmp_path / "w.pt", video)
    assert r.returncode == 0, r.stderr[-1500:]
    # without the [export] extra, --format onnx is one line naming it (a package `onnx` that fails to import stands in)
    fake = tmp_path / "no_onnx" / "onnx"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('onnx is not installed')\n")
    import os

    env = {**os.environ, "PYTHONPATH": str(fake.parent)}
    r = camless("export", demo / "run", "--format", "onnx", "--out", tmp_path / "m.onnx", env=env)
    assert r.returncode == 2 and "pip install 'camless-wild[export]'" in r.stderr and r.stderr.count("error:") == 1, (
        r.stderr
    )


def test_disparity_colour_map_is_magma():
    from camless_wild import viz

    assert viz.LUT.shape == (256, 3) and viz.LUT[0].tolist() == [0, 0, 4] and viz.LUT[255].tolist() == [252, 253, 191]
    luma = viz.LUT.astype(float) @ [0.299, 0.587, 0.114]
    assert np.all(np.diff(luma) > -1.0)  # dark to bright, as monodepth2's pictures
    assert viz.colorize(np.array([[0.0, 1.0]]), 0.0, 1.0).tolist() == [[[0, 0, 4], [252, 253, 191]]]


def test_predict_backends_agree(demo, tmp_path):
    """onnxruntime (the default on the CPU when installed) and torch (channels_last) give the same disparity."""
    from camless_wild.errors import CamlessError
    from camless_wild.inference import load_model
    from camless_wild.predict import predict_image

    img = (np.random.default_rng(1).random((120, 300, 3)) * 255).astype(np.uint8)  # another aspect: padded rows
    t, o = load_model(demo / "run", "cpu"), load_model(demo / "run", "cpu")
    assert t.use_backend("torch") == "torch" and o.use_backend("auto") == "onnxruntime"
    a, b = predict_image(t, img), predict_image(o, img)
    assert np.allclose(a.disparity, b.disparity, rtol=1e-5, atol=1e-6) and np.allclose(
        a.uncertainty, b.uncertainty, atol=1e-5
    )
    with pytest.raises(CamlessError, match="--backend must be one of"):
        t.use_backend("tensorrt")


@pytest.mark.parametrize("engine", ["matplotlib", "opencv"])
def test_plots_with_and_without_matplotlib(tmp_path, engine):
    from camless_wild import viz

    x = list(range(1, 21))
    p = viz.plot_curves(
        tmp_path / "c.png", {"loss": (x, [1 / v for v in x])}, title="t", hlines={"ref": 0.5}, engine=engine
    )
    g = viz.plot_grid(
        tmp_path / "g.png",
        {"fx/W": (x, [0.5 + 0.01 * v for v in x]), "fy/H": (x, x)},
        truth={"fx/W": 0.7},
        engine=engine,
    )
    for f in (p, g):
        img = cv2.imread(str(f))
        assert img is not None and img.shape[0] > 100 and img.std() > 5
    assert not list(tmp_path.glob("*.tmp*"))
