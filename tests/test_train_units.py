"""Training data pieces: mixing fractions, augmentation sharing, triplets, the config file, clear errors before training."""

import json
import re
import subprocess
import sys
from pathlib import Path

import cli_runner
import h5py
import numpy as np
import pytest
import torch
from helpers import SMALL_TRAIN
from torch.utils.data import default_collate

from camless_wild.config import TrainConfig, configure, resolve
from camless_wild.data import augment
from camless_wild.data.datasets import MixSampler, TripletDataset, open_dataset, parse_mix
from camless_wild.errors import CamlessError
from camless_wild.train.trainer import Trainer

CAMLESS = str(Path(sys.executable).with_name("camless"))


def test_mix_with_weights_draws_the_requested_fractions():
    s = MixSampler([100, 5000], [0.7, 0.3], seed=3, epoch_length=2000)
    draws = s.draws(0)
    frac = np.mean([d == 0 for d, _, _ in draws])
    assert len(draws) == 2000 and abs(frac - 0.7) < 0.03
    assert all(0 <= i < [100, 5000][d] for d, i, _ in draws)
    # proportional: every sample exactly once per epoch, in an order that changes with the epoch
    p = MixSampler([30, 70], None, seed=3)
    e0, e1 = p.draws(0), p.draws(1)
    assert sorted((d, i) for d, i, _ in e0) == [(0, i) for i in range(30)] + [(1, i) for i in range(70)]
    assert e0 != e1 and e0 == p.draws(0)
    # ranks get disjoint shares of the same epoch; a resume start skips what was consumed
    r0, r1 = (
        MixSampler([30, 70], None, 3, rank=0, world=2).draws(0),
        MixSampler([30, 70], None, 3, rank=1, world=2).draws(0),
    )
    assert len(r0) == len(r1) == 50 and not set(r0) & set(r1)
    p.set_epoch(1, start=40)
    assert list(p) == e1[40:]


def test_mix_spec_parsing():
    assert parse_mix("kitti,wild", ["kitti", "wild"]) == {"kitti": None, "wild": None}
    assert parse_mix("kitti:7,wild:3", ["kitti", "wild"]) == pytest.approx({"kitti": 0.7, "wild": 0.3})
    with pytest.raises(CamlessError, match="not among the datasets found: kitti"):
        parse_mix("kitti,wild", ["kitti"])
    with pytest.raises(CamlessError, match="for all datasets"):
        parse_mix("kitti:0.5,wild", ["kitti", "wild"])


def test_augmentation_shares_one_draw_and_loss_frames_stay_unjittered(synthetic):
    ds = TripletDataset([open_dataset("synthetic", synthetic / "synthetic")], 192, 64)
    plain = ds[(0, 2, -1)]
    flipped = 0
    for seed in range(12):
        s = ds[(0, 2, seed)]
        p = augment.draw(torch.Generator().manual_seed(seed))
        ref = {k: v.flip(-1) if p.flip else v for k, v in plain["color"].items()}
        for k in (-1, 0, 1):
            assert torch.equal(s["color"][k], ref[k])  # the loss sees un-jittered frames (flipped with the sample)
            assert torch.allclose(
                s["color_aug"][k], augment.jitter(ref[k], p), atol=1e-6
            )  # the same jitter on all three
        assert bool(s["flipped"]) == p.flip
        if p.flip:
            flipped += 1
            assert s["K_norm"][2].item() == pytest.approx(1 - plain["K_norm"][2].item() - 1 / 192)  # cx -> W - 1 - cx
            assert torch.equal(s["depth"], plain["depth"].flip(-1))
            t0, t1 = plain["T"][1].double(), s["T"][1].double()
            assert t1[0, 3].item() == pytest.approx(-t0[0, 3].item(), abs=1e-6)  # mirrored translation
        jit = (s["color_aug"][0] - s["color"][0]).abs().mean().item()
        assert jit > 1e-3  # the network input really is jittered
    assert 0 < flipped < 12


def test_triplets_stay_inside_segments(tmp_path):
    from camless_wild.data.frames import encode_jpeg
    from camless_wild.data.shards import ShardWriter

    w = ShardWriter(tmp_path / "s" / "shards" / "x.h5", {"kind": "wild", "crop": [0, 0, 64, 32]})
    img = encode_jpeg(np.zeros((32, 64, 3), np.uint8))
    w.add_segment([img] * 4, [0, 1, 2, 3], [0, 1, 2, 3], [0] * 4)
    w.add_segment([img] * 3, [5, 6, 7], [5, 6, 7], [0] * 3)
    w.commit()
    ds = open_dataset("x", tmp_path / "s")
    assert ds.shards[0].centres.tolist() == [1, 2, 5]


