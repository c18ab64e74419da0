"""The rules of the lens (calib_lens.py) and of the long reconstruction (calib_long.py) by hand."""

import numpy as np
import pytest

from camless_wild.camera import calib_lens, calib_long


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
