"""--camera video: each sample's K is its video's self-calibrated camera (pooled for undetermined videos, --focal for
all), the run's cameras.json; --camera net is the paper's camera net, unchanged."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import cli_runner
import numpy as np
import pytest
import torch
from helpers import SMALL_TRAIN

from camless_wild import run_folder
from camless_wild.camera import video_cameras as vc
from camless_wild.camera.selfcalib import VideoCamera, undetermined
from camless_wild.config import TrainConfig, configure
from camless_wild.data.ingest import IngestOptions, ingest
from camless_wild.data.shards import ShardReader, list_shards, write_camera
from camless_wild.data.sources import expand_sources
from camless_wild.errors import CamlessError, ConfigError, DataError
from camless_wild.geometry import adjust_intrinsics
from camless_wild.train.trainer import Trainer, model_changes
from camless_wild.world.synth import SynthConfig, write_synthetic

CAMLESS = str(Path(sys.executable).with_name("camless"))


def determined(f_norm: float, size=(640, 192)) -> dict:
    return VideoCamera("determined", "", size, f_norm * size[0], f_norm, 0.004, 3, 3, 12.0).as_dict()


def test_centred_K_and_the_pooled_focal_by_hand():
    # square pixels: fy/H = f W / H; the centre (W - 1) / 2 with pixel centres at integers
    assert vc.centred_K(0.7, (640, 192)) == pytest.approx((0.7, 0.7 * 640 / 192, 319.5 / 640, 95.5 / 192))
    assert vc.pooled_focal([0.55, 0.9, 0.7]) == pytest.approx(0.7)
    assert vc.pooled_focal([0.5, 0.7]) == pytest.approx(0.6)
    with pytest.raises(ValueError):
        vc.pooled_focal([])


def _inputs(*cams, sizes=None):
    return [vc.VideoInput("wild", f"v{i}", (sizes or {}).get(i, (640, 192)), c, None) for i, c in enumerate(cams)]


def test_assign_video_pooled_focal_given_and_the_errors():
    und = undetermined("no turn: 3.1 deg", (640, 192)).as_dict()
    run = vc.assign(_inputs(determined(0.55, (640, 192)), determined(0.9, (640, 192)), und), "video")
    assert [v.found_by for v in run.videos] == ["self-calibration", "self-calibration", "pooled"]
    assert run.pooled_f_norm == pytest.approx(0.725) and run.pooled_from == ["wild/v0", "wild/v1"]
    assert run.videos[2].K_norm == pytest.approx(vc.centred_K(0.725, (640, 192)))
    assert run.videos[2].reason == "no turn: 3.1 deg" and run.summary()["on_pooled_focal"] == ["v2"]
    # --focal: every video, calibrated or not
    run = vc.assign(_inputs(determined(0.55, (640, 192)), und), "video", focal=0.8)
    assert [v.K_norm[0] for v in run.videos] == [0.8, 0.8] and {v.found_by for v in run.videos} == {"focal"}
    # the round trip of cameras.json
    assert vc.RunCameras.from_dict(json.loads(json.dumps(run.to_dict()))) == run
    written_before = run.to_dict()  # cameras.json of runs made before the field was named found_by
    for v in written_before["videos"]:
        v["source"] = v.pop("found_by")
    assert vc.RunCameras.from_dict(written_before) == run
    with pytest.raises(DataError, match="--focal F .* or --camera net"):
        vc.assign(_inputs(und, und), "video")
    with pytest.raises(DataError, match="camless calibrate DATASET_FOLDER"):
        vc.assign(_inputs(determined(0.55), None), "video")
    given = vc.assign([vc.VideoInput("kitti", "d", (640, 192), None, (0.58, 1.9, 0.5, 0.5))], "given")
    assert given.videos[0].K_norm == (0.58, 1.9, 0.5, 0.5) and given.videos[0].found_by == "given"


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> Path:
    """Three short streets (16 frames: too few to self-calibrate; stored at ingest's 640x192) given cameras by hand: f/W 0.55 and 0.9
    determined, one undetermined; and a shard with no camera (made before self-calibration)."""
    root = tmp_path_factory.mktemp("vc")
    write_synthetic(root / "video", SynthConfig(width=192, height=64, frames=16, seed=7))
    ingest(expand_sources([str(root / "video")]), root / "one", IngestOptions(calibrate=False))
    (shard,) = list_shards(root / "one")
    data = root / "data" / "wild" / "shards"
    data.mkdir(parents=True)
    for name, cam in (
        ("a", determined(0.55)),
        ("b", determined(0.9)),
        ("c", undetermined("no turn: 2.0 deg", (640, 192)).as_dict()),
    ):
        shutil.copyfile(shard, data / f"{name}.h5")
        write_camera(data / f"{name}.h5", cam)
    old = root / "old" / "wild" / "shards"
    old.mkdir(parents=True)
    shutil.copyfile(shard, old / "a.h5")
    return root


def _cfg(data: Path, name: str = "wild", **kw) -> TrainConfig:
    base = dict(
        data=[f"{name}={data}"],
        mix=name,
        width=256,
        height=64,
        batch_size=2,
        encoder="resnet18",
        pose_encoder="resnet18",
        pretrained="none",
        workers=0,
        steps=1,
        log_every=1,
        augment=False,
    )
    return configure(**{**base, **kw})


def test_each_sample_carries_its_videos_K_with_the_stretch(videos, tmp_path):
    """Stored 640x192, trained at 256x64 (x0.4 across, x1/3 down: a stretch): fx/W stays f, fy/H = f 640 (square
    pixels) / 3 / 64, the centre moves with the resize (u -> s(u + 1/2) - 1/2): cx = (320 * 0.4 - 0.5) / 256,
    cy = (96 / 3 - 0.5) / 64. The undetermined video: the median f/W of the others."""
    t = Trainer(_cfg(videos / "data" / "wild"), tmp_path / "run")
    ds = t.datasets[0]
    expect = {"a": 0.55, "b": 0.9, "c": (0.55 + 0.9) / 2}
    for d, shard in enumerate(ds.shards):
        j = int(ds.offsets[d])
        k = t.dataset[(0, j, -1)]["K_norm"].numpy()
        f = expect[shard.path.stem]
        assert k == pytest.approx([f, f * 640 / 3 / 64, 127.5 / 256, 31.5 / 64], rel=1e-6), shard.path.stem
        # the same as geometry's own adjustment of the stored frames' K
        same = adjust_intrinsics(vc.centred_K(f, (640, 192)), (640, 192), (0.4, 1 / 3), (0, 0, 256, 64))
        assert k == pytest.approx(same, rel=1e-6)
        assert float(t.dataset[(0, j, -1)]["pixel_aspect"]) == pytest.approx((1 / 3) / 0.4)
    t.fit()
    cams = run_folder.load_cameras(tmp_path / "run")
    assert {v.video: (v.found_by, round(v.f_norm, 6)) for v in cams.videos} == {
        "a": ("self-calibration", 0.55),
        "b": ("self-calibration", 0.9),
        "c": ("pooled", 0.725),
    }
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["cameras"]["pooled_f_norm"] == pytest.approx(0.725) and cfg["cameras"]["on_pooled_focal"] == ["c"]
    assert TrainConfig.load(tmp_path / "run" / "config.json").model.camera == "video"  # the record is not an option
    card = (tmp_path / "run" / "MODEL_CARD.md").read_text()
    assert "pooled f/W 0.7250" in card and "`wild/c`" in card
    # a resume may not change the camera mode
    assert model_changes(t.cfg, _cfg(videos / "data" / "wild", camera="net")) == ["model.camera 'video' -> 'net'"]


def test_no_determined_camera_and_a_shard_without_one_stop_with_what_to_do(videos, tmp_path):
    one = tmp_path / "c" / "shards"
    one.mkdir(parents=True)
    shutil.copyfile(videos / "data" / "wild" / "shards" / "c.h5", one / "c.h5")
    with pytest.raises(DataError, match="no video of this run has a determined camera.*--focal F.*--camera net"):
        Trainer(_cfg(one.parent), tmp_path / "r1")
    with pytest.raises(DataError, match="carry no camera; run `camless calibrate DATASET_FOLDER`"):
        Trainer(_cfg(videos / "old" / "wild"), tmp_path / "r2")
    t = Trainer(_cfg(videos / "old" / "wild", focal=0.8), tmp_path / "r3")  # --focal needs no calibration
    assert t.dataset[(0, 0, -1)]["K_norm"][0] == pytest.approx(0.8)


def test_focal_flag_errors_are_one_line(videos, tmp_path):
    base = [CAMLESS, "train", *SMALL_TRAIN[:-2], "--data", str(videos / "data"), "--mix", "wild", "--steps", "1"]
    for bad in ("0", "-0.5", "abc", "nan"):
        r = cli_runner.run([*base, "--focal", bad, "--out", str(tmp_path / bad)], capture_output=True, text=True)
        assert r.returncode == 2 and r.stderr.count("error:") == 1 and "--focal" in r.stderr, (bad, r.stderr)
        assert "Traceback" not in r.stderr and not (tmp_path / bad).exists()
    r = cli_runner.run(
        [*base, "--focal", "0.9", "--camera", "net", "--out", str(tmp_path / "n")], capture_output=True, text=True
    )
    assert r.returncode == 2 and "needs --camera video" in r.stderr


def test_a_config_whose_model_or_loss_is_not_an_object_is_refused():
    for bad in ({"loss": "x"}, {"model": None}, {"model": [1, 2]}):  # "model": null once meant the defaults, silently
        with pytest.raises(ConfigError, match="must be an object of options"):
            TrainConfig.from_dict(bad)


def test_legacy_configs_map_to_the_camera_modes():
    old = TrainConfig.from_dict({"model": {"intrinsics": "learned", "camera": "free"}})
    assert (old.model.camera, old.model.camera_model) == ("net", "free")
    flat = TrainConfig.from_dict({"intrinsics": "given", "encoder": "resnet18"})
    assert (flat.model.camera, flat.model.camera_model) == ("given", "square")
    with pytest.raises(CamlessError, match="needs --camera video"):
        configure(camera="net", focal=0.9).validate()


def test_camera_net_gives_the_losses_of_before_the_camera_modes(videos, tmp_path):
    """Three steps of --camera net (free camera, learned principal point) on a fixed seed: the losses and K that
    `intrinsics learned, camera free` gave before this change (measured with the code of commit 23bca9b on the same
    street, the same options, one thread)."""
    cfg = _cfg(
        videos / "one",
        "synthetic",
        width=192,
        augment=True,
        steps=3,
        seed=0,
        camera_lr=1e-3,
        principal_point="learned",
        camera="net",
        camera_model="free",
    )
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the numbers below were measured on one thread (a reduction's order moves them ~1e-4)
    try:
        Trainer(cfg, tmp_path / "run").fit()
    finally:
        torch.set_num_threads(threads)
    recs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    got = np.array([(r["loss"], r["fx"], r["fy"]) for r in recs if "loss" in r])
    before = np.array(
        [
            (0.9625470638275146, 0.5, 0.5),
            (0.8456245064735413, 0.5005550980567932, 0.4994865655899048),
            (0.6922053098678589, 0.5010479688644409, 0.49903348088264465),
        ]
    )
    # K (the camera net's path) to 2e-6; the losses to 1e-3: a float32 loss moves with the convolutions' summation
    # order (measured 2026-12-18: -1.5e-4 / -2.2e-4 / -3.3e-4 at steps 1-3 with session 18's matrix-product
    # convolutions, +1.5e-4 / -3.2e-4 / -0.7e-4 with --kernels reference, against these values of commit 23bca9b)
    np.testing.assert_allclose(got[:, 0], before[:, 0], rtol=1e-3)
    np.testing.assert_allclose(got[:, 1:], before[:, 1:], atol=2e-6)
    assert not (tmp_path / "run" / run_folder.CAMERAS).exists()
    with ShardReader(list_shards(videos / "one")[0]) as r:
        assert r.video_camera is None


def test_focal_refinement_scales_fx_and_fy_of_each_video_by_hand():
    from camless_wild.train.focal_refinement import FocalRefinement

    r = FocalRefinement(3)
    with torch.no_grad():
        r.log_scale.copy_(torch.tensor([0.1, -0.2, 0.0]))
    k = torch.tensor([[0.5, 1.5, 0.49, 0.48], [0.9, 3.0, 0.5, 0.5]])
    out = r(k, torch.tensor([1, 0]))
    want = [[0.5 * np.exp(-0.2), 1.5 * np.exp(-0.2), 0.49, 0.48], [0.9 * np.exp(0.1), 3.0 * np.exp(0.1), 0.5, 0.5]]
    np.testing.assert_allclose(out.detach().numpy(), want, rtol=1e-6)
    out.sum().backward()  # d/ds (fx + fy) e^s = (fx + fy) e^s, per video; video 2 is not in the batch
    np.testing.assert_allclose(r.log_scale.grad.numpy(), [3.9 * np.exp(0.1), 2.0 * np.exp(-0.2), 0.0], rtol=1e-6)
    frozen = r(k, torch.tensor([1, 0]), frozen=True)
    assert torch.equal(frozen, out.detach()) and not frozen.requires_grad
    assert r.scales() == pytest.approx([np.exp(0.1), np.exp(-0.2), 1.0])


def test_refine_focal_holds_each_video_in_its_warmup_then_learns_its_scale_and_resumes(videos, tmp_path):
    """--refine-focal, warm-up 2 steps: steps 1-2 leave every scale at 1; step 3 is the scales' first Adam step, which
    moves each video in the batch by lr (Adam's first step is lr * sign(gradient)). cameras.json holds the refined K;
    a resume restores the scales, and may not switch the refinement off."""
    data = videos / "data" / "wild"
    kw = dict(steps=2, refine_focal=True, refine_focal_lr=1e-2, refine_focal_warmup=2, batch_size=3)
    t = Trainer(_cfg(data, **kw), tmp_path / "run")
    t.fit()
    assert t.refinement.scales() == [1.0, 1.0, 1.0]
    assert {v.refined_scale for v in run_folder.load_cameras(tmp_path / "run").videos} == {1.0}
    t = Trainer(_cfg(data, **{**kw, "steps": 3}), tmp_path / "run", resume=True)
    t.fit()
    moved = np.log(t.refinement.scales())
    assert np.isin(np.round(np.abs(moved), 6), [0.0, 0.01]).all() and (np.abs(moved) > 0).any(), moved
    cams = run_folder.load_cameras(tmp_path / "run")
    base = {"a": 0.55, "b": 0.9, "c": 0.725}
    for v, s in zip(cams.videos, t.refinement.scales()):
        assert v.refined_scale == pytest.approx(s) and v.f_norm == pytest.approx(base[v.video] * s, rel=1e-6)
        assert v.K_norm[1] == pytest.approx(base[v.video] * s * 640 / 192, rel=1e-6)
    again = Trainer(_cfg(data, **{**kw, "steps": 4}), tmp_path / "run", resume=True)
    assert again.refinement.scales() == pytest.approx(t.refinement.scales(), abs=0)
    with pytest.raises(CamlessError, match="refine_focal True -> False"):
        Trainer(_cfg(data, steps=4), tmp_path / "run", resume=True)
    with pytest.raises(CamlessError, match="needs --camera video"):
        configure(camera="net", refine_focal=True).validate()
