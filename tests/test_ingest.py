"""camless ingest end to end: real HTTP on 127.0.0.1, real PyAV, real HDF5, a real kill -9, a real Dask cluster."""

import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cli_runner
import h5py
import numpy as np
import pandas as pd
import pytest
from conftest import shared_data
from helpers import HttpServer, encode_mp4, moving_texture, run_with_file_size_limit

from camless_wild.data.download import DownloadOptions
from camless_wild.data.frames import decode_jpeg
from camless_wild.data.ingest import IngestOptions, ingest
from camless_wild.data.motion import MotionOptions
from camless_wild.data.shards import read_attrs
from camless_wild.data.sources import expand_sources

CAMLESS = str(Path(sys.executable).with_name("camless"))
VEHICLE = "udacity_vehicle_detection_test_video.mp4"
HIGHWAY = "udacity_lanelines_solidWhiteRight.mp4"
SLIDES = "video2dataset_test_video_static_slides.mp4"


def camless(*args, **kw):
    return cli_runner.run([CAMLESS, *map(str, args)], capture_output=True, text=True, timeout=600, **kw)


def manifest(out: Path) -> pd.DataFrame:
    return pd.read_csv(out / "manifest.csv", keep_default_na=False)


def by_name(m: pd.DataFrame) -> dict:
    return {r.source.rsplit("/", 1)[-1]: r for r in m.itertuples()}


def shard_content(out: Path) -> dict:
    """uid -> (frame bytes, timestamps, source_index, segment) for comparisons between runs."""
    res = {}
    for p in sorted((out / "shards").glob("*.h5")):
        with h5py.File(p, "r") as f:
            res[p.stem] = (
                [bytes(x) for x in f["frames"]],
                f["timestamp"][:].tolist(),
                f["source_index"][:].tolist(),
                f["segment"][:].tolist(),
            )
    return res


def check_shard(path: Path, w: int = 640, h: int = 192, min_motion: float = 1.0) -> int:
    with h5py.File(path, "r") as f:
        n = len(f["frames"])
        assert n == f.attrs["n_frames"] and n > 0
        for k in ("timestamp", "source_index", "segment", "motion"):
            assert len(f[k]) == n
        for i in (0, n // 2, n - 1):
            assert decode_jpeg(f["frames"][i]).shape == (h, w, 3)
        ts, seg, idx, mot = f["timestamp"][:], f["segment"][:], f["source_index"][:], f["motion"][:]
        assert np.all(np.diff(ts) > 0) and np.all(np.diff(idx) > 0)
        assert seg[0] == 0 and np.all(np.diff(seg) >= 0) and np.all(np.diff(seg) <= 1)
        assert np.bincount(seg).min() >= 3
        starts = np.r_[True, np.diff(seg) > 0]
        assert np.all(mot[~starts] >= min_motion)
        for a in ("schema_version", "source", "uid", "kind", "fps", "source_size", "crop", "resize_scale"):
            assert a in f.attrs
        assert f.attrs["kind"] == "wild"
        return n


def test_end_to_end_through_ytdlp_from_http(tmp_path):
    www = tmp_path / "www"
    www.mkdir()
    shutil.copy(shared_data("videos", VEHICLE), www / "a.mp4")
    shutil.copy(shared_data("videos", HIGHWAY), www / "b.mp4")
    with HttpServer(www) as srv:
        lst = tmp_path / "urls.txt"
        lst.write_text(f"{srv.url}/a.mp4\n{srv.url}/b.mp4\n")
        r = camless("ingest", lst, "--out", tmp_path / "out", "--calibrate", "off")
    assert r.returncode == 0, r.stderr
    m = manifest(tmp_path / "out")
    assert list(m.status) == ["ok", "ok"]
    for row in m.itertuples():
        assert check_shard(tmp_path / "out" / row.shard) == row.n_kept
        with h5py.File(tmp_path / "out" / row.shard, "r") as f:
            assert f.attrs["source"] == row.source and f.attrs["uid"] == row.uid
    assert not list((tmp_path / "out" / "raw").glob("*"))  # --delete-raw is the default
    assert "ingest summary" in r.stdout and "ok" in r.stdout
    stats = __import__("json").loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["by_status"]["ok"] == 2 and stats["n_frames"] == int(m.n_kept.sum())


def test_static_talk_is_rejected_and_highway_is_kept(tmp_path):
    srcs = expand_sources([str(shared_data("videos", SLIDES)), str(shared_data("videos", HIGHWAY))])
    rows, _ = ingest(srcs, tmp_path / "out", IngestOptions(calibrate=False), workers=2)
    slides, highway = rows
    if slides.status == "ok":
        with h5py.File(tmp_path / "out" / slides.shard, "r") as f:
            assert slides.n_kept < 0.1 * f.attrs["n_candidates"]
    else:
        assert slides.status == "too_static", slides
    assert highway.status == "ok"
    with h5py.File(tmp_path / "out" / highway.shard, "r") as f:
        assert highway.n_kept >= 0.9 * f.attrs["n_candidates"]


def _copies(tmp_path: Path, n: int) -> Path:
    src = shared_data("videos", HIGHWAY)
    d = tmp_path / "clips"
    d.mkdir()
    for i in range(n):
        shutil.copy(src, d / f"clip{i}.mp4")
    return d


def test_kill_minus_9_then_resume_equals_uninterrupted_run(tmp_path):
    clips = _copies(tmp_path, 6)
    ref = tmp_path / "ref"
    assert camless("ingest", clips, "--out", ref, "--workers", "2", "--calibrate", "off").returncode == 0
    out = tmp_path / "out"
    p = subprocess.Popen(
        [CAMLESS, "ingest", str(clips), "--out", str(out), "--workers", "2", "--calibrate", "off"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "shards").glob("*.h5"))) < 2:
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    done_before = {q.name: q.stat().st_mtime_ns for q in (out / "shards").glob("*.h5")}
    assert 2 <= len(done_before) < 6, "the kill must land mid-run"
    time.sleep(1.0)  # orphaned workers, if any survived, would write now
    r = camless("ingest", clips, "--out", out, "--workers", "2", "--calibrate", "off")
    assert r.returncode == 0, r.stderr
    assert "resuming" in r.stderr
    after = {q.name: q.stat().st_mtime_ns for q in (out / "shards").glob("*.h5")}
    assert all(after[k] == v for k, v in done_before.items()), "finished shards were rewritten"
    assert shard_content(out) == shard_content(ref)
    m, mr = manifest(out), manifest(ref)
    assert list(m.uid) == list(mr.uid) and list(m.n_kept) == list(mr.n_kept) and set(m.status) == {"ok"}
    assert list(m.attempts) == [1] * 6, "a source was processed twice"
    assert not list(out.rglob("*.tmp")) and not list(out.rglob("*.part"))
    r2 = camless("ingest", clips, "--out", out, "--calibrate", "off")
    assert r2.returncode == 0 and "6 sources already done" in r2.stderr
    assert list(manifest(out).attempts) == [1] * 6


