"""camless train end to end: real ingested video + KITTI-layout shards, overfitting, exact resume, torchrun DDP, learning."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cli_runner
import numpy as np
import pytest
import torch
from conftest import shared_data
from helpers import SMALL_TRAIN, build_kitti_tree

from camless_wild import run_folder
from camless_wild.data.datasets import TripletDataset, open_dataset
from camless_wild.data.ingest import ingest
from camless_wild.data.kitti.prepare import prepare
from camless_wild.data.sources import expand_sources
from camless_wild.networks import CamLessModel, ModelOptions

CAMLESS = str(Path(sys.executable).with_name("camless"))
SMALL = SMALL_TRAIN


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """DIR/wild from the real videos (ingested at 320x96) and DIR/kitti from a KITTI-layout tree of real frames."""
    root = tmp_path_factory.mktemp("data")
    vids = [
        str(shared_data("videos", v))
        for v in ("udacity_vehicle_detection_test_video.mp4", "udacity_lanelines_solidWhiteRight.mp4")
    ]
    from camless_wild.data.ingest import IngestOptions

    ingest(expand_sources(vids), root / "wild", IngestOptions(width=320, height=96, calibrate=False))
    tree = build_kitti_tree(root / "kitti_raw", shared_data("kitti_raw_sample"), Path(vids[1]))
    split = root / "split.txt"
    split.write_text("".join(f"2011_09_26/2011_09_26_drive_0001_sync {i} l\n" for i in range(1, 9)))
    prepare(tree, str(split), root / "kitti", size=(320, 96))
    return root


def camless(*args, **kw):
    return cli_runner.run([CAMLESS, *map(str, args)], capture_output=True, text=True, timeout=600, **kw)


def test_a_few_steps_on_kitti_and_wild(data, tmp_path):
    run = tmp_path / "run"
    r = camless(
        "train",
        "--data",
        data,
        "--mix",
        "kitti,wild",
        *SMALL,
        "--steps",
        "3",
        "--out",
        run,
        "--log-every",
        "1",
        "--camera-lr",
        "1e-3",
        "--camera-warmup",
        "2",
        "--camera-model",
        "free",
        "--principal-point",
        "learned",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    cfg = json.loads((run / "config.json").read_text())
    m = cfg["model"]  # config.json nests the model's options (and the loss's) under their owners
    assert (m["camera_model"], m["principal_point"], m["pose_reading"]) == ("free", "learned", "plain")
    assert cfg["mix"] == "kitti,wild" and m["camera"] == "net" and cfg["width"] == 192 and "automask" in cfg["loss"]
    assert run_folder.latest(run).name == "step_00000003.pt"
    assert list((run / "tb").glob("events.out.tfevents.*"))
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run / "tb"))
    ea.Reload()
    assert {"loss/total", "camera/fx_over_W", "camera/fy_over_H", "loss/automask_fraction_0"} <= set(
        ea.Tags()["scalars"]
    )
    assert any(t.startswith("config") for t in ea.Tags()["tensors"])  # the config as text
    assert (run / "MODEL_CARD.md").is_file()
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in recs] == [1, 2, 3]
    assert all(np.isfinite(x["loss"]) and 0 < x["fx"] for x in recs)
    ck = run_folder.load_checkpoint(run_folder.latest(run))
    assert ck["step"] == 3 and ck["model_options"]["camera"] == "net"
    assert (ck["model_options"]["camera_model"], ck["model_options"]["principal_point"]) == ("free", "learned")
    assert cfg["camera_lr"] == 1e-3 and [g["lr"] for g in ck["optimizer"]["param_groups"]] == [1e-4, 1e-3]
    # --camera-warmup 2: steps 1-2 leave the camera net untouched, step 3 is its first Adam step (|delta| = lr per element)
    assert cfg["camera_warmup"] == 2 and all(abs(x["fx"] - 0.5) < 1e-6 and abs(x["fy"] - 0.5) < 1e-6 for x in recs)
    init = CamLessModel(
        ModelOptions(
            encoder="resnet18",
            pose_encoder="resnet18",
            pretrained="none",
            camera="net",
            camera_model="free",
            principal_point="learned",
        )
    ).state_dict()
    for key in ("pose_camera.camera.inconv1.bias", "pose_camera.camera.inconv2.bias"):
        delta = (ck["model"][key] - init[key]).abs()
        assert torch.allclose(delta, torch.full_like(delta, 1e-3), rtol=1e-3), (key, delta)


def test_twenty_five_steps_on_one_batch_reduce_the_loss(data):
    """The model fits one batch of two real triplets (96x32: the size does not matter here, the step count does).
    Measured (2026-12-18): the loss at step 25 is 0.572x its first value, 0.557x at step 50; at 192x64 0.699x at
    step 25 and 0.658x at step 50, too close to the bar to be a test of fitting."""
    torch.manual_seed(0)
    ds = TripletDataset([open_dataset("wild", data / "wild")], 96, 32, augment_on=False)
    items = [ds[i] for i in (0, 7)]
    batch = {"color": {k: torch.stack([it["color"][k] for it in items]) for k in (-1, 0, 1)}}
    batch["color_aug"] = batch["color"]
    model = CamLessModel(ModelOptions(encoder="resnet18", pose_encoder="resnet18", camera="net"))
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    losses = []
    for step in range(25):
        g = torch.Generator().manual_seed(step)
        loss = model.loss(batch, model(batch), generator=g).total
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] <= 0.7 * losses[0], (losses[0], losses[-1])


def _weights(run: Path) -> dict:
    return run_folder.load_checkpoint(run_folder.latest(run))["model"]


def test_resume_after_a_real_kill_gives_the_same_weights(data, tmp_path):
    args = [
        "--data",
        data,
        "--mix",
        "kitti,wild",
        *SMALL,
        "--size",  # the last --size wins: 96x32, a third of 192x64's step, is enough to resume
        "96x32",
        "--steps",
        "8",
        "--save-every",
        "3",
        "--deterministic",
        "--seed",
        "5",
    ]
    straight = tmp_path / "straight"
    assert camless("train", *args, "--out", straight).returncode == 0
    run = tmp_path / "interrupted"
    p = subprocess.Popen(
        [CAMLESS, "train", *map(str, args), "--out", str(run)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 300
    while time.time() < deadline and not (run / "checkpoints" / "step_00000003.pt").exists():
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    got = run_folder.latest(run)
    assert got is not None and run_folder.load_checkpoint(got)["step"] < 8, "the kill must land before the end"
    r = camless("train", *args, "--out", run, "--resume")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "resuming at step" in r.stderr
    a, b = _weights(straight), _weights(run)
    diff = max((a[k].double() - b[k].double()).abs().max().item() for k in a if a[k].is_floating_point())
    assert diff < 1e-5, diff
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines() if "loss" in json.loads(x)]
    assert steps == sorted(set(steps)), "metrics duplicated after resume"


@pytest.mark.parametrize("mode", ["net", "refine"])
def test_torchrun_two_processes_keep_identical_parameters(mode, data, tmp_path):
    """Two gloo ranks on different batches end with the same parameters: the networks (DDP), and with --refine-focal
    the per-video focal scales (their gradient averaged by the trainer: without it the ranks' scales part)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(
        [
            torchrun,
            "--nproc_per_node",
            "2",
            "--master_addr",
            "127.0.0.1",
            "--master_port",
            str(port),
            "--log-dir",  # without it torchrun leaves a torchelastic_* folder in the system's temp dir each run
            str(tmp_path / "torchrun"),
            str(Path(__file__).with_name("ddp_train.py")),
            str(data / "wild"),
            str(tmp_path),
            mode,
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
        cwd=str(Path(__file__).parent),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    a, b = torch.load(tmp_path / "rank0.pt", weights_only=True), torch.load(tmp_path / "rank1.pt", weights_only=True)
    torch.manual_seed(0)
    opts = ModelOptions(encoder="resnet18", pose_encoder="resnet18", camera="video" if mode == "refine" else "net")
    init = dict(CamLessModel(opts).named_parameters())
    if mode == "refine":
        scale_a, scale_b = a.pop("refinement.log_scale"), b.pop("refinement.log_scale")
        assert scale_a.shape == (2,) and torch.equal(scale_a, scale_b)  # two videos, the same scales on both ranks
        assert (scale_a != 0).all()  # both moved (lr 1e-2 from step 1)
    assert set(a) == set(init) and all(torch.equal(a[k], b[k]) for k in a)
    assert sum(not torch.equal(a[k], init[k]) for k in a) > 0.9 * len(a)  # they did train
    recs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in recs] == [1, 2, 3]  # rank 0 alone writes


def test_kitti_drives_carry_their_camera_and_train_on_it_beside_wild(data, tmp_path):
    """kitti prepare calibrates each drive (the stand-in's 8 frames: undetermined, too few frames); a drive given a
    determined camera trains on it, and the wild videos without one train on its pooled f/W (--camera video)."""
    import shutil

    from camless_wild.camera.selfcalib import VideoCamera, undetermined
    from camless_wild.data.shards import ShardReader, list_shards, write_camera

    root = tmp_path / "data"
    for name in ("kitti", "wild"):
        shutil.copytree(data / name, root / name)
    (drive,) = list_shards(root / "kitti")
    with ShardReader(drive) as r:
        assert r.video_camera["status"] == "undetermined" and r.video_camera["reason"].startswith("too few frames")
        size = r.size
    write_camera(drive, VideoCamera("determined", "", size, 0.6 * size[0], 0.6, 0.01, 2, 2, 5.0).as_dict())
    for s in list_shards(root / "wild"):
        write_camera(s, undetermined("no turn: 1.0 deg", size).as_dict())
    r = camless("train", "--data", root, "--mix", "kitti,wild", *SMALL[:-2], "--steps", "1", "--out", tmp_path / "run")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "cameras: 1 of 3 video(s) self-calibrated; 2 undetermined on the pooled f/W 0.6000" in r.stderr
    cams = run_folder.load_cameras(tmp_path / "run")
    assert {(v.dataset, v.found_by, round(v.f_norm, 6)) for v in cams.videos} == {
        ("kitti", "self-calibration", 0.6),
        ("wild", "pooled", 0.6),
    }
    r = camless("calibrate", tmp_path / "run", "--json", "-")
    assert r.returncode == 0 and len(json.loads(r.stdout)["videos"]) == 3
    vid = shared_data("videos", "udacity_lanelines_solidWhiteRight.mp4")
    r = camless("calibrate", tmp_path / "run", vid, "--json", "-")
    got = json.loads(r.stdout)
    assert got["source"] == "run" and got["found_by"] == "pooled" and got["f_norm"] == pytest.approx(0.6)
    # the fields of a video's self-calibration (`camless calibrate VIDEO --json -`), here of the shard's undetermined one
    assert {k: got[k] for k in ("status", "reason", "f_norm_spread", "windows", "seconds")} == {
        "status": "undetermined",
        "reason": "no turn: 1.0 deg",
        "f_norm_spread": None,
        "windows": [],
        "seconds": 0.0,
    }
    assert all(isinstance(got[k], float) for k in ("fx", "fy", "cx", "cy"))


def test_a_run_travels_its_config_works_from_another_folder(data, tmp_path):
    """--data typed relative to one folder: config.json stores it absolute, so from another folder the run resumes and
    its config.json starts a new run; a config.json written with relative paths is read against its own folder."""
    here, elsewhere = data.parent, tmp_path / "elsewhere"
    elsewhere.mkdir()
    run = tmp_path / "run"
    r = camless("train", "--data", data.name, "--mix", "wild", *SMALL, "--steps", "1", "--out", run, cwd=here)
    assert r.returncode == 0, r.stderr[-2000:]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["data"] == [str(data)]
    r = camless("train", "--resume", "--out", run, "--steps", "2", cwd=elsewhere)
    assert r.returncode == 0, r.stderr[-2000:]
    assert run_folder.latest(run).name == "step_00000002.pt"
    r = camless("train", "--config", run / "config.json", "--out", "again", "--steps", "1", cwd=elsewhere)
    assert r.returncode == 0, r.stderr[-2000:]
    assert run_folder.latest(elsewhere / "again").name == "step_00000001.pt"
    # a config written with paths relative to its own folder (by hand, or moved with its data)
    (tmp_path / "moved.json").write_text(json.dumps({**cfg, "data": [os.path.relpath(data, tmp_path)]}))
    from camless_wild.config import TrainConfig

    assert TrainConfig.load(tmp_path / "moved.json").data == [str(data)]