def test_config_round_trip_and_bad_config(tmp_path):
    c = configure(encoder="resnet18", steps=5)
    p = tmp_path / "c.json"
    p.write_text(c.to_json())
    assert TrainConfig.load(p) == c
    p.write_text("{not json")
    with pytest.raises(CamlessError, match="not valid JSON"):
        TrainConfig.load(p)
    p.write_text(json.dumps({"encoderr": "resnet18"}))
    with pytest.raises(CamlessError, match="unknown configuration keys: encoderr"):
        TrainConfig.load(p)
    d = TrainConfig()
    m = d.model
    assert (
        m.encoder,
        m.pose_encoder,
        m.upsample,
        m.uncertainty,
        m.camera,
        m.camera_model,
        m.pretrained,
        d.batch_size,
        d.epochs,
        d.lr,
        d.lr_step_epochs,
        d.width,
        d.height,
    ) == ("resnext50_32x4d", "resnet50", "espcn", True, "video", "square", "imagenet", 12, 25, 1e-4, 15, 640, 192)


def _train(*args) -> subprocess.CompletedProcess:
    base = ["train", *SMALL_TRAIN, "--steps", "2"]
    return cli_runner.run([CAMLESS, *base, *map(str, args)], capture_output=True, text=True, timeout=300)


def test_errors_stop_before_training(synthetic, tmp_path):
    wild = tmp_path / "d" / "wild"
    (wild / "shards").mkdir(parents=True)
    for f in (synthetic / "synthetic" / "shards").glob("*.h5"):
        with (
            h5py.File(f, "r") as src,
            h5py.File(wild / "shards" / f.name, "w") as dst,
        ):  # the same frames, no intrinsics
            for k in ("frames", "timestamp", "source_index", "segment", "motion"):
                src.copy(k, dst)
            for k, v in src.attrs.items():
                if k not in ("intrinsics_normalized", "kind"):
                    dst.attrs[k] = v
            dst.attrs["kind"] = "wild"
    cases = [
        ((["--data", tmp_path / "d", "--mix", "wild", "--camera", "given"]), "carry no calibration"),
        (
            (["--data", tmp_path / "d", "--mix", "wild", "--pose", "given"]),
            "--pose given, but dataset(s) wild carry no poses",
        ),
        (
            (["--data", tmp_path / "d", "--mix", "wild", "--depth", "given"]),
            "--depth given, but dataset(s) wild carry no depth",
        ),
        ((["--data", tmp_path / "nowhere", "--mix", "wild"]), "does not exist"),
        ((["--data", tmp_path / "d", "--mix", "kitti,wild"]), "'kitti', which is not among the datasets found: wild"),
        ((["--data", tmp_path / "d", "--mix", "wild", "--config", tmp_path / "missing.json"]), "config file"),
    ]
    empty = tmp_path / "e" / "wild" / "shards"
    empty.mkdir(parents=True)
    cases.append(((["--data", f"wild={empty.parent}", "--mix", "wild"]), "has no shards"))
    bad = tmp_path / "b" / "wild" / "shards"
    bad.mkdir(parents=True)
    (bad / "broken.h5").write_bytes(b"\x89HDF\r\n not really")
    cases.append(((["--data", tmp_path / "b", "--mix", "wild"]), "corrupt or incomplete"))
    for i, (args, msg) in enumerate(cases):  # in-process: the library raises what the CLI prints
        flags = dict(
            size="192x64",
            batch_size=2,
            encoder="resnet18",
            pose_encoder="resnet18",
            pretrained="none",
            steps=2,
            workers=0,
        )
        it = iter(args)
        for flag, value in zip(it, it):
            flags[flag.lstrip("-").replace("-", "_")] = [str(value)] if flag == "--data" else value
        config = flags.pop("config", None)
        with pytest.raises(CamlessError, match=re.escape(msg)):
            Trainer(resolve(None, config, flags), tmp_path / f"run{i}")
        assert not (tmp_path / f"run{i}" / "checkpoints").exists()
    # the CLI contract, once: an existing run is not overwritten without --resume (exit 2, one error line, no traceback)
    # an existing run is not overwritten without --resume
    assert _train("--data", tmp_path / "d", "--mix", "wild", "--out", tmp_path / "ok").returncode == 0
    r = _train("--data", tmp_path / "d", "--mix", "wild", "--out", tmp_path / "ok")
    assert (
        r.returncode == 2 and "--resume" in r.stderr and r.stderr.count("error:") == 1 and "Traceback" not in r.stderr
    )
    (last,) = (tmp_path / "ok" / "checkpoints").glob("step_*.pt")
    last.write_bytes(last.read_bytes()[:1000])  # cut short (a disk that filled up): --resume says what to do
    r = _train("--data", tmp_path / "d", "--mix", "wild", "--out", tmp_path / "ok", "--resume")
    assert r.returncode == 2 and "error: --resume: checkpoint" in r.stderr and "start a new --out" in r.stderr


