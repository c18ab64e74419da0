"""The rules of the self-calibration by hand: the windows' determinacy rule and choice (calib_rule.py, calib_windows.py),
the two-view rotation against the renderer's own poses, the lens (calib_lens.py), the long reconstruction
(calib_long.py) and the pairs matched."""

import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from camless_wild.camera import calib_lens, calib_long, calib_windows, rotations, selfcalib, sfm
from camless_wild.world.synth import SynthConfig, rotation


def radial(k1, sigma=0.005, converged=True, f=0.7, pp=(320.0, 96.0), refined=True):
    return {
        "k1": k1,
        "sigma_k1": sigma,
        "converged": converged,
        "f_norm": f,
        "principal_point": list(pp),
        "pp_refined": refined,
        "sigma_f": 0.01,
        "reprojection_px": 0.5,
    }


def test_a_bend_counts_when_it_is_significant_and_large_enough():
    assert calib_lens.shows_k1(radial(-0.10))
    assert not calib_lens.shows_k1(radial(-0.01, sigma=0.001))  # significant but under K1_MIN
    assert not calib_lens.shows_k1(radial(-0.03, sigma=0.01))  # 3 sigma
    assert not calib_lens.shows_k1(radial(-0.3, converged=False))
    assert not calib_lens.shows_k1(None)


def test_the_lens_of_several_reconstructions():
    assert calib_lens.lens_of([radial(-0.10), radial(-0.08), radial(-0.07)]) == "radial"
    assert calib_lens.lens_of([radial(-0.002, 0.01), radial(0.004, 0.01), radial(-0.10)]) == "pinhole"  # one of three
    assert calib_lens.lens_of([radial(-0.10), radial(0.10)]) == "pinhole"  # opposite bends
    assert calib_lens.lens_of([radial(-0.02), radial(-0.20)]) == "pinhole"  # 0.18 apart
    assert calib_lens.lens_of([radial(-0.2)]) == "radial" and calib_lens.lens_of([radial(0.0)]) == "pinhole"
    # one window in another basin (k1 -0.13 beside -0.25): the two that agree decide, and give the estimate
    fits = [radial(-0.254, f=0.90, pp=(330, 92)), radial(-0.242, f=0.91, pp=(328, 94)), radial(-0.134, f=1.2)]
    assert calib_lens.lens_of(fits) == "radial"
    f, k1, pp = calib_lens.lens_estimate(fits)
    assert (f, k1, pp) == (pytest.approx(0.905), pytest.approx(-0.248), [329.0, 93.0])
    assert calib_lens.lens_estimate([radial(0.0, 0.01), radial(0.003, 0.01)]) is None


def test_the_principal_point_is_reported_only_where_reconstructions_agree():
    size = (640, 192)
    pp, src = calib_lens.principal_point([radial(0, pp=(330, 90)), radial(0, pp=(334, 92))], size)
    assert src == "refined" and pp == [332.0, 91.0]
    pp, src = calib_lens.principal_point([radial(0, pp=(330, 90)), radial(0, pp=(350, 92))], size)  # 20 px > 2 % of W
    assert src == "centre" and pp == [319.5, 95.5]
    _, src = calib_lens.principal_point([radial(0, pp=(330, 90)), radial(0, pp=(331, 90), refined=False)], size)
    assert src == "centre"


def test_the_long_reconstructions_frames_are_bounded_and_in_one_segment():
    seg = np.r_[np.zeros(100, int), np.ones(700, int), np.full(50, 2)]
    f = calib_long.long_frames(seg, 200)
    assert len(f) <= 200 and f[0] == 100 and f[-1] < 800 and np.all(np.diff(f) == 4)
    assert calib_long.long_frames(np.zeros(calib_long.MIN_SEGMENT - 1, int)) == []  # shorter than MIN_SEGMENT
    assert calib_long.long_frames(np.zeros(150, int), 200) == list(range(150))


def start(f, sigma=0.01, converged=True, reg=1.0, rot=6.0, rep=0.5, lens="pinhole"):
    fit = {
        "f_norm": f,
        "sigma_f": sigma,
        "converged": converged,
        "reprojection_px": rep,
        "k1": 0.0,
        "principal_point": [320, 96],
        "pp_refined": True,
    }
    return {"f_norm_start": 0.5, "registered_fraction": reg, "rotation_deg": rot, "fit": fit, "lens": lens}


