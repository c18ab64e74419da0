"""Evaluation protocols: metrics by hand, the full Eigen evaluator on the real KITTI frame, ATE on real poses, end to end."""

import json
import sys
from pathlib import Path

import cli_runner
import numpy as np
import pytest
import torch
from conftest import built_once, shared_data
from helpers import SMALL_TRAIN

from camless_wild.data.kitti import groundtruth, layout
from camless_wild.eval import pose as P
from camless_wild.eval.depth import compute_errors, evaluate_depth, garg_mask
from camless_wild.eval.protocols import kitti_depth

CAMLESS = str(Path(sys.executable).with_name("camless"))
DRIVE = "2011_09_26/2011_09_26_drive_0001_sync"
KEYS = ["abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3"]


def camless(*args):
    return cli_runner.run([CAMLESS, *map(str, args)], capture_output=True, text=True, timeout=600)


def test_metrics_by_hand():
    gt = np.array([2.0, 4.0, 10.0, 20.0])
    pred = np.array([2.0, 5.0, 8.0, 35.0])
    m = compute_errors(gt, pred)
    assert m["abs_rel"] == pytest.approx((0 + 1 / 4 + 2 / 10 + 15 / 20) / 4)
    assert m["sq_rel"] == pytest.approx((0 + 1 / 4 + 4 / 10 + 225 / 20) / 4)
    assert m["rmse"] == pytest.approx(np.sqrt((0 + 1 + 4 + 225) / 4))
    assert m["rmse_log"] == pytest.approx(np.sqrt(np.mean(np.log(gt / pred) ** 2)))
    # ratios max(g/p, p/g): 1, 1.25, 1.25, 1.75 -> < 1.25: 1 of 4 (1.25 is not below); < 1.5625: 3; < 1.953: 4
    assert (m["delta1"], m["delta2"], m["delta3"]) == (0.25, 0.75, 1.0)


def test_per_image_median_scaling_and_the_garg_crop():
    m = garg_mask(375, 1242)
    rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
    assert (rows[0], rows[-1], cols[0], cols[-1]) == (153, 370, 44, 1196)
    rng = np.random.default_rng(0)
    gts = [rng.uniform(2, 70, (375, 1242)) for _ in range(2)]
    preds = [gts[0] * 3.0, gts[1] * 0.5]  # a different scale per image: median scaling fixes each
    r = evaluate_depth(gts, preds)
    assert r["abs_rel"] < 1e-12 and r["n_images"] == 2
    assert r["scale_median"] == pytest.approx(np.median([1 / 3, 2.0]))
    assert evaluate_depth(gts, preds, median_scaling=False)["abs_rel"] > 0.5


@pytest.fixture(scope="module")
def sample():
    return shared_data("kitti_raw_sample")


@pytest.fixture
def one_frame(tmp_path):
    split = tmp_path / "split.txt"
    split.write_text(f"{DRIVE} 0000000005 l\n")
    return split


def _gt(sample):
    k = layout.KittiRaw(sample)
    ln = layout.SplitLine(DRIVE, 5, 2)
    return groundtruth.velodyne_depth(k.calib_dir(ln), k.velodyne(ln), 2)


def test_full_evaluator_on_the_real_frame(sample, one_frame, tmp_path):
    gt = _gt(sample)
    valid = gt > 0
    disp = np.where(valid, 1.0 / np.where(valid, gt, 1.0), 1.0).astype(
        np.float32
    )  # prediction = ground truth, at its size
    np.save(tmp_path / "same.npy", disp[None])
    np.save(tmp_path / "twice.npy", (disp / 2)[None])
    np.save(
        tmp_path / "const.npy", np.full((1, 192, 640), 1 / 7.0, np.float32)
    )  # a constant depth of 7 m at the network size
    same = kitti_depth(None, sample, str(one_frame), predictions=tmp_path / "same.npy")
    assert same["abs_rel"] < 1e-6 and same["delta1"] == 1.0 and same["n_images"] == 1
    twice = kitti_depth(None, sample, str(one_frame), predictions=tmp_path / "twice.npy")
    assert twice["abs_rel"] < 1e-6 and twice["scale_median"] == pytest.approx(0.5, rel=1e-5)
    unscaled = kitti_depth(None, sample, str(one_frame), predictions=tmp_path / "twice.npy", median_scaling=False)
    g = gt[153:371, 44:1197]  # the Garg crop, written out
    g = g[(g > 1e-3) & (g < 80)].astype(np.float64)
    # |2g - g| / g = 1 everywhere, except that the protocol clamps predictions at 80 m (points beyond 40 m here)
    assert unscaled["abs_rel"] == pytest.approx(np.mean(np.abs(np.minimum(2 * g, 80) - g) / g), rel=1e-6)
    assert 0.95 < unscaled["abs_rel"] < 1.0
    const = kitti_depth(None, sample, str(one_frame), predictions=tmp_path / "const.npy")
    c = np.median(g)  # median scaling turns any constant into the median
    assert const["abs_rel"] == pytest.approx(np.mean(np.abs(g - c) / g), rel=1e-6)
    assert const["rmse"] == pytest.approx(np.sqrt(np.mean((g - c) ** 2)), rel=1e-6)