def test_workers_and_dask_give_the_same_shards(tmp_path):
    """The whole task of a source (shard, then camera stage) in this process, on the pool and on Dask: the same frames
    and the same camera (clips too short to self-calibrate: the stage runs and says so, in seconds)."""
    www = tmp_path / "www"
    www.mkdir()
    shutil.copy(shared_data("videos", VEHICLE), www / "a.mp4")
    encode_mp4(www / "c.mp4", moving_texture(30, 640, 360, speed=5.0))  # 12 stored: under calib_long.MIN_ALL_FRAMES
    srcs = expand_sources([str(www)])
    r1, _ = ingest(srcs, tmp_path / "w1", workers=1)
    r2, _ = ingest(srcs, tmp_path / "w2", workers=2)
    r3, _ = ingest(srcs, tmp_path / "dask", workers=2, executor="dask")
    assert [r.status for r in r1] == ["ok"] * 2
    ref = shard_content(tmp_path / "w1")
    assert shard_content(tmp_path / "w2") == ref
    assert shard_content(tmp_path / "dask") == ref
    assert [r.n_kept for r in r3] == [r.n_kept for r in r1]
    for rows in (r1, r2, r3):
        assert [(r.calib_status, r.f_norm, r.calib_windows) for r in rows] == [("undetermined", None, "0/0")] * 2
    cams = [
        [{k: v for k, v in read_attrs(d / r.shard)["video_camera"].items() if k != "seconds"} for r in rows]
        for d, rows in ((tmp_path / "w1", r1), (tmp_path / "w2", r2), (tmp_path / "dask", r3))
    ]
    assert cams[0] == cams[1] == cams[2] and cams[0][0]["reason"].startswith("too few frames")