def test_resolve_flags_over_config_and_type_checked_values(tmp_path):
    from camless_wild.run_folder import resolve_config
    from camless_wild.train.trainer import model_changes

    base = configure(encoder="resnet18", camera="net", camera_model="free", steps=7, size="192x64")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text(base.to_json())
    # resuming reads the run's own config; flags that are given win, None / empty flags are not given
    cfg = resolve_config(
        tmp_path / "run", True, None, {"steps": 9, "data": [], "lr": None, "automask": False, "out": "x"}
    )
    assert (cfg.model.encoder, cfg.model.camera_model, cfg.steps, cfg.loss.automask, cfg.lr) == (
        "resnet18",
        "free",
        9,
        False,
        1e-4,
    )
    with pytest.raises(CamlessError, match="no configuration option is called 'steeps'"):
        resolve_config(tmp_path / "run", True, None, {"steeps": 3})
    # what a resume may not change: the model (pretrained aside) and the size
    assert (
        model_changes(
            base,
            configure(encoder="resnet18", camera="net", camera_model="free", steps=1, size="192x64", pretrained="none"),
        )
        == []
    )
    assert model_changes(base, configure(encoder="resnet18", camera="video", camera_model="free", size="256x64")) == [
        "model.camera 'net' -> 'video'",
        "width 192 -> 256",
    ]
    # config.json values are type-checked, naming the key; the flat form of older runs still loads
    for bad, msg in (
        ({"batch_size": "2"}, 'batch_size must be int, not "2"'),
        ({"model": {"uncertainty": "no"}}, "model.uncertainty must be bool"),
        ({"val_data": "x"}, "val_data must be list"),
        ({"loss": {"smoothnes_weight": 1}}, "unknown configuration keys: loss.smoothnes_weight"),
    ):
        (tmp_path / "c.json").write_text(json.dumps(bad))
        with pytest.raises(CamlessError, match=re.escape(msg)):
            TrainConfig.load(tmp_path / "c.json")
    old = TrainConfig.from_dict(
        {"encoder": "resnet18", "uncertainty": False, "scales": 4, "smoothness_weight": 0.01, "lr": 1}
    )
    assert (old.model.encoder, old.model.uncertainty, old.loss.smoothness_weight, old.lr) == (
        "resnet18",
        False,
        0.01,
        1.0,
    )
    assert isinstance(old.lr, float)


def test_damaged_frames_are_detected_not_trained_on(synthetic, tmp_path):
    """200 bytes overwritten inside every 5th JPEG (JPEG decoding would tolerate it): the per-frame checksum turns it into
    one clear error naming the shard and the frame, before any step is taken."""
    import shutil

    from camless_wild.data.shards import ShardReader

    data = tmp_path / "d" / "wild"
    shutil.copytree(synthetic / "synthetic", data)
    shard = next((data / "shards").glob("*.h5"))
    with h5py.File(shard, "r+") as f:
        for i in range(0, len(f["frames"]), 5):
            jpeg = np.asarray(f["frames"][i]).copy()
            jpeg[400:600] = 7
            f["frames"][i] = jpeg
    with ShardReader(shard) as r:
        r.frame(1)  # intact frames still read
        with pytest.raises(CamlessError, match=f"frame 5 of {re.escape(str(shard))} is damaged"):
            r.frame(5)
    r = _train("--data", tmp_path / "d", "--mix", "wild", "--out", tmp_path / "run")
    assert r.returncode == 2 and "is damaged" in r.stderr and shard.name in r.stderr, r.stderr[-800:]
    assert not (tmp_path / "run" / "checkpoints").exists()


def _hue_float64(img: torch.Tensor, hue: float) -> torch.Tensor:
    """[3,H,W] float64 -> hue rotated by `hue` turns through Python's colorsys, pixel by pixel."""
    import colorsys

    px = img.double().permute(1, 2, 0).reshape(-1, 3).tolist()
    rgb = [colorsys.hsv_to_rgb((h + hue) % 1.0, s, v) for h, s, v in (colorsys.rgb_to_hsv(*c) for c in px)]
    return torch.tensor(rgb, dtype=torch.float64).reshape(img.shape[1], img.shape[2], 3).permute(2, 0, 1)