def test_eigen_benchmark_mask_is_monodepth2s_on_the_real_annotated_frame(sample, one_frame, tmp_path):
    """Annotated GT: mask gt > 0 (no Garg crop, no 80 m cap), median scaling, prediction clamped to [1e-3, 80], by hand."""
    k = layout.KittiRaw(sample)
    ln = layout.SplitLine(DRIVE, 5, 2)
    gt = groundtruth.read_depth_png(k.annotated(ln)).astype(np.float64)
    rng = np.random.default_rng(0)
    pred = (np.where(gt > 0, gt, 20.0) * rng.uniform(0.7, 1.4, gt.shape)).astype(
        np.float32
    )  # a noisy prediction at GT size
    np.save(tmp_path / "p.npy", (1.0 / pred)[None])
    res = kitti_depth(None, sample, str(one_frame), benchmark=True, predictions=tmp_path / "p.npy")
    m = gt > 0
    g = gt[m]
    p = (1.0 / cv2_resize_identity(1.0 / pred))[m].astype(np.float64)
    p = np.clip(p * np.median(g) / np.median(p), 1e-3, 80)
    assert not garg_mask(*gt.shape)[m].all()  # the Garg crop would drop some annotated pixels: the rule is visible here
    assert res["abs_rel"] == pytest.approx(np.mean(np.abs(g - p) / g), rel=1e-6)
    assert res["rmse"] == pytest.approx(np.sqrt(np.mean((g - p) ** 2)), rel=1e-6)
    assert res["sq_rel"] == pytest.approx(np.mean((g - p) ** 2 / g), rel=1e-6)
    assert res["n_images"] == 1 and res["ground_truth"] == "annotated"


def cv2_resize_identity(disp):
    """The protocol resizes disparity to the GT size; at the GT size already, that is the identity (checked)."""
    import cv2

    out = cv2.resize(disp.astype(np.float32), (disp.shape[1], disp.shape[0]), interpolation=cv2.INTER_LINEAR)
    assert np.array_equal(out, disp.astype(np.float32))
    return out


def test_ate_on_real_odometry_poses():
    gt = layout.read_poses(shared_data("kitti_odometry_poses", "09.txt"))
    assert len(gt) == 1591
    local = P.local_from_global(gt)
    assert len(P.ate_windows(local, local)) == 1590
    assert P.ate_windows(local, local).max() < 1e-9
    scaled = local.copy()
    scaled[:, :3, 3] *= 3.7
    assert P.ate_windows(scaled, local).max() < 1e-9
    # a hand-derived case: straight forward motion, the first step of the prediction displaced sideways by d
    fwd = np.tile(np.eye(4), (4, 1, 1))
    fwd[:, 2, 3] = 1.0
    pred = fwd.copy()
    d = 0.3
    pred[0, 0, 3] = d
    s = 30 / (30 + 4 * d * d)  # sum(gt.pred)/sum(pred^2) with gt z = 1..4 and pred = (d, 0, k)
    expect = np.sqrt(4 * (s * d) ** 2 + 30 * (s - 1) ** 2) / 5
    assert P.ate(P.chain_xyz(fwd), P.chain_xyz(pred)) == pytest.approx(expect, rel=1e-12)
    assert P.ate_windows(pred, fwd)[0] == pytest.approx(expect, rel=1e-12)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A real checkpoint: camless synth -> camless ingest (not calibrated) -> camless train (a few steps, --focal); built
    once for all xdist workers, the tests only read it."""

    def build(root: Path) -> None:
        r = camless("synth", "--out", root / "video", "--frames", "16", "--size", "192x64", "--seed", "9")
        assert r.returncode == 0, r.stderr[-2000:]
        r = camless(
            "ingest", root / "video", "--out", root / "data" / "synthetic", "--size", "192x64", "--calibrate", "off"
        )
        assert r.returncode == 0, r.stderr[-2000:]
        flags = [x for x in SMALL_TRAIN if x not in ("--camera", "net")]  # --camera video, on a given focal length
        r = camless(
            "train", "--data", root / "data", "--mix", "synthetic", *flags, "--focal", "0.65", "--steps", "2",
            "--out", root / "run",
        )  # fmt: skip
        assert r.returncode == 0, r.stderr[-2000:]

    return built_once(tmp_path_factory, "evalrun", build)


def test_end_to_end_kitti_and_shards(run, sample, one_frame, tmp_path):
    r = camless(
        "eval", "kitti-eigen", run / "run", "--kitti", sample, "--split-file", one_frame, "--json", tmp_path / "k.json"
    )
    assert r.returncode == 0, r.stderr[-2000:]
    j = json.loads((tmp_path / "k.json").read_text())
    assert all(np.isfinite(j[k]) for k in KEYS) and j["n_images"] == 1 and j["split"] == str(one_frame)
    assert j["checkpoint"].endswith("step_00000002.pt") and j["config"]["model"]["encoder"] == "resnet18"
    assert "abs_rel" in r.stdout and "δ<1.25" in r.stdout
    r = camless(
        "eval",
        "kitti-eigen-benchmark",
        run / "run",
        "--kitti",
        sample,
        "--split-file",
        one_frame,
        "--json",
        tmp_path / "b.json",
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((tmp_path / "b.json").read_text())["ground_truth"] == "annotated"
    r = camless("eval", "shards", run / "run", "--data", run / "data" / "synthetic", "--json", "-")  # a pipe
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert all(k in s for k in KEYS + ["n_images", "split", "checkpoint", "config"])
    d = s["datasets"]["synthetic"]
    assert d["n_images"] >= 14 and 0 < d["ate_mean"] < 10 and d["intrinsics"]["fx"]["reference"] == pytest.approx(0.7)
    # the K the run trained the street with (--focal 0.65, its cameras.json), not a self-calibration (the shard has none)
    assert d["intrinsics"]["source"] == "run" and d["intrinsics"]["fx"]["mean"] == pytest.approx(0.65)


def test_calibrate_of_a_video_run_without_its_cameras_is_one_error_line(run, tmp_path):
    """A --camera video run whose cameras.json went missing is not a camera-net run: one error line (it printed the
    untrained camera net's K)."""
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "config.json").write_text((run / "run" / "config.json").read_text())
    (copy / "checkpoints").symlink_to(run / "run" / "checkpoints")
    r = camless("calibrate", copy, "--json", "-")
    assert r.returncode == 2 and "trained with --camera video but its cameras.json is missing" in r.stderr, r.stderr


