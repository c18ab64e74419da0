"""Self-calibration with real pycolmap on small rendered streets (a turning one within 5 %, a straight one undetermined,
a bent lens), the camera in shards and manifests, kills and resumes, bad videos; the rules by hand: test_calib_rules.py."""

import json
import os
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import cli_runner
import numpy as np
import pytest
from conftest import built_once, shared_data

from camless_wild.camera import calib_windows, selfcalib, sfm
from camless_wild.world.synth import SynthConfig

CAMLESS = str(Path(sys.executable).with_name("camless"))


def camless(*args, **kw):
    return cli_runner.run([CAMLESS, *map(str, args)], capture_output=True, text=True, timeout=900, **kw)


TURNING = dict(seed=11, fx_norm=0.62, cx_norm=0.51, cy_norm=0.49, frames=64, supersample=2)  # two windows of 30
STRAIGHT = dict(seed=12, fx_norm=0.62, cx_norm=0.5, cy_norm=0.5, frames=64, supersample=1, yaw_amplitude=0.0,
                pitch_amplitude=0.0, roll_amplitude=0.0)  # fmt: skip


@pytest.fixture(scope="module")
def streets(tmp_path_factory) -> Path:
    from camless_wild.world.synth import write_synthetic

    def build(out: Path) -> None:
        for name, kw in (("turning", TURNING), ("straight", STRAIGHT)):
            cfg = replace(SynthConfig(), width=640, height=192, **kw)
            write_synthetic(out, cfg, name, workers=2)[1].unlink()

    return built_once(tmp_path_factory, "streets640", build)


def test_calibrate_video_finds_the_turning_streets_camera(streets, tmp_path):
    from helpers import json_on_every_stdout

    c = json_on_every_stdout(
        [CAMLESS, "calibrate", str(streets / "turning.mp4"), "--json", "-"], tmp_path, modes=("file",)
    )
    assert c["status"] == "determined", c["reason"]
    assert abs(c["f_norm"] / TURNING["fx_norm"] - 1) < 0.05, c["f_norm"]
    for k in ("reason", "f_norm_spread", "windows", "seconds", "fx", "fy", "cx", "cy"):
        assert k in c
    assert c["fx"] == pytest.approx(c["f_norm"] * 640) and c["fy"] == pytest.approx(c["fx"])  # square, same size
    # the principal point: the windows' where they agree on it (truth 0.51 W, 0.49 H), else the centre (pixel centres at
    # integers); the output says which
    if c["principal_point_from"] == "refined":
        assert abs(c["cx"] - (0.51 * 640 - 0.5)) < 0.02 * 640 and abs(c["cy"] - (0.49 * 192 - 0.5)) < 0.02 * 192
        assert [c["cx"], c["cy"]] == pytest.approx(c["principal_point"])  # stored and original frames are one size
    else:
        assert c["principal_point_from"] == "centre" and (c["cx"], c["cy"]) == pytest.approx((319.5, 95.5))
    assert c["lens"] == "pinhole" and c["k1"] == 0.0 and c["decided_by"] == "windows"
    assert c["n_agreeing"] >= 2 and sum(w["agrees"] for w in c["windows"]) == c["n_agreeing"]
    spans = sorted(
        w["frames"] for w in c["windows"]
    )  # 64 frames: two windows of 30 consecutive frames that do not overlap
    assert len(spans) == 2 and spans[0][1] <= spans[1][0] and all(b - a == 30 for a, b in spans)
    assert all(w["stride"] == 1 and w["images"] == calib_windows.WINDOW_IMAGES for w in c["windows"])


