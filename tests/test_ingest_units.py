"""Ingest building blocks: sources and uids, error mapping, crop plans, timestamp subsampling, the motion filter."""

from fractions import Fraction

import av
import numpy as np
import pytest
from helpers import moving_texture

from camless_wild.data import download as dl
from camless_wild.data.frames import apply_plan, parse_size, plan_width_crop
from camless_wild.data.motion import MotionFilter, MotionOptions, median
from camless_wild.data.sources import expand_sources, make_source, normalise_url
from camless_wild.data.video import DecodeStats, iter_subsampled, probe
from camless_wild.errors import CamlessError


def test_youtube_forms_share_a_uid_and_generic_basenames_do_not():
    forms = [
        "https://www.youtube.com/watch?v=sF0wXxZwISw",
        "https://youtu.be/sF0wXxZwISw",
        "youtu.be/sF0wXxZwISw",
        "HTTPS://WWW.YOUTUBE.COM/watch?v=sF0wXxZwISw&t=10#frag",
        "https://m.youtube.com/shorts/sF0wXxZwISw",
    ]
    assert len({make_source(f).uid for f in forms}) == 1
    a, b = make_source("http://a.example/x/video.mp4"), make_source("http://a.example/y/video.mp4")
    assert a.uid != b.uid and len(a.uid) == 16
    assert normalise_url("http://Host.example:80/p?q=1#x") == "http://host.example/p?q=1"


def test_refused_schemes_and_local_paths(tmp_path):
    s = make_source("ftp://127.0.0.1/x.mp4")
    assert s.kind == "refused" and "http(s)" in s.reason
    f = tmp_path / "v.mp4"
    f.write_bytes(b"x")
    assert make_source(str(f)).kind == "file"
    assert make_source("v.mp4", base=tmp_path).source == str(f.resolve())
    s = make_source("a\0b.mp4")  # a list file with a NUL byte in a line: that source refused, not a traceback
    assert s.kind == "refused" and "NUL" in s.reason


def test_list_parsing_comments_blanks_duplicates_and_csv(tmp_path):
    lst = tmp_path / "urls.txt"
    lst.write_text("# comment\n\nhttp://h/a.mp4\n  http://h/b.mp4  \nhttp://h/a.mp4\n# http://h/c.mp4\n")
    assert [s.source for s in expand_sources([str(lst)])] == ["http://h/a.mp4", "http://h/b.mp4"]
    csv = tmp_path / "urls.csv"
    csv.write_text("id,URL\n1,http://h/a.mp4\n2,http://h/c.mp4\n")
    assert [s.source for s in expand_sources([str(csv), str(lst)])] == [
        "http://h/a.mp4",
        "http://h/c.mp4",
        "http://h/b.mp4",
    ]
    bad = tmp_path / "bad.csv"
    bad.write_text("link\nhttp://h/a.mp4\n")
    with pytest.raises(CamlessError, match="no 'url' column"):
        expand_sources([str(bad)])
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n\n")
    with pytest.raises(CamlessError, match="no sources"):
        expand_sources([str(empty)])
    with pytest.raises(CamlessError, match="does not exist"):
        expand_sources([str(tmp_path / "missing.txt")])
    with pytest.raises(CamlessError, match="neither an existing file"):
        expand_sources([str(tmp_path / "nothing.mp4")])


@pytest.mark.parametrize(
    "text,status",
    [
        ("ERROR: [youtube] abc: Sign in to confirm you're not a bot. Use --cookies-from-browser", "rate_limited"),
        ("ERROR: unable to download video data: HTTP Error 429: Too Many Requests", "rate_limited"),
        ("ERROR: [generic] x: Unable to download webpage: HTTP Error 404: Not Found", "unavailable"),
        ("ERROR: [youtube] abc: Private video. Sign in if you've been granted access", "unavailable"),
        ("ERROR: [youtube] abc: Video unavailable. This video has been removed by the uploader", "unavailable"),
        ("WARNING: [youtube] No supported JavaScript runtime could be found", "download_failed"),
        ("ERROR: Unsupported URL: http://example.com/page", "unavailable"),
        ("ERROR: Connection reset by peer", "download_failed"),
    ],
)
def test_error_messages_map_to_statuses(text, status):
    got, advice, _ = dl.classify(text, None)
    assert got == status and advice
    if status == "rate_limited":
        assert "--cookies" in advice or "--sleep" in advice