def test_eval_json_to_every_stdout(run, tmp_path):
    from helpers import json_on_every_stdout

    cmd = [CAMLESS, "eval", "shards", str(run / "run"), "--data", str(run / "data" / "synthetic"), "--json", "-"]
    s = json_on_every_stdout(cmd, tmp_path, modes=("file", "devnull"))  # (a pipe: test_end_to_end_kitti_and_shards)
    assert s["datasets"]["synthetic"]["n_images"] >= 14 and all(k in s for k in KEYS)


def test_missing_files_are_counted(run, sample, tmp_path):
    split = tmp_path / "split.txt"
    split.write_text(
        f"{DRIVE} 0000000005 l\n{DRIVE} 0000000006 l\n{DRIVE} 0000000007 l\n2011_09_26/2011_09_26_drive_0002_sync 1 l\n"
    )
    r = camless("eval", "kitti-eigen", run / "run", "--kitti", sample, "--split-file", split)
    assert r.returncode == 2 and "3 of 4 split frames" in r.stderr and "0000000006.png" in r.stderr
    r = camless(
        "eval",
        "kitti-eigen",
        run / "run",
        "--kitti",
        sample,
        "--split-file",
        split,
        "--skip-missing",
        "--json",
        tmp_path / "j.json",
    )
    assert r.returncode == 0 and "3 split frames skipped" in r.stderr
    j = json.loads((tmp_path / "j.json").read_text())
    assert j["n_images"] == 1 and j["n_skipped"] == 3


def test_foreign_or_corrupt_checkpoints_are_clear_errors(run, sample, one_frame, tmp_path):
    from camless_wild import run_folder

    ck = run_folder.load_checkpoint(run_folder.latest(run / "run"))
    ck["model_options"]["encoder"] = "resnet50"  # weights of a resnet18 described as a resnet50
    torch.save(ck, tmp_path / "other.pt")
    import torchvision

    torch.save(torchvision.models.resnet18(weights=None).state_dict(), tmp_path / "torchvision.pt")
    (tmp_path / "corrupt.pt").write_bytes(b"PK\x03\x04 definitely not a checkpoint")
    from camless_wild.errors import CamlessError
    from camless_wild.inference import load_model

    for f, msg in (
        ("other.pt", "does not fit a resnet50"),
        ("torchvision.pt", "not a camless checkpoint"),
        ("corrupt.pt", "cannot be read"),
        ("nowhere", "neither a checkpoint file nor a run folder"),
    ):
        with pytest.raises(CamlessError, match=msg):
            load_model(tmp_path / f, "cpu")
    # the CLI contract, once: exit 2 and one error line, no traceback
    r = camless("eval", "kitti-eigen", tmp_path / "corrupt.pt", "--kitti", sample, "--split-file", one_frame)
    assert (
        r.returncode == 2
        and r.stderr.count("error:") == 1
        and "cannot be read" in r.stderr
        and "Traceback" not in r.stderr
    )