def test_the_long_rule_by_hand():
    chosen, why = calib_long.decide_long([start(0.612, rep=0.51), start(0.614, rep=0.50)])
    assert why == "" and chosen["fit"]["f_norm"] == 0.614  # both count and agree: the better fit
    chosen, why = calib_long.decide_long([start(0.612), start(0.53, converged=False)])
    assert chosen["fit"]["f_norm"] == 0.612  # the other does not count
    chosen, why = calib_long.decide_long([start(0.612), start(0.66)])
    assert chosen is None and why.startswith("its starts disagree")
    for bad, words in (
        (dict(sigma=0.03), "sigma_f/f 3.0%"),
        (dict(converged=False), "did not converge"),
        (dict(reg=0.5), "registered 50%"),
        (dict(rot=0.4), "turns 0.4 degrees"),
        (dict(rep=3.0), "reprojection"),
    ):
        chosen, why = calib_long.decide_long([start(0.6, **bad), start(0.6, **bad)])
        assert chosen is None and words in why
    # fitting worse than the video's best window by more than REPROJECTION_RATIO (1.25): 0.45 px -> at most 0.5625
    chosen, why = calib_long.decide_long([start(0.612, rep=0.51), start(0.614, rep=0.56)], best_window_px=0.45)
    assert why == "" and chosen["fit"]["f_norm"] == 0.612
    chosen, why = calib_long.decide_long([start(0.612, rep=0.51), start(0.85, rep=0.57)], best_window_px=0.45)
    assert chosen["fit"]["f_norm"] == 0.612  # the other does not count, so it cannot contradict
    chosen, why = calib_long.decide_long([start(0.85, rep=1.01), start(2.3, rep=1.19)], best_window_px=0.58)
    assert chosen is None and "fits worse than the windows: 1.01 px against at most 0.72" in why


def test_a_long_reconstruction_is_judged_against_the_windows_fit():
    """from_long holds each start to the best valid window's reprojection error (UZH: its only counting start fitted at
    1.01 px where its windows fitted at 0.58; it was determined at +52 %); an invalid window sets no bar."""
    from camless_wild.camera import calib_rule

    uzh = [start(0.85, rep=1.01), start(2.33, rep=1.19, sigma=0.026)]
    windows = [window(0.46, rep=0.58), window(0.56, rep=0.62), window(16.6, reg=0.5, rep=0.3)]
    cam = replace(calib_rule.undetermined("windows disagree: f/W 0.46, 0.56", (640, 192)), windows=windows)
    out = calib_rule.from_long(cam, [dict(s) for s in uzh], list(range(200)), (640, 192), 1.0)
    assert out.status == "undetermined" and "fits worse than the windows: 1.01 px against at most 0.72" in out.reason
    out = calib_rule.from_long(cam, [start(0.612, rep=0.62), start(0.614, rep=0.70)], list(range(200)), (640, 192), 1.0)
    assert (
        out.status == "determined" and out.f_norm == 0.612
    )  # both within 0.725 px: they count, agree, the better fits
    bare = replace(cam, windows=[window(16.6, reg=0.5, rep=0.3)])
    out = calib_rule.from_long(bare, [dict(s) for s in uzh], list(range(200)), (640, 192), 1.0)
    assert out.status == "determined"  # no valid window, no bar (the other rules still hold)


def test_a_long_reconstruction_only_where_a_window_turns():
    w = lambda rot, f=0.6: {"registered_fraction": 1.0, "f_norm": f, "rotation_deg": rot}  # noqa: E731
    assert not calib_long.long_can_decide([w(0.3), w(0.1)])
    assert calib_long.long_can_decide([w(0.3), w(3.2)])
    assert calib_long.long_can_decide([w(0.3, None), w(0.1, None)])  # none reconstructed: the windows cannot tell


def test_sequential_pairs_are_colmaps_overlap_or_the_given_offsets():
    from camless_wild.camera.feature_store import sequential_pairs

    # overlap 2: the next 1..2 and the 2^j-th next for j < 2 (1, 2)
    assert sequential_pairs([10, 11, 12, 13], overlap=2) == [(10, 11), (10, 12), (11, 12), (11, 13), (12, 13)]
    assert sequential_pairs(list(range(6)), overlap=3) == [
        (a, a + k) for a in range(6) for k in (1, 2, 3, 4) if a + k < 6
    ]  # {1, 2, 3} and {1, 2, 4}
    assert sequential_pairs([0, 1, 2, 3, 4], offsets=(1, 3)) == [(0, 1), (0, 3), (1, 2), (1, 4), (2, 3), (3, 4)]
    assert (
        len(sequential_pairs(list(range(200)))) == 2505
        and len(sequential_pairs(list(range(200)), offsets=calib_long.LONG_OFFSETS)) == 1716
    )


