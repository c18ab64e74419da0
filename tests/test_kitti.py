"""KITTI: the Eigen ground truth on the real frame, intrinsics, split lists, and `kitti prepare` on a built tree."""

import sys
from pathlib import Path

import cli_runner
import cv2
import h5py
import numpy as np
import pytest
from conftest import shared_data
from helpers import build_kitti_tree, run_with_file_size_limit

from camless_wild.data.kitti import groundtruth, layout
from camless_wild.data.kitti import prepare as kitti_prepare
from camless_wild.errors import CamlessError, DataError

CAMLESS = str(Path(sys.executable).with_name("camless"))
DRIVE = "2011_09_26/2011_09_26_drive_0001_sync"
FX, FY, CX, CY = 721.5377, 721.5377, 609.5593, 172.854  # P_rect_02 of 2011_09_26


def camless(*args):
    return cli_runner.run([CAMLESS, *map(str, args)], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def sample() -> Path:
    return shared_data("kitti_raw_sample")


def test_eigen_ground_truth_and_the_two_depth_conventions(sample):
    k = layout.KittiRaw(sample)
    ln = layout.SplitLine(DRIVE, 5, 2)
    gt = groundtruth.velodyne_depth(k.calib_dir(ln), k.velodyne(ln), 2)  # depth = velodyne x (the published protocol)
    assert gt.shape == (375, 1242)
    assert int((gt > 0).sum()) == 19180
    z = groundtruth.velodyne_depth(k.calib_dir(ln), k.velodyne(ln), 2, depth="camera_z")
    ann = groundtruth.read_depth_png(k.annotated(ln))
    both = (z > 0) & (ann > 0)
    rel_z = np.median(np.abs(z[both] - ann[both]) / ann[both])
    both_x = (gt > 0) & (ann > 0)
    rel_x = np.median(np.abs(gt[both_x] - ann[both_x]) / ann[both_x])
    assert rel_z < 0.01  # 0.62 %: the annotated ground truth uses camera z
    assert 0.012 < rel_x < 0.025  # 1.7 %: velodyne x is a different quantity
    assert rel_x > 2 * rel_z


def test_intrinsics_from_calib_and_after_resize(sample):
    K, size = layout.raw_intrinsics(sample / "2011_09_26", 2)
    assert size == (1242, 375)
    n = layout.normalise_K(K, size)
    assert n == pytest.approx((0.581, 1.924, 0.491, 0.461), abs=5e-4)
    from camless_wild.geometry import adjust_intrinsics

    crop = kitti_prepare.crop_plan("crop", 1242, 375, 640, 192)
    s = 640 / 1242
    assert (crop.resized_w, crop.resized_h, crop.y0) == (640, 193, 0)  # round(375 * 640/1242) = 193, centre crop 0..191
    got = adjust_intrinsics(n, size, crop.scale, crop.crop)
    sy = 193 / 375
    assert got == pytest.approx(
        (FX * s / 640, FY * sy / 192, (s * (CX + 0.5) - 0.5) / 640, (sy * (CY + 0.5) - 0.5) / 192), rel=1e-6
    )
    direct = kitti_prepare.crop_plan("direct", 1242, 375, 640, 192)
    got_d = adjust_intrinsics(n, size, direct.scale, direct.crop)
    # stretching keeps fx/W and fy/H; the principal point moves by half a pixel of each size
    assert got_d == pytest.approx(
        (FX / 1242, FY / 375, CX / 1242 + 0.5 / 1242 - 0.5 / 640, CY / 375 + 0.5 / 375 - 0.5 / 192), rel=1e-6
    )


def test_split_lists_are_packaged_and_parsed():
    eigen = layout.read_split("eigen")
    assert len(eigen) == 697 and eigen[0] == layout.SplitLine("2011_09_26/2011_09_26_drive_0002_sync", 69, 2)
    assert len(layout.read_split("eigen_benchmark")) == 652
    assert len(layout.read_split("eigen_zhou")) == 39810 and len(layout.read_split("eigen_zhou_val")) == 4424
    odom = layout.read_split("odom_09")
    assert len(odom) == 1590 and odom[0] == layout.SplitLine("09", 0, 2)
    assert len(layout.read_split("odom_10")) == 1200
    with pytest.raises(CamlessError, match="neither a known split"):
        layout.read_split("eigen_typo")


def test_export_gt_cli_and_missing_files(sample, tmp_path):
    split = tmp_path / "split.txt"
    split.write_text(f"{DRIVE} 0000000005 l\n")
    r = camless("kitti", "export-gt", sample, "--split", split, "--out", tmp_path / "gt.npz")
    assert r.returncode == 0, r.stderr
    depths, files = groundtruth.load_gt(tmp_path / "gt.npz")
    assert len(depths) == 1 and int((depths[0] > 0).sum()) == 19180 and files == [f"{DRIVE} 0000000005 l"]
    r = camless("kitti", "export-gt", sample, "--split", split, "--out", tmp_path / "ann.npz", "--source", "annotated")
    assert r.returncode == 0
    ann, _ = groundtruth.load_gt(tmp_path / "ann.npz")
    assert int((ann[0] > 0).sum()) == 90839
    split.write_text(f"{DRIVE} 0000000005 l\n{DRIVE} 0000000006 l\n{DRIVE} 0000000007 l\n")
    r = camless("kitti", "export-gt", sample, "--split", split, "--out", tmp_path / "gt2.npz")
    assert (
        r.returncode == 2
        and "2 of 3 split frames have no velodyne ground truth" in r.stderr
        and "0000000006.bin" in r.stderr
    )
    r = camless("kitti", "export-gt", sample, "--split", split, "--out", tmp_path / "gt2.npz", "--skip-missing")
    assert r.returncode == 0 and "2 skipped" in r.stdout
    assert len(groundtruth.load_gt(tmp_path / "gt2.npz")[0]) == 1
    split.write_text(f"{DRIVE} 0000000006 l\n{DRIVE} 0000000007 l\n")  # nothing there: no empty file written
    r = camless("kitti", "export-gt", sample, "--split", split, "--out", tmp_path / "gt3.npz", "--skip-missing")
    assert r.returncode == 2 and "none of the 2 split frames" in r.stderr and not (tmp_path / "gt3.npz").exists()
    np.save(tmp_path / "plain.npy", np.zeros(3))
    (tmp_path / "text.npz").write_text("not a zip")
    np.savez(tmp_path / "other.npz", x=np.zeros(2))
    for name in ("plain.npy", "text.npz", "other.npz"):  # a file that is not ground truth: one clear error
        with pytest.raises(DataError, match="is not a ground-truth .npz"):
            groundtruth.load_gt(tmp_path / name)


@pytest.fixture(scope="module")
def tree(tmp_path_factory, sample) -> Path:
    return build_kitti_tree(
        tmp_path_factory.mktemp("kitti"), sample, shared_data("videos", "udacity_lanelines_solidWhiteRight.mp4")
    )


def test_kitti_prepare_on_a_built_tree(tree, tmp_path):
    split = tmp_path / "split.txt"
    split.write_text(
        "\n".join(
            [
                "2011_09_26/2011_09_26_drive_0001_sync 0 l",  # no t-1: skipped
                "2011_09_26/2011_09_26_drive_0001_sync 3 l",
                "2011_09_26/2011_09_26_drive_0001_sync 4 l",
                "2011_09_26/2011_09_26_drive_0001_sync 8 l",
                "2011_09_26/2011_09_26_drive_0001_sync 9 l",  # no t+1: skipped
                "2011_09_26/2011_09_26_drive_0001_sync 5 r",
                "2011_09_26/2011_09_26_drive_0002_sync 1 l",
                "2011_09_26/2011_09_26_drive_0002_sync 2 l",  # frame 3 missing: skipped
            ]
        )
        + "\n"
    )
    out = tmp_path / "kitti"
    r = camless("kitti", "prepare", tree, "--split", split, "--out", out, "--size", "320x96")
    assert r.returncode == 0, r.stderr
    assert "3 of 8 targets skipped" in r.stdout
    shards = {p.stem: p for p in (out / "shards").glob("*.h5")}
    assert set(shards) == {
        "2011_09_26_drive_0001_sync_02",
        "2011_09_26_drive_0001_sync_03",
        "2011_09_26_drive_0002_sync_02",
    }
    expect = {
        "2011_09_26_drive_0001_sync_02": ([2, 3, 4, 5, 7, 8, 9], [0, 0, 0, 0, 1, 1, 1], [0, 1, 1, 0, 0, 1, 0], 2),
        "2011_09_26_drive_0001_sync_03": ([4, 5, 6], [0, 0, 0], [0, 1, 0], 0),
        "2011_09_26_drive_0002_sync_02": ([0, 1, 2], [0, 0, 0], [0, 1, 0], 1),
    }
    for name, (idx, seg, tgt, skipped) in expect.items():
        with h5py.File(shards[name], "r") as f:
            assert f["source_index"][:].tolist() == idx
            assert f["segment"][:].tolist() == seg
            assert f["is_target"][:].tolist() == tgt
            assert f.attrs["kind"] == "kitti" and f.attrs["n_skipped_targets"] == skipped
            img = cv2.imdecode(np.asarray(f["frames"][0]), cv2.IMREAD_COLOR)
            assert img.shape == (96, 320, 3)
            s = 320 / 1242
            rh = round(375 * s)  # 97
            y0 = (rh - 96) // 2
            fx, fy, cx, cy = f.attrs["intrinsics_normalized"]
            sy = rh / 375  # pixel centres at integers: u -> s(u + 1/2) - 1/2, then the crop
            assert (fx, fy, cx, cy) == pytest.approx(
                (FX * s / 320, FY * sy / 96, (s * (CX + 0.5) - 0.5) / 320, (sy * (CY + 0.5) - 0.5 - y0) / 96), rel=1e-6
            )
            assert np.all(np.diff(f["timestamp"][:]) > 0)
    # the stored frame is the real frame, resized and cropped
    with h5py.File(shards["2011_09_26_drive_0002_sync_02"], "r") as f:
        got = cv2.imdecode(np.asarray(f["frames"][1]), cv2.IMREAD_COLOR).astype(np.float32)
    src = cv2.imread(str(tree / "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000001.png"))
    ref = cv2.resize(src, (320, 97), interpolation=cv2.INTER_AREA)[0:96].astype(np.float32)
    assert np.abs(got - ref).mean() < 2.0
    # direct resize: stretched; fx/W and fy/H as in the source, the principal point moved by half a pixel of each size
    r = camless(
        "kitti",
        "prepare",
        tree,
        "--split",
        split,
        "--out",
        tmp_path / "direct",
        "--size",
        "320x96",
        "--resize",
        "direct",
    )
    assert r.returncode == 0, r.stderr
    with h5py.File(tmp_path / "direct" / "shards" / "2011_09_26_drive_0002_sync_02.h5", "r") as f:
        assert tuple(f.attrs["intrinsics_normalized"]) == pytest.approx(
            (FX / 1242, FY / 375, (CX + 0.5) / 1242 - 0.5 / 320, (CY + 0.5) / 375 - 0.5 / 96), rel=1e-6
        )


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE and SIGXFSZ as on Linux")
def test_a_drive_the_disk_refuses_stops_kitti_prepare_with_one_line_and_a_rerun_finishes(tree, tmp_path):
    """A full disk (a file size limit here, which the kernel refuses the same way): one error line and exit 2, no
    traceback and no temp file left; with room again the same command prepares every drive."""
    from camless_wild.data.shards import list_shards

    split = tmp_path / "split.txt"
    split.write_text(
        "2011_09_26/2011_09_26_drive_0001_sync 3 l\n2011_09_26/2011_09_26_drive_0001_sync 4 l\n"
        "2011_09_26/2011_09_26_drive_0002_sync 1 l\n"
    )
    out = tmp_path / "kitti"
    args = ["kitti", "prepare", tree, "--split", split, "--out", out, "--size", "320x96"]
    # measured: each shard ~103 kB, refused with the 1 MB of ShardWriter's ROOM_MARGIN on top under a 1.05 MB limit
    r = run_with_file_size_limit(1_050_000, [CAMLESS, *args])
    text = r.stdout + r.stderr
    assert r.returncode == 2, text
    errors = [x for x in text.splitlines() if x.startswith("error:")]
    assert len(errors) == 1 and "cannot write" in errors[0] and "(File too large; " in errors[0], text
    assert errors[0].endswith("then rerun the same command: the drives already prepared are kept"), errors
    assert "Traceback" not in text and "Exception ignored" not in text, text
    assert not list(out.rglob("*.h5")) and not list(out.rglob("*.tmp*"))
    r = camless(*args)
    assert r.returncode == 0, r.stderr
    assert sorted(p.stem for p in list_shards(out)) == [
        "2011_09_26_drive_0001_sync_02",
        "2011_09_26_drive_0002_sync_02",
    ]


def test_kitti_prepare_clear_errors(tree, tmp_path):
    split = tmp_path / "split.txt"
    split.write_text(
        "2011_09_26/2011_09_26_drive_0001_sync 3 l\n2011_09_28/2011_09_28_drive_0001_sync 3 l\n"
        "2011_09_26/2011_09_26_drive_0099_sync 3 l\n"
    )
    with pytest.raises(CamlessError, match="2 of 3 drives named by the split are missing") as e:
        kitti_prepare.prepare(tree, str(split), tmp_path / "o")
    assert "2011_09_26/2011_09_26_drive_0099_sync" in str(e.value) and "2011_09_28/2011_09_28_drive_0001_sync" in str(
        e.value
    )
    assert not (tmp_path / "o" / "shards").exists() or not list((tmp_path / "o" / "shards").iterdir())
    r = camless(
        "kitti", "prepare", tmp_path / "nowhere", "--split", split, "--out", tmp_path / "o"
    )  # the CLI contract, once
    assert (
        r.returncode == 2
        and r.stderr.count("error:") == 1
        and "KITTI root" in r.stderr
        and "does not exist" in r.stderr
    )


def test_a_crafted_ground_truth_file_cannot_run_code(tmp_path):
    """monodepth2's gt_depths.npz is a pickled object array; a pickle can run code. load_gt rebuilds numpy arrays only."""
    import os

    gts = [np.random.rand(5, 7).astype(np.float32), np.random.rand(4, 9).astype(np.float32)]
    arr = np.empty(2, dtype=object)
    arr[0], arr[1] = gts
    np.savez_compressed(tmp_path / "gt_depths.npz", data=arr)  # the shape monodepth2 writes
    got, _ = groundtruth.load_gt(tmp_path / "gt_depths.npz")
    assert [g.shape for g in got] == [(5, 7), (4, 9)] and np.array_equal(got[1], gts[1])
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = np.empty(1, dtype=object)
    evil[0] = Payload()
    np.savez(tmp_path / "evil.npz", data=evil)
    with pytest.raises(CamlessError, match="pickled objects other than depth arrays"):
        groundtruth.load_gt(tmp_path / "evil.npz")
    assert not marker.exists()