def test_bad_inputs_each_get_their_status_while_good_ones_succeed(tmp_path):
    www = tmp_path / "www"
    www.mkdir()
    shutil.copy(shared_data("videos", VEHICLE), www / "good.mp4")
    highway = shared_data("videos", HIGHWAY).read_bytes()
    (www / "text.mp4").write_text("this is not a video")
    (www / "empty.mp4").write_bytes(b"")
    (www / "trunc_front.mp4").write_bytes(highway[:300_000])  # index at the front, data cut
    end = encode_mp4(tmp_path / "end.mp4", moving_texture(40, 640, 360))
    (www / "trunc_end.mp4").write_bytes(end.read_bytes()[: end.stat().st_size // 2])  # index at the end, cut off
    bad = bytearray(highway)
    rng = np.random.default_rng(0)
    bad[1_200_000:1_260_000] = rng.integers(0, 256, 60_000, dtype=np.uint8).tobytes()
    (www / "corrupt_mid.mp4").write_bytes(bytes(bad))
    encode_mp4(www / "short.mp4", moving_texture(5, 640, 360))
    encode_mp4(www / "portrait.mp4", moving_texture(30, 360, 640))
    shutil.copy(shared_data("videos", SLIDES), tmp_path / "static.mp4")
    with HttpServer(www) as srv:
        u = srv.url
        lst = tmp_path / "list.txt"
        lst.write_text(
            "\n".join(
                [
                    "# good ones and bad ones",
                    "",
                    f"{u}/good.mp4",
                    f"{u}/missing.mp4",
                    "ftp://127.0.0.1/x.mp4",
                    f"{u}/text.mp4",
                    f"{u}/empty.mp4",
                    f"{u}/trunc_front.mp4",
                    f"{u}/trunc_end.mp4",
                    f"{u}/corrupt_mid.mp4",
                    f"{u}/short.mp4",
                    f"{u}/portrait.mp4",
                    str(tmp_path / "static.mp4"),
                    str(tmp_path / "nowhere.mp4"),
                    "  ",
                    f"{u}/good.mp4",
                    "# trailing comment",
                    str(shared_data("videos", HIGHWAY)),
                ]
            )
            + "\n"
        )
        r = camless("ingest", lst, "--out", tmp_path / "out", "--workers", "2", "--calibrate", "off")
    assert r.returncode == 0, r.stderr
    rows = by_name(manifest(tmp_path / "out"))
    assert len(rows) == 13
    expected = {
        "good.mp4": "ok",
        HIGHWAY: "ok",
        "missing.mp4": "unavailable",
        "x.mp4": "download_failed",
        "text.mp4": "invalid_video",
        "empty.mp4": "invalid_video",
        "trunc_front.mp4": "truncated",
        "trunc_end.mp4": "truncated",
        "short.mp4": "too_short",
        "portrait.mp4": "invalid_video",
        "static.mp4": "too_static",
        "nowhere.mp4": "unavailable",
    }
    got = {k: rows[k].status for k in expected}
    assert got == expected
    for name, row in rows.items():
        if row.status != "ok":
            assert row.error and "\n" not in row.error and len(row.error) < 400, (name, row.error)
            assert f"{row.status} " in r.stderr
    assert "portrait" in rows["portrait.mp4"].error and "404" in rows["missing.mp4"].error
    assert "index" in rows["trunc_end.mp4"].error and "of 221 declared frames" in rows["trunc_front.mp4"].error
    # damaged packets are tolerated: the clip survives and the damage is reported
    assert rows["corrupt_mid.mp4"].status == "ok" and "damaged packets" in rows["corrupt_mid.mp4"].error
    for row in rows.values():
        if row.status == "ok":
            check_shard(tmp_path / "out" / row.shard)


def test_help_has_an_example_and_empty_list_is_an_error(tmp_path):
    r = camless("ingest", "--help")
    assert r.returncode == 0 and "camless ingest urls.txt --out data/wild" in r.stdout
    empty = tmp_path / "urls.txt"
    empty.write_text("# nothing yet\n\n")
    r = camless("ingest", empty, "--out", tmp_path / "out")  # the CLI contract, once
    assert (
        r.returncode == 2 and "no sources" in r.stderr and r.stderr.count("error:") == 1 and "Traceback" not in r.stderr
    )
    from camless_wild.data.frames import parse_size
    from camless_wild.errors import CamlessError

    with pytest.raises(CamlessError, match="does not exist"):
        expand_sources([str(tmp_path / "nope.txt")])
    with pytest.raises(CamlessError, match="multiples of 32"):
        parse_size("640x100")
    for bad, msg in (
        (dict(fps=0), "--fps must be a positive finite number"),
        (dict(fps=float("inf")), "--fps must be a positive finite number"),
        (dict(width=100), "multiple of 32"),
        (dict(motion=MotionOptions(min_motion=-1)), "--min-motion"),
        (dict(download=DownloadOptions(cookies=str(tmp_path / "no_cookies.txt"))), "cookies file"),
    ):
        with pytest.raises(CamlessError, match=msg):
            ingest([], tmp_path / "out2", IngestOptions(**bad))
    assert not (tmp_path / "out2").exists()  # refused before any work


def test_retry_failed_and_force(tmp_path):
    www = tmp_path / "www"
    www.mkdir()
    with HttpServer(www) as srv:
        lst = tmp_path / "l.txt"
        lst.write_text(f"{srv.url}/later.mp4\n")
        camless("ingest", lst, "--out", tmp_path / "out", "--calibrate", "off")
        assert manifest(tmp_path / "out").status[0] == "unavailable"
        shutil.copy(shared_data("videos", VEHICLE), www / "later.mp4")  # the video appears
        camless("ingest", lst, "--out", tmp_path / "out", "--calibrate", "off")
        assert manifest(tmp_path / "out").status[0] == "unavailable"  # failed ones are not retried by default
        camless("ingest", lst, "--out", tmp_path / "out", "--retry-failed", "--calibrate", "off")
        m = manifest(tmp_path / "out")
        assert m.status[0] == "ok" and m.attempts[0] == 2
        camless("ingest", lst, "--out", tmp_path / "out", "--force", "--calibrate", "off")
        assert manifest(tmp_path / "out").attempts[0] == 3


def test_exit_status_strict_and_json_summary_on_stdout(tmp_path):
    """No source ok -> exit 1 (so `ingest && train` stops) with the manifest written; --strict: any failure -> exit 1;
    --json - puts the summary on stdout, the table goes to stderr."""
    import json

    missing = tmp_path / "missing.mp4"
    only_bad = tmp_path / "bad.txt"
    only_bad.write_text(f"{missing}\n")
    r = camless("ingest", only_bad, "--out", tmp_path / "a", "--size", "320x96")
    assert r.returncode == 1 and "none ended ok" in r.stderr and (tmp_path / "a" / "manifest.csv").is_file(), r.stderr
    good = encode_mp4(tmp_path / "good.mp4", moving_texture(30, 640, 360, speed=5.0))
    mixed = tmp_path / "mixed.txt"
    mixed.write_text(f"{good}\n{missing}\n")
    r = camless("ingest", mixed, "--out", tmp_path / "b", "--size", "320x96", "--json", "-", "--calibrate", "off")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert (summary["sources"], summary["ok"], summary["failed"]) == (2, 1, 1) and summary["by_status"][
        "unavailable"
    ] == 1
    r = camless("ingest", mixed, "--out", tmp_path / "b", "--size", "320x96", "--strict", "--calibrate", "off")
    assert r.returncode == 1 and "1 of 2 sources failed" in r.stderr


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE and SIGXFSZ as on Linux")
@pytest.mark.parametrize("workers", [1, 2])
def test_a_shard_the_disk_refuses_stops_the_ingest_with_one_line_and_keeps_the_sources_done(tmp_path, workers):
    """A full disk (here a file size limit, which the kernel refuses the same way) used to mark each good video
    invalid_video ("unexpected OSError ... please report it"), delete its download, and end in HDF5's crash at exit
    (h5py issues 914, 2160). Now: the short video's shard is written, the long one's is refused before HDF5 writes it,
    the ingest stops with one error line (exit 2), the manifest holds the short video only, and a rerun with room
    makes the long one and keeps the short one's shard as it was."""
    videos = tmp_path / "videos"
    videos.mkdir()
    encode_mp4(videos / "a_short.mp4", moving_texture(60, 320, 96, seed=1), fps=10)
    encode_mp4(videos / "b_long.mp4", moving_texture(300, 320, 96, seed=2), fps=10)
    out = tmp_path / "out"
    args = ["ingest", videos, "--out", out, "--size", "320x96", "--calibrate", "off", "--workers", workers]
    limit = 3_500_000  # measured: the short shard 1.3 MB, the long one 6.4 MB (ROOM_MARGIN 1 MB on top of each)
    r = run_with_file_size_limit(limit, [CAMLESS, *args])
    text = r.stdout + r.stderr
    assert r.returncode == 2, text
    errors = [x for x in text.splitlines() if x.startswith("error:")]
    assert len(errors) == 1 and "cannot write" in errors[0] and "(File too large; " in errors[0], text
    assert errors[0].endswith("make room for it, then rerun the same command: the sources already done are kept")
    assert "Traceback" not in text and "Exception ignored" not in text, text
    m = manifest(out)
    assert list(m.source.map(lambda s: s.rsplit("/", 1)[-1])) == ["a_short.mp4"] and list(m.status) == ["ok"]
    short = out / m.shard[0]
    before = short.read_bytes()
    assert sorted(p.name for p in (out / "shards").iterdir()) == [short.name]  # no temp file left
    r = camless(*args)
    assert r.returncode == 0, r.stdout + r.stderr
    m = manifest(out)
    assert sorted(m.status) == ["ok", "ok"] and short.read_bytes() == before