def window(f, rot=12.0, reg=1.0, rep=0.5):
    return {"f_norm": f, "rotation_deg": rot, "registered_fraction": reg, "reprojection_px": rep}


def test_largest_angle_by_hand():
    rz = lambda deg: rotation(0, 0, np.radians(deg)).T  # noqa: E731 (world -> camera about the optical axis)
    assert rotations.largest_angle_deg([rz(0), rz(10), rz(-5)]) == pytest.approx(15.0)
    assert rotations.largest_angle_deg([rz(3)]) == 0.0
    yaw = rotation(np.radians(7), 0, 0)
    assert rotations.rotation_angle_deg(yaw) == pytest.approx(7.0)


def test_agreeing_is_the_largest_set_within_the_tolerance():
    assert selfcalib.agreeing([0.70, 0.71, 0.95], 0.03) == [0, 1]
    assert selfcalib.agreeing([0.70, 0.80, 0.90], 0.03) == [0]  # no two within 3 %: a set of one
    # 0.63 / 0.60 = 1.05: two pairs of two, and 0.63 / 0.615 - 1 = 2.44 % is the smaller range than 0.615 / 0.60 - 1 = 2.5 %
    assert selfcalib.agreeing([0.60, 0.615, 0.63, 0.70], 0.03) == [1, 2]
    assert selfcalib.agreeing([]) == []


def test_the_rule_by_hand():
    size = (640, 192)
    c = selfcalib.decide([window(0.70), window(0.705), window(0.69)], size, 1.0)
    assert c.status == "determined" and c.f_norm == pytest.approx(0.70) and c.f_px == pytest.approx(448)
    assert c.n_agreeing == 3 and c.f_norm_spread == pytest.approx(0.015) and c.reason == ""
    # two of three agree (within AGREE = 5 %): determined on the two; the third is marked as not agreeing
    c = selfcalib.decide([window(0.70), window(0.95), window(0.73)], size, 1.0)
    assert c.determined and c.f_norm == pytest.approx(0.715) and [w["agrees"] for w in c.windows] == [True, False, True]
    # agreeing windows that do not turn: the focal length is not observable however well they agree
    c = selfcalib.decide([window(0.30, rot=1.0), window(0.30, rot=0.5), window(0.31, rot=2.0)], size, 1.0)
    assert c.status == "undetermined" and c.reason.startswith("no turn") and c.f_norm is None
    # one turning window is never enough
    c = selfcalib.decide([window(0.70), window(0.30, rot=1.0)], size, 1.0)
    assert not c.determined and c.reason.startswith("no turn")
    c = selfcalib.decide([window(0.70), window(0.80), window(0.90)], size, 1.0)
    assert not c.determined and c.reason.startswith("windows disagree") and c.f_norm is None
    # a window that fits 1.4 times worse than the best one does not count (its reconstruction turned the wrong way)
    c = selfcalib.decide([window(0.70), window(0.72, rep=0.48), window(0.60, rep=0.76)], size, 1.0)
    assert c.determined and c.f_norm == pytest.approx(0.71) and [w["counts"] for w in c.windows] == [True, True, False]
    c = selfcalib.decide([window(0.70), window(0.60, rep=0.76), window(0.62, rep=0.77)], size, 1.0)
    assert not c.determined and c.reason.startswith("windows disagree") and "fit" in c.reason
    # two agree, two others agree elsewhere: no majority
    c = selfcalib.decide([window(0.70), window(0.705), window(0.90), window(0.905)], size, 1.0)
    assert not c.determined and c.reason.startswith("windows disagree")
    c = selfcalib.decide([window(0.70, reg=0.1), window(None, reg=0.0), window(0.7)], size, 1.0)
    assert not c.determined and c.reason.startswith("reconstruction failed")
    assert selfcalib.VideoCamera.from_dict(json.loads(json.dumps(c.as_dict()))) == c


def test_the_windows_mapped_again_are_the_valid_ones_fitting_worse_than_the_ratio():
    # best 0.5 px: 0.69 (under 1.4 x 0.5) stays, 0.71 px goes again; an invalid window (None) and an unregistered one do not
    ws = [
        window(0.6, rep=0.5),
        window(0.6, rep=0.69),
        window(0.3, rep=0.71),
        window(None, reg=0.0),
        window(0.6, reg=0.5),
    ]
    assert selfcalib.worse_fitting(ws) == [2]
    assert selfcalib.worse_fitting([window(0.6, rep=0.9)]) == []  # one valid window has no one to be worse than


