"""A video too short for two windows: one reconstruction of all its stored frames across segments, with real pycolmap
on real clips of benchmarks/data (their calibration in its cameras.json): TUM's 17 frames a second apart, which the
motion filter cuts into three segments, determined; 24 frames of straight KITTI driving undetermined."""

import json
from pathlib import Path

import av

from camless_wild.calibrate import self_calibrate_video
from camless_wild.camera import calib_long

DATA = Path(__file__).resolve().parents[1] / "benchmarks" / "data"


def test_a_short_turning_clip_is_determined_by_all_its_frames():
    name = "tum_fr3_office_1hz_turn.mp4"
    cam = json.loads((DATA / "cameras.json").read_text())[name]
    c = self_calibrate_video(DATA / name)
    assert c["segments"] >= 2 and c["frames"] < 2 * calib_long.MIN_ALL_FRAMES  # no two windows in one segment
    assert c["status"] == "determined" and c["decided_by"] == "whole-video reconstruction", c["reason"]
    assert all(s["counts"] and s["of"] == "all frames" for s in c["long"])
    assert abs(c["fx"] / cam["fx"] - 1) <= 0.03, (c["fx"], cam["fx"])


def test_a_short_straight_clip_stays_undetermined(tmp_path):
    clip = tmp_path / "straight24.mp4"
    with av.open(str(DATA / "kitti_odom06_straight.mp4")) as src, av.open(str(clip), "w") as out:
        s = out.add_stream("libx264", rate=10)
        s.width, s.height, s.pix_fmt = 1226, 370, "yuv420p"
        for k, frame in enumerate(src.decode(video=0)):
            if k == 24:
                break
            for p in s.encode(frame.reformat(format="yuv420p")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    c = self_calibrate_video(clip)
    assert c["status"] == "undetermined" and c["f_norm"] is None and c["fx"] is None
    assert c["reason"].startswith("too few frames") and "one reconstruction of all 24 frames" in c["reason"], c[
        "reason"
    ]
    assert not all(s["counts"] for s in c["long"])  # a start may find a phantom turn; not every start does