def test_fast_jitter_is_torchvisions_colour_jitter_to_float_rounding():
    """augment.jitter (OpenCV passes on the HxWx3 memory) against torchvision's functions (jitter_plain): within 4e-6
    (a thousandth of an 8-bit level) and at most 1.5x as far from the float64 result as torchvision's own float32."""
    g = torch.Generator().manual_seed(0)
    x = (torch.randint(0, 256, (24, 40, 3), generator=g).float() / 255).permute(2, 0, 1)  # a decoded frame's layout
    x[:, :4] = 0.5  # grey (max == min: no hue)
    x[0, 4:8] = x[1, 4:8]  # ties between channels
    x[:, 8:10] = torch.tensor([0.0, 1.0, 1.0])[:, None, None]  # saturated cyan, a sector border
    x[:, 10:12] = torch.tensor([1.0, 0.0, 0.0])[:, None, None]
    x[:, 12:14] = 0.0  # black (v == 0)
    params = [augment.draw(torch.Generator().manual_seed(s)) for s in range(24)]
    params += [augment.AugmentParams(False, (3, 2, 1, 0), 1.2, 0.8, 1.2, h) for h in (-0.5, -0.1, -0.0371, 0.02, 0.5)]
    err_fast = err_plain = 0.0
    # the loader's frames: HxWx3 memory, flipped views of it (torch.flip keeps the strides), and CHW memory (a copy)
    for img in (x, x.flip(-1), x.contiguous(), x.contiguous().flip(-1)):
        before = img.clone()
        for p in params:
            fast, plain, truth = (
                augment.jitter(img, p),
                augment.jitter_plain(img, p),
                augment.jitter_plain(img.double(), p, _hue_float64),
            )
            assert fast.shape == img.shape and fast.dtype == torch.float32
            assert (fast - plain).abs().max().item() <= 4e-6, p
            err_fast = max(err_fast, (fast.double() - truth).abs().max().item())
            err_plain = max(err_plain, (plain.double() - truth).abs().max().item())
        assert torch.equal(img, before)  # the loss frames are never written
        assert torch.equal(default_collate([fast, fast])[1], fast)  # the DataLoader stacks what it returns
    assert err_plain <= 2e-6  # the float64 reference is torchvision's formula (measured 0.92e-6)
    assert err_fast <= 1.25 * err_plain + 1e-7, (err_fast, err_plain)
    identity = augment.jitter(x, augment.AugmentParams.identity())
    assert torch.equal(identity, x) and identity.data_ptr() != x.data_ptr()
    p = params[0]
    assert torch.equal(augment.jitter(x[None], p), augment.jitter_plain(x[None], p))  # other shapes: torchvision
    assert not torch.equal(augment.jitter(x, augment.AugmentParams(False, (3, 0, 1, 2), 1.0, 1.0, 1.0, 0.1)), x)


def test_option_names_are_unique_across_the_config_dataclasses_and_every_train_flag_is_one():
    """set_option resolves a flag to the first dataclass with that field: a name in two would set only one."""
    import inspect
    from collections import Counter
    from dataclasses import fields

    from camless_cli.train import train
    from camless_wild.config import NOT_CONFIG, TrainConfig, default_of
    from camless_wild.options import LossOptions, ModelOptions

    names = [
        f.name for c in (TrainConfig, ModelOptions, LossOptions) for f in fields(c) if f.name not in ("model", "loss")
    ]
    assert [n for n, k in Counter(names).items() if k > 1] == []
    flags = [p for p in inspect.signature(train).parameters if p not in NOT_CONFIG]
    for flag in flags:
        default_of(flag)  # a ConfigError for a flag no option is called
    assert {"refine_focal", "focal", "camera", "camera_model", "uncertainty", "automask"} <= set(flags)


_FULL = """
import resource, signal, sys, torch
from pathlib import Path
from camless_wild.errors import OutputError
from camless_wild.io import write_text_atomic
from camless_wild.run_folder import save_checkpoint

out = Path(sys.argv[1])
save_checkpoint(out / "step_00000001.pt", {"w": torch.zeros(1000)})
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails (EFBIG), as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (4 << 20, 4 << 20))
try:
    save_checkpoint(out / "step_00000002.pt", {"w": torch.zeros(4 << 20)})
except OutputError as e:
    print(e)
try:  # any atomic write, through the same writer
    write_text_atomic(out / "big.json", "x" * (5 << 20))
except OutputError as e:
    print(e)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE and SIGXFSZ as on Linux")
def test_a_write_the_disk_refuses_is_one_clear_error_and_the_last_checkpoint_stays(tmp_path):
    # seen: a full disk during `camless train` gave torch's "[enforce fail at inline_container.cc:672] unexpected pos"
    script = tmp_path / "full.py"
    script.write_text(_FULL)
    out = subprocess.run([sys.executable, script, tmp_path], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    checkpoint, other = out.stdout.splitlines()
    assert checkpoint.startswith(f"cannot write {tmp_path / 'step_00000002.pt'} (File too large; ")
    assert checkpoint.endswith("rerun the same command with --resume: the run goes on from its last checkpoint")
    assert "inline_container" not in checkpoint
    assert other.startswith(f"cannot write {tmp_path / 'big.json'} (File too large; ") and other.endswith("then rerun")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full.py", "step_00000001.pt"]  # no partial file, no temp
    assert torch.load(tmp_path / "step_00000001.pt", weights_only=True)["w"].shape == (1000,)