def test_the_denser_round_runs_only_where_it_can_make_two_windows_count():
    def sparse(score):
        return {**window(None, reg=0.1), "score_deg": score}

    turning, flat = window(0.6, rot=12.0), window(0.6, rot=5.0)
    # by hand: one turning window and one sparse window whose two-view score sees 4 degrees (half of 8): it may count
    assert selfcalib.denser_round_can_determine([turning, flat, sparse(4.0)], [2])
    assert not selfcalib.denser_round_can_determine([turning, flat, sparse(3.9)], [2])
    # the gentle street: no window turns by 8 degrees, one sparse window: at most one could count
    assert not selfcalib.denser_round_can_determine([flat, flat, sparse(79.8)], [2])
    # the straight street: three sparse windows scoring 1.3-2.4 degrees
    assert not selfcalib.denser_round_can_determine([sparse(2.4), sparse(1.9), sparse(1.3)], [0, 1, 2])
    assert selfcalib.denser_round_can_determine([sparse(143.0), sparse(9.0), turning], [0, 1])


def test_candidate_windows_stay_in_segments_and_are_bounded():
    seg = np.repeat([0, 1, 2], [200, 10, 45])  # a long segment, one too short for a window, one for stride 1
    cands = calib_windows.candidate_windows(seg)
    for w in cands:
        assert len(set(seg[list(w.frames)])) == 1 and len(w.frames) <= calib_windows.WINDOW_IMAGES
    long = [w for w in cands if w.frames[0] < 200]
    assert all(np.all(np.diff(w.frames) == calib_windows.STRIDE) for w in long) and len(long[0].frames) == 30
    short = [w for w in cands if w.frames[0] >= 210]
    assert short and all(np.all(np.diff(w.frames) == 1) for w in short)
    assert not [w for w in cands if 200 <= w.frames[0] < 210]
    many = calib_windows.candidate_windows(np.zeros(100_000, int))
    assert len(many) == calib_windows.MAX_CANDIDATES and many[-1].frames[-1] > 99_000  # spread over the whole video
    chosen = calib_windows.choose_windows(cands, list(range(len(cands))))
    assert len(chosen) == calib_windows.MAX_WINDOWS
    assert all(not a.overlaps(b) for i, a in enumerate(chosen) for b in chosen[i + 1 :])
    assert chosen[0] == cands[-1]  # the best score first


def test_a_window_that_repeats_anothers_images_is_not_a_second_window():
    rng = np.random.default_rng(0)
    drive = rng.uniform(0, 255, (60, 12, 40)).astype(np.float32)  # 60 distinct frames
    a, b = drive[:30], drive[30:]
    assert not calib_windows.repeats(a, b)
    # the same frames again, from another phase of a loop and re-encoded (+-2 gray levels): a repeat, either way round
    again = np.concatenate([a[12:], a[:12]]) + rng.uniform(-2, 2, a.shape).astype(np.float32)
    assert calib_windows.repeats(again, a) and calib_windows.repeats(a, again)
    # by hand: every frame 2.9 levels from its twin is a repeat, 3.1 is not (REPEAT_MAD 3.0)
    assert calib_windows.repeats(a + 2.9, a) and not calib_windows.repeats(a + 3.1, a)
    # a window half of whose frames repeat: the median decides (15 of 30 frames new: not a repeat)
    half = np.concatenate([a[:15], b[:15]])
    assert not calib_windows.repeats(half, a) or not calib_windows.repeats(a, half)
    W = calib_windows.Window
    cands = [W(tuple(range(0, 30))), W(tuple(range(30, 60))), W(tuple(range(60, 90)))]
    same = {(0, 2), (2, 0)}  # window 2 shows window 0's images again

    def same_frames(x, y):
        return (cands.index(x), cands.index(y)) in same

    chosen = calib_windows.choose_windows(cands, [3.0, 1.0, 2.0], same_frames=same_frames)
    assert chosen == [cands[0], cands[1]]  # not 0 and 2, the highest total score, since 2 repeats 0
    assert len(calib_windows.choose_windows(cands, [3.0, 1.0, 2.0])) == 3