def test_size_parsing_and_crop_plans():
    assert parse_size("640x192") == (640, 192)
    with pytest.raises(CamlessError, match="multiples of 32"):
        parse_size("640x190")
    with pytest.raises(CamlessError, match="WIDTHxHEIGHT"):
        parse_size("big")
    p = plan_width_crop(1280, 720, 640, 192)
    assert (p.resized_w, p.resized_h, p.x0, p.y0, p.w, p.h) == (640, 360, 0, 84, 640, 192)
    assert plan_width_crop(2000, 400, 640, 192) is None  # 640x128 cannot fill 192 rows
    img = np.arange(720 * 1280 * 3, dtype=np.uint32).reshape(720, 1280, 3).astype(np.uint8)
    assert apply_plan(img, p).shape == (192, 640, 3)


def test_subsampling_by_timestamp_on_variable_frame_rate(tmp_path):
    # 1 s at 50 fps then 1 s at 12.5 fps: sampling by count would give 10 fps in one half only
    frames = moving_texture(62, 320, 180)
    path = tmp_path / "vfr.mp4"
    times = [i / 50 for i in range(50)] + [1.0 + i / 12.5 for i in range(12)]
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=50)
        s.width, s.height, s.pix_fmt = 320, 180, "yuv420p"
        s.codec_context.time_base = Fraction(1, 1000)
        s.options = {"preset": "ultrafast"}
        for f, t in zip(frames, times):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = int(round(t * 1000))
            vf.time_base = Fraction(1, 1000)
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    info = probe(path)
    plan = plan_width_crop(info.width, info.height, 320, 96)
    stats = DecodeStats()
    got = [t for t, _, img in iter_subsampled(path, 10.0, plan, stats)]
    assert stats.n_decoded == 62
    gaps = np.diff(got)
    assert 18 <= len(got) <= 21
    assert gaps.min() >= 0.1 - 0.02 - 1e-6 and gaps.max() <= 0.1 + 0.08 + 1e-6  # within one source frame period
    assert all(np.diff(got) > 0)


def test_motion_filter_keeps_moving_drops_static_and_cuts_scenes():
    moving = moving_texture(12, 320, 96, speed=6.0, seed=1)
    static = [moving[-1]] * 5
    other = moving_texture(6, 320, 96, speed=6.0, seed=7)
    mf = MotionFilter(MotionOptions(min_motion=1.0))
    bgr = lambda f: f[..., ::-1].copy()  # noqa: E731
    reasons = [mf.update(bgr(f), i * 0.1).reason for i, f in enumerate(moving + static + other)]
    assert reasons[0] == "start"
    assert reasons[1:12] == ["kept"] * 11
    assert reasons[12:17] == ["static"] * 5
    assert reasons[17] == "cut"
    assert reasons[18:] == ["kept"] * 5
    mf2 = MotionFilter()
    d = [mf2.update(bgr(f), i * 0.1) for i, f in enumerate(moving[:3])]
    assert abs(d[1].motion - 6.0) < 1.0  # the median flow measures the translation in target-size pixels


def test_the_fast_median_is_np_median_bit_for_bit():
    rng = np.random.default_rng(0)
    arrays = [np.abs(rng.standard_normal((96, 320, 2)) * 2).astype(np.float32)[..., 0]]  # a flow field's shape
    for n in (1, 2, 3, 4, 5, 30720, 30721):
        arrays.append(rng.standard_normal(n).astype(np.float32))
        arrays.append(rng.standard_normal(n))  # float64
        arrays.append(rng.integers(0, 4, n).astype(np.float32))  # ties at the middle
    arrays.append(np.array([1.0, np.float32(16777217.0), 3.0, 16777216.0], np.float32))  # a float32 sum that rounds
    for a in arrays:
        assert median(a) == float(np.median(a)), a.size
    assert median(np.array([4.0, 1.0, 2.0, 3.0])) == 2.5  # by hand


def test_shard_segments_round_trip_byte_for_byte(tmp_path):
    """Each segment is one vlen write: blobs of different lengths, and of one length (h5py reads those as 2-D)."""
    from camless_wild.data.shards import ShardReader, ShardWriter

    rng = np.random.default_rng(0)
    ragged = [rng.integers(0, 256, n, dtype=np.uint8) for n in (700, 1300, 900)]
    same = [rng.integers(0, 256, 500, dtype=np.uint8) for _ in range(4)]
    w = ShardWriter(tmp_path / "shards" / "x.h5", {"kind": "wild", "crop": [0, 0, 64, 32]})
    w.add_segment(ragged, [0.0, 0.1, 0.2], [0, 1, 2], [0.0, 1.5, 2.5])
    w.add_segment(same, [1.0, 1.1, 1.2, 1.3], [10, 11, 12, 13], [0.0, 1.0, 1.0, 1.0])
    path = w.commit()
    with ShardReader(path) as r:
        assert r.n_frames == 7
        for i, blob in enumerate(ragged + same):
            assert np.array_equal(r.jpeg(i), blob), i
        assert r.array("segment").tolist() == [0, 0, 0, 1, 1, 1, 1]
        assert r.array("source_index").tolist() == [0, 1, 2, 10, 11, 12, 13]