def ingest_killed_when(video: Path, out: Path, ready, timeout: float, during: str):
    """`camless ingest VIDEO --out OUT` killed (SIGKILL) a second after ready(process) is true -> (the process, its one
    shard, (decode seconds, frames) of that shard, which has no camera yet)."""
    import signal
    import time

    from camless_wild.data.shards import ShardReader, list_shards

    p = subprocess.Popen(
        [CAMLESS, "ingest", str(video), "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + timeout
    while time.time() < deadline and p.poll() is None and not ready(p):
        time.sleep(0.1)
    time.sleep(1.0)
    assert p.poll() is None, f"the kill must land during {during}"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    (shard,) = list_shards(out)
    with ShardReader(shard) as r:
        assert r.valid() and r.video_camera is None
        return p, shard, (r.attrs["seconds"], r.n_frames)


def test_ingest_stores_the_camera_and_a_kill_during_calibration_costs_only_the_calibration(streets, tmp_path):
    """The straight street: ingest killed while it calibrates, then the same command again; the shard is kept (not
    decoded again) and gets the camera, `undetermined`; the manifest has one row with the calibration columns."""

    import pandas as pd

    from camless_wild.data.shards import ShardReader, list_shards

    out = tmp_path / "data"
    # the shard is committed: calibration starts
    p, shard, decoded = ingest_killed_when(
        streets / "straight.mp4", out, lambda p: list_shards(out), 300, "calibration"
    )
    r = camless("ingest", streets / "straight.mp4", "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert list_shards(out) == [shard] and not list(out.rglob("*.tmp*"))
    with ShardReader(shard) as rd:
        cam = rd.video_camera
        assert (rd.attrs["seconds"], rd.n_frames) == decoded  # the frames were not decoded again
        assert rd.attrs["schema_version"] == 3 and rd.attrs["video_camera_status"] == "undetermined"
    assert cam["status"] == "undetermined" and cam["f_norm"] is None, cam
    assert cam["reason"].split(":")[0] in ("reconstruction failed", "no turn"), cam["reason"]
    m = pd.read_csv(out / "manifest.csv", keep_default_na=False)
    assert len(m) == 1 and m.status[0] == "ok" and m.calib_status[0] == "undetermined" and m.f_norm[0] == ""
    assert float(m.calib_seconds[0]) > 0 and m.calib_windows[0] == f"0/{cam['n_windows']}"
    assert "cameras: 0 of 1 videos determined" in r.stdout
    # the killed process's COLMAP folder (left behind: the kill skips its cleanup) went with the next calibration
    assert not list(Path(tempfile.gettempdir()).glob(f"{sfm.WORK_PREFIX}{p.pid}-*"))


# a lens that bends (barrel, k1 -0.25 at f/W 0.90): its windows do not agree, its long reconstruction decides
BENT = dict(seed=13, fx_norm=0.90, cx_norm=0.51, cy_norm=0.48, k1=-0.25, frames=120, supersample=1)


@pytest.fixture(scope="module")
def bent_street(tmp_path_factory) -> Path:
    from camless_wild.world.synth import write_synthetic

    def build(out: Path) -> None:
        write_synthetic(out, replace(SynthConfig(), width=640, height=192, **BENT), "bent", workers=2)[1].unlink()

    return built_once(tmp_path_factory, "bent640", build)


def test_a_kill_during_the_long_reconstruction_and_the_bent_lens_it_finds(bent_street, tmp_path):
    """Ingest of a street seen through a barrel lens, killed (SIGKILL) while its long reconstruction maps, then the same
    command again: one shard, not decoded again, whose camera the long reconstruction determined, f and k1 near the
    truth (undistorted frames: what remained of the bend is small); the shard and manifest carry lens, k1, decided_by."""

    import pandas as pd

    from camless_wild.data.shards import ShardReader, list_shards

    out = tmp_path / "data"
    work = Path(tempfile.gettempdir())
    p, shard, decoded = ingest_killed_when(
        bent_street / "bent.mp4",
        out,
        lambda p: list(work.glob(f"{sfm.WORK_PREFIX}{p.pid}-*/long*.db")),  # a long reconstruction's start maps
        600,
        "the long reconstruction",
    )
    r = camless("ingest", bent_street / "bent.mp4", "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert list_shards(out) == [shard] and not list(out.rglob("*.tmp*"))
    with ShardReader(shard) as rd:
        cam = rd.video_camera
        assert (rd.attrs["seconds"], rd.n_frames) == decoded
        assert rd.attrs["schema_version"] == 3 and rd.attrs["video_camera_status"] == "determined"
    assert cam["status"] == "determined" and cam["decided_by"] == "long reconstruction", cam["reason"]
    assert abs(cam["f_norm"] / BENT["fx_norm"] - 1) < 0.03 and cam["lens"] == "radial"
    assert abs(cam["k1"] - BENT["k1"]) < 0.03, cam["k1"]
    starts = cam["long"]
    assert len(starts) == len(sfm.STARTS) and any(s["counts"] for s in starts)
    m = pd.read_csv(out / "manifest.csv", keep_default_na=False)
    assert len(m) == 1 and m.calib_status[0] == "determined" and m.calib_by[0] == "long reconstruction"
    assert float(m.k1[0]) == pytest.approx(cam["k1"], abs=1e-4) and float(m.f_norm[0]) == pytest.approx(cam["f_norm"])
    assert not list(work.glob(f"{sfm.WORK_PREFIX}{p.pid}-*"))


def test_calibrate_a_dataset_folder_without_decoding_again(tmp_path):
    """Shards made with --calibrate off (or before schema 2) get their camera from their stored frames."""
    from helpers import encode_mp4, moving_texture

    from camless_wild.data.shards import ShardReader, list_shards

    video = encode_mp4(tmp_path / "short.mp4", moving_texture(24, 640, 360, speed=5.0))
    out = tmp_path / "data"
    r = camless("ingest", video, "--out", out, "--calibrate", "off")
    assert r.returncode == 0, r.stderr[-2000:]
    (shard,) = list_shards(out)
    with ShardReader(shard) as rd:
        assert rd.video_camera is None and rd.attrs["schema_version"] == 3
    r = camless("calibrate", out, "--json", "-")
    assert r.returncode == 0, r.stderr[-2000:]
    (row,) = json.loads(r.stdout)["calibrated"]
    assert row["calib_status"] == "undetermined" and row["f_norm"] is None  # 24 frames: too few for two windows
    with ShardReader(shard) as rd:
        assert rd.video_camera["reason"].startswith("too few frames")
    r = camless("calibrate", out, "--json", "-")  # nothing left to do
    assert r.returncode == 0 and json.loads(r.stdout)["calibrated"] == []
    r = camless("calibrate", tmp_path / "nowhere")
    assert r.returncode == 2 and r.stderr.count("error:") == 1
    (tmp_path / "text.mp4").write_text("not a video")  # a file that is no video at all: an error, not a status
    r = camless("calibrate", tmp_path / "text.mp4")
    assert r.returncode == 2 and r.stderr.strip().startswith("error: text.mp4 is not a video"), r.stderr
    r = camless("calibrate", tmp_path / "text.mp4", tmp_path / "text.mp4")  # RUN VIDEO without a run
    assert r.returncode == 2 and "is not a run" in r.stderr, r.stderr


def test_bad_videos_get_a_clear_status(tmp_path):
    """A 2-frame video, a static one, a portrait one, a looped one and one with a damaged frame in the middle: a
    status and a reason, never a crash, never a focal length without `determined`."""
    import av
    from helpers import encode_mp4, moving_texture

    from camless_wild.calibrate import self_calibrate_video

    two = encode_mp4(tmp_path / "two.mp4", moving_texture(2, 640, 360))
    static = encode_mp4(tmp_path / "static.mp4", moving_texture(40, 640, 360, speed=0.0))
    portrait = encode_mp4(tmp_path / "portrait.mp4", moving_texture(30, 360, 640))
    # 36 frames, 14 stored: fewer than calib_long.MIN_ALL_FRAMES, so no reconstruction of all frames (on a planar
    # texture it finds no turn, after 28 s of matching and mapping)
    texture = encode_mp4(tmp_path / "texture.mp4", moving_texture(36, 640, 360, speed=5.0))
    with av.open(str(texture)) as v:
        packets = [(p.pos, p.size) for p in v.demux(video=0) if p.size]
    # the middle frame's packet, past its first quarter, overwritten: the decoder rejects it (the frame is lost)
    pos, size = packets[len(packets) // 2]
    bad = bytearray(texture.read_bytes())
    bad[pos + size // 4 : pos + size] = np.random.default_rng(0).integers(0, 256, size - size // 4, np.uint8).tobytes()
    damaged = tmp_path / "damaged.mp4"
    damaged.write_bytes(bytes(bad))
    # a real clip looped (as in benchmarks/ingest.py): before the windows were checked for repeats it came out
    # `determined` from three copies of one 16-frame stretch agreeing to the last digit
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        from ingest import loop_video
    finally:
        sys.path.pop(0)
    looped = tmp_path / "looped.mp4"
    loop_video(shared_data("videos", "udacity_vehicle_detection_test_video.mp4"), looped, 456)
    c = self_calibrate_video(looped)
    assert c["status"] == "undetermined" and "looped or repeated" in c["reason"], c["reason"]
    for video, reason in ((two, "too few frames"), (static, "too few frames"), (portrait, "unusable video")):
        c = self_calibrate_video(video)
        assert c["status"] == "undetermined" and c["reason"].startswith(reason), (video.name, c["reason"])
        assert c["f_norm"] is None and c["fx"] is None
    assert "portrait" in self_calibrate_video(portrait)["reason"]
    c = self_calibrate_video(damaged)
    assert c["status"] in selfcalib.STATUSES and c["reason"].split(":")[0] in ("",) + selfcalib.REASONS
    assert (c["f_norm"] is None) == (c["status"] == "undetermined")
    # the damage is reported, and the frames either side of the lost one are not taken for neighbours: a new segment
    # starts after it (windows and triplets never span the hole); the same video undamaged is one segment
    assert c["damaged_packets"] == 1 and c["segments"] == 2, (c.get("damaged_packets"), c.get("segments"))
    c = self_calibrate_video(texture)
    assert c["damaged_packets"] == 0 and c["segments"] == 1


def test_pycolmap_missing_is_one_error_line_and_keeps_the_shards(streets, tmp_path):
    from camless_wild.data.shards import list_shards

    fake = tmp_path / "fake"
    (fake / "pycolmap").mkdir(parents=True)
    (fake / "pycolmap" / "__init__.py").write_text("raise ImportError('this pycolmap is broken')\n")
    env = {**os.environ, "PYTHONPATH": str(fake)}
    out = tmp_path / "data"
    assert camless("ingest", streets / "straight.mp4", "--out", out, "--calibrate", "off").returncode == 0
    before = {p: p.stat().st_mtime_ns for p in list_shards(out)}
    for args in (("ingest", streets / "straight.mp4", "--out", out), ("calibrate", streets / "turning.mp4")):
        r = camless(*args, env=env)
        assert r.returncode == 2 and r.stderr.count("error:") == 1 and "pycolmap" in r.stderr, r.stderr
        assert "pip install" in r.stderr
    assert {p: p.stat().st_mtime_ns for p in list_shards(out)} == before  # the work done is kept
    r = camless("info", "--json", "-", env=env)
    assert r.returncode == 0 and json.loads(r.stdout)["pycolmap"] is None


def test_eval_intrinsics_on_an_odometry_layout_reports_each_sequences_self_calibration(streets, tmp_path):
    """`camless eval intrinsics RUN --odom ROOT --seq 09` on a KITTI-odometry stand-in (the turning street's frames as
    sequences/09/image_2/*.png, its camera as P2 in calib.txt, poses/09.txt): per sequence the self-calibrated K
    against calib.txt, and for a --camera net run also the camera net's K over pairs (the paper's rows)."""
    import av
    import cv2

    root = tmp_path / "odom"
    images = root / "sequences" / "09" / "image_2"
    images.mkdir(parents=True)
    with av.open(str(streets / "turning.mp4")) as c:
        n = 0
        for n, frame in enumerate(c.decode(video=0), 1):
            cv2.imwrite(str(images / f"{n - 1:06d}.png"), frame.to_ndarray(format="bgr24"))
    t = TURNING
    fx, cx, cy = t["fx_norm"] * 640, t["cx_norm"] * 640, t["cy_norm"] * 192
    (root / "sequences" / "09" / "calib.txt").write_text(
        "".join(f"P{i}: {fx} 0 {cx} 0 0 {fx} {cy} 0 0 0 1 0\n" for i in range(4))
    )
    (root / "poses").mkdir()
    (root / "poses" / "09.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * n)  # ATE is not what this test reads
    data = tmp_path / "data"
    r = cli_runner.run(
        [CAMLESS, "ingest", str(streets / "turning.mp4"), "--out", str(data / "wild"), "--calibrate", "off"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-1500:]
    small = ["--size", "192x64", "--batch-size", "2", "--encoder", "resnet18", "--pose-encoder", "resnet18"]
    r = cli_runner.run(
        [CAMLESS, "train", "--data", str(data), "--mix", "wild", *small, "--pretrained", "none", "--steps", "1"]
        + ["--workers", "0", "--camera", "net", "--out", str(tmp_path / "run")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-1500:]
    r = cli_runner.run(
        [CAMLESS, "eval", "intrinsics", str(tmp_path / "run"), "--odom", str(root), "--seq", "09", "--json", "-"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-1500:]
    seq = json.loads(r.stdout)["sequences"]["09"]
    c = seq["self_calibration"]
    assert c["status"] == "determined", c
    assert c["intrinsics"]["fx"]["reference"] == pytest.approx(t["fx_norm"], rel=1e-6)
    assert abs(c["intrinsics"]["fx"]["pct_error"]) < 5, c["intrinsics"]["fx"]
    net = seq["intrinsics"]  # the camera net's K, one step from its initialisation (f = W/2): far from the truth
    assert net["fx"]["reference"] == pytest.approx(t["fx_norm"], rel=1e-6) and abs(net["fx"]["mean"] - 0.5) < 0.01
    assert "self-calibrated" in r.stderr or "self-calibration" in r.stderr  # the table
    # `camless calibrate RUN` of a --camera net run: its videos, each with the camera net's K over its frame pairs
    r = cli_runner.run([CAMLESS, "calibrate", str(tmp_path / "run"), "--json", "-"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-1500:]
    (v,) = json.loads(r.stdout)["videos"]
    assert v["dataset"] == "wild" and v["n_pairs"] == TURNING["frames"] - 1 and abs(v["fx"]["mean"] - 0.5) < 0.01