def test_the_denser_window_is_the_middle_of_the_stretch_at_every_frame():
    # by hand: frames 140, 142, ..., 198 (span 140..199, 59 frames) -> 30 consecutive frames from 140 + (59 - 30) // 2
    w = calib_windows.Window(tuple(range(140, 199, 2)))
    assert w.span == (140, 199) and len(w.frames) == 30
    d = calib_windows.dense(w)
    assert d.frames == tuple(range(154, 184)) and d.span[0] >= w.span[0] and d.span[1] <= w.span[1]
    short = calib_windows.Window(tuple(range(10, 30)))  # already every frame and shorter than a window: itself
    assert calib_windows.dense(short) == short


def test_the_mappers_bounds_count_work_not_seconds():
    """A bound in seconds makes the answer depend on the machine's speed (a 10 s bound cut a window's mapping on a slow
    day): every bound of the mapper counts iterations or models."""
    for long in (False, True):
        mapping = sfm._mapping_options(sfm.load_pycolmap(), long=long)
        assert mapping.max_runtime_seconds <= 0  # COLMAP: -1, no time bound
        assert mapping.max_num_models == sfm.MAX_MODELS and mapping.init_num_trials > 0
        assert 0 < mapping.ba_global_max_num_iterations <= 50 and 0 < mapping.ba_local_max_num_iterations <= 50
        assert not mapping.ba_refine_extra_params  # k1 is held while mapping, freed in the final fits


def test_the_work_folders_of_processes_that_are_gone_are_removed(tmp_path):
    """A process killed while COLMAP works leaves its folder (its `finally` never runs); the next one removes it, and
    keeps those of processes still alive."""
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    dead = tmp_path / f"{sfm.WORK_PREFIX}{gone.pid}-abc"
    (dead / "images").mkdir(parents=True)
    (dead / "images" / "000000.jpg").write_bytes(b"x")
    alive = tmp_path / f"{sfm.WORK_PREFIX}1-abc"  # pid 1 (init) is alive
    other = tmp_path / "camless-sfm-nopid"
    alive.mkdir()
    other.mkdir()
    new = sfm.work_folder(tmp_path)
    assert not dead.exists() and alive.is_dir() and other.is_dir()
    assert new.is_dir() and new.name.startswith(f"{sfm.WORK_PREFIX}{os.getpid()}-")


def test_two_view_rotation_against_the_renderers_poses():
    """ORB + essential matrix at the true focal length recovers the rendered camera's rotation between two frames."""
    from camless_wild.world.synth import Renderer

    cfg = replace(SynthConfig(), width=640, height=192, frames=9, seed=3, yaw_amplitude=0.2, supersample=1)
    r = Renderer(cfg)
    a, b = (r.render(i)[0] for i in (0, 8))
    gray = [np.ascontiguousarray(x.mean(2).astype(np.uint8)) for x in (a, b)]
    feats = [calib_windows.orb_features(g) for g in gray]
    R = calib_windows.two_view_rotation(feats[0], feats[1], (cfg.width, cfg.height), cfg.fx_norm * cfg.width)
    true = r.poses[8][:3, :3].T @ r.poses[0][:3, :3]  # camera 0 -> camera 8 (poses are camera -> world)
    assert R is not None
    truth_deg = rotations.rotation_angle_deg(true)
    assert truth_deg > 2 and rotations.rotation_angle_deg(R @ true.T) < 0.2 * truth_deg


# -- real pycolmap on rendered streets at 640x192 (no ground-truth sidecar: plain videos) -------------------------------
# The turning street is rendered with 2x2 samples a pixel: with one, the textures alias into flicker and the windows'
# focal lengths scattered 5-9 % (mean reprojection error 0.54 px against 0.46-0.50); it does not matter for the straight one.