def test_url_tables_carry_their_columns_into_the_manifest(tmp_path):
    """A .tsv with a chosen url column (--url-col): every other column lands in manifest.csv beside the source's status,
    and survives a resume; the manifest reads back through pandas."""
    import pandas as pd
    from helpers import encode_mp4, moving_texture

    from camless_wild.data.ingest import IngestOptions, ingest
    from camless_wild.data.manifest import read_manifest

    good = encode_mp4(tmp_path / "good.mp4", moving_texture(30, 640, 360, speed=5.0))
    table = tmp_path / "clips.tsv"
    pd.DataFrame(
        {"licence": ["CC-BY", "CC0"], "video": [str(good), str(tmp_path / "gone.mp4")], "city": ["Oslo", "Lima"]}
    ).to_csv(table, sep="\t", index=False)
    with pytest.raises(CamlessError, match="no 'url' column"):
        expand_sources([str(table)])
    srcs = expand_sources([str(table)], url_col="VIDEO")
    assert [dict(s.extra) for s in srcs] == [{"licence": "CC-BY", "city": "Oslo"}, {"licence": "CC0", "city": "Lima"}]
    out = tmp_path / "out"
    for _ in range(2):  # the second run resumes: rows kept, columns kept
        ingest(srcs, out, IngestOptions(width=320, height=96, calibrate=False))
        m = pd.read_csv(out / "manifest.csv", keep_default_na=False)
        assert list(m.columns[-2:]) == ["licence", "city"]
        assert m.set_index("source").loc[str(good), "city"] == "Oslo" and set(m["status"]) == {"ok", "unavailable"}
    rows = read_manifest(out / "manifest.csv")
    assert {r.extra["licence"] for r in rows.values()} == {"CC-BY", "CC0"}


def test_manifest_calibration_columns_round_trip(tmp_path):
    """The camera columns are written and read back; an undetermined video has an empty f_norm, an uncalibrated one an
    empty calib_status; a manifest of an older camless (no such columns) reads as uncalibrated."""
    from camless_wild.data.manifest import COLUMNS, ManifestRow, read_manifest, write_manifest

    a = ManifestRow(uid="a", source="a.mp4", status="ok", n_kept=10)
    a.set_camera({"status": "determined", "f_norm": 0.6123456789, "f_norm_spread": 0.01, "n_agreeing": 2,
                  "n_windows": 3, "seconds": 12.5})  # fmt: skip
    b = ManifestRow(uid="b", source="b.mp4", status="ok")
    b.set_camera({"status": "undetermined", "f_norm": None, "f_norm_spread": None, "n_agreeing": 0, "n_windows": 2,
                  "seconds": 3.0})  # fmt: skip
    c = ManifestRow(uid="c", source="c.mp4", status="too_short")
    write_manifest(tmp_path / "m.csv", [a, b, c])
    header = (tmp_path / "m.csv").read_text().splitlines()[0].split(",")
    assert header == COLUMNS and {"calib_status", "f_norm", "f_norm_spread", "calib_windows", "calib_seconds"} <= set(
        header
    )
    rows = read_manifest(tmp_path / "m.csv")
    assert rows["a"].f_norm == pytest.approx(0.612346, abs=1e-6) and rows["a"].calib_windows == "2/3"
    assert rows["a"].calib_seconds == pytest.approx(12.5) and rows["a"].calib_status == "determined"
    assert rows["b"].f_norm is None and rows["b"].calib_status == "undetermined" and rows["b"].calib_windows == "0/2"
    assert rows["c"].calib_status == "" and rows["c"].f_norm is None and rows["c"].calib_seconds == 0.0
    old = tmp_path / "old.csv"
    old.write_text(
        "uid,source,status,error,attempts,n_decoded,n_kept,n_segments,shard,seconds\na,a.mp4,ok,,1,5,5,1,x,1\n"
    )
    assert read_manifest(old)["a"].calib_status == "" and read_manifest(old)["a"].f_norm is None