def test_a_store_of_undistorted_keypoints_keeps_the_features_and_matches_again(tmp_path):
    """FrameStore.undistorted (real pycolmap): its keypoints are the parent's undistorted (undistort_keypoints), its
    descriptors the kept rows, no matches until it matches; the parent's database untouched, its folder gone at exit."""
    from camless_wild.camera.feature_store import FrameStore, undistort_keypoints
    from camless_wild.data.frames import encode_jpeg
    from camless_wild.world.synth import Renderer

    cfg = replace(SynthConfig(), width=320, height=96, frames=4, seed=3, yaw_amplitude=0.2, supersample=1, k1=-0.2)
    r = Renderer(cfg)
    jpegs = [encode_jpeg(r.render(i)[0][..., ::-1]).tobytes() for i in range(4)]
    f_px, pp = cfg.fx_norm * 320, (159.5, 47.5)
    with FrameStore(lambda i: jpegs[i], (320, 96), range(4), 2) as store:
        store.match([(0, 1)])
        with store.undistorted(range(4), f_px, pp, cfg.k1) as child:
            pc = store.pycolmap
            a, b = pc.Database.open(store.db), pc.Database.open(child.db)
            for i in range(4):
                ia, ib = (d.read_image_with_name(store.name(i)).image_id for d in (a, b))
                kp, keep = undistort_keypoints(a.read_keypoints(ia), (320, 96), f_px, pp, cfg.k1)
                assert 0 < len(keep) < a.num_keypoints_for_image(ia)  # the barrel's corners dropped
                assert np.array_equal(b.read_keypoints(ib), kp)
                assert np.array_equal(b.read_descriptors(ib).data, a.read_descriptors(ia).data[keep])
            assert b.num_matches() == 0 and a.num_matches() > 0
            a.close(), b.close()
            child.match([(0, 1), (1, 2)])
            b = pc.Database.open(child.db)
            assert b.num_matched_image_pairs() == 2 and b.num_verified_image_pairs() == 2
            b.close()
            folder = child.work
        assert not folder.exists() and store.db.exists()


def test_all_frames_of_a_short_video_across_segments_bounded():
    assert calib_long.all_frames(calib_long.MIN_ALL_FRAMES - 1) == []
    assert calib_long.all_frames(17) == list(range(17))
    f = calib_long.all_frames(450, 200)
    assert len(f) == 150 and f[:3] == [0, 3, 6] and f[-1] == 447  # every 3rd: ceil(450 / 200)


def test_the_whole_video_rule_asks_every_start_to_count_and_turn_as_a_window():
    rule = dict(every_start=True, min_rotation=8.0)
    chosen, why = calib_long.decide_long([start(0.612, rot=30.0, rep=0.51), start(0.614, rot=30.0)], **rule)
    assert why == "" and chosen["fit"]["f_norm"] == 0.614
    chosen, why = calib_long.decide_long([start(0.612, rot=30.0), start(0.53, rot=30.0, converged=False)], **rule)
    assert chosen is None and why == "from 0.5 W: the final adjustment did not converge"  # the long rule takes it
    assert calib_long.decide_long([start(0.612, rot=30.0), start(0.53, rot=30.0, converged=False)])[0] is not None
    chosen, why = calib_long.decide_long([start(0.612, rot=6.0), start(0.612, rot=6.0)], **rule)
    assert chosen is None and "turns 6.0 degrees" in why  # enough for the long rule (3 degrees), not for a window
    unfitted = {**start(0.6, rot=0.8), "fit": None}  # sfm.map_start fits no model that turns less than asked
    assert calib_long.why_not(unfitted, 8.0) == "turns 0.8 degrees"
    assert calib_long.why_not({**unfitted, "registered_fraction": 0.0}, 8.0) == "no model"


def test_a_speculative_second_start_gives_the_answer_of_one_after_the_other(tmp_path):
    """sfm.map_frames(speculate=True) on real pycolmap: the same reconstruction as without, bit for bit, where the
    first start is enough (the second is killed) and where the second is needed (a first start at 0.05 W)."""
    from camless_wild.camera import sfm
    from camless_wild.camera.feature_store import FrameStore
    from camless_wild.data.frames import encode_jpeg
    from camless_wild.world.synth import Renderer

    # (the numbers are not the truth: a 16-frame street at 480x144; what matters is that they are the same)
    cfg = replace(SynthConfig(), width=480, height=144, frames=16, seed=4, yaw_amplitude=0.3, supersample=1)
    r = Renderer(cfg)
    jpegs = [encode_jpeg(r.render(i)[0][..., ::-1]).tobytes() for i in range(16)]

    def numbers(rec):
        return [(x.start, x.n_registered, x.f_px, x.reprojection_px, x.radial) for x in (rec, *rec.alternatives)]

    with FrameStore(lambda i: jpegs[i], (480, 144), range(16), 2) as store, sfm.quiet_native_stderr():
        for starts, tried in ((sfm.STARTS, 1), ((0.05, 0.5), 2)):
            plain = sfm.map_frames(store, list(range(16)), starts, 1)
            fast = sfm.map_frames(store, list(range(16)), starts, 1, speculate=True)
            assert repr(numbers(fast)) == repr(numbers(plain))  # repr: exact, and nan equals nan
            assert 1 + len(plain.alternatives) == tried, [x.start for x in plain.alternatives]
