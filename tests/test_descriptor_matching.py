"""descriptor_matching.py: COLMAP's brute-force SIFT matching by hand (angles, ratio test, distance bound, ties, cross
check) and against COLMAP's own brute-force matcher (real pycolmap) on rendered frames; FrameStore's exact matches are
the ones COLMAP then verifies."""

import shutil
from dataclasses import replace

import numpy as np
import pytest

from camless_wild.camera.descriptor_matching import match_descriptors


def _sift_like(vectors: np.ndarray) -> np.ndarray:
    """Rows scaled to norm 512 and rounded to uint8, as COLMAP stores SIFT descriptors."""
    v = np.asarray(vectors, np.float64)
    return np.round(512 * v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.uint8)


def _e(k: int) -> np.ndarray:
    """The k-th of 8 orthogonal unit vectors in 128 dimensions, each spread over a block of 16 (so that 512 x it fits
    uint8, as SIFT's components do)."""
    v = np.zeros(128)
    v[16 * k : 16 * (k + 1)] = 0.25
    return v


def test_matching_by_hand():
    """Angles between descriptors decide: a clear nearest neighbour is kept; a tie, a second neighbour nearly as near
    (ratio 0.8) and a neighbour beyond 0.7 rad are not; without the cross check a row may take another's neighbour."""
    e, c, s = _e, np.cos, np.sin
    # d2[6] lies on the arc from e(5) through d1[2] to e(1), 0.55 rad beyond d1[2]
    d2 = _sift_like(np.stack([*(e(2 + j) for j in range(6)), c(1.05) * e(5) + s(1.05) * e(1)]))
    d1 = _sift_like(
        np.stack(
            [
                c(0.2) * e(2) + s(0.2) * e(3),  # 0.2 rad from d2[0], 1.37 from d2[1]: kept
                e(3) + e(4),  # equally near d2[1] and d2[2]: a tie, rejected
                c(0.5) * e(5) + s(0.5) * e(1),  # 0.50 rad from d2[3], 0.55 from d2[6]: ratio 0.91, rejected
                c(0.75) * e(7) + s(0.75) * e(2),  # 0.75 rad from d2[5]: beyond 0.7, rejected
                c(0.1) * e(6) + s(0.1) * e(7),  # 0.1 rad from d2[4]: kept
                c(0.3) * e(6) + s(0.3) * e(7),  # nearest d2[4] too (0.3 rad), but d2[4]'s best is d1[4]
            ]
        )
    )
    both = match_descriptors(d1, d2)
    assert both.dtype == np.uint32 and both.tolist() == [[0, 0], [4, 4]]
    assert match_descriptors(d1, d2, cross_check=False).tolist() == [[0, 0], [4, 4], [5, 4]]
    # looser bounds let the third and fourth rows through one way (0.50 < 0.95 x 0.55; 0.75 <= 0.8)
    loose = match_descriptors(d1, d2, max_ratio=0.95, max_distance=0.8, cross_check=False).tolist()
    assert loose == [[0, 0], [2, 3], [3, 5], [4, 4], [5, 4]]
    assert match_descriptors(d1[:0], d2).shape == (0, 2) and match_descriptors(d1, d2[:1]).shape[1] == 2


def test_the_same_matches_as_colmaps_brute_force_matcher(tmp_path):
    """Real pycolmap on rendered frames: every pair's matches equal COLMAP's brute-force CPU matcher's, row for row
    (COLMAP stores none for a pair with fewer than min_num_inliers); FrameStore's exact matches are those, verified."""
    from camless_wild.camera.feature_store import FrameStore, sequential_pairs
    from camless_wild.data.frames import encode_jpeg
    from camless_wild.world.synth import Renderer, SynthConfig

    cfg = replace(SynthConfig(), width=480, height=144, frames=8, seed=5, yaw_amplitude=0.3, supersample=1)
    r = Renderer(cfg)
    jpegs = [encode_jpeg(r.render(i)[0][..., ::-1]).tobytes() for i in range(8)]
    pairs = sequential_pairs(list(range(8)), overlap=4)
    with FrameStore(lambda i: jpegs[i], (480, 144), range(8), 2) as store:
        store.extract(range(8))
        pc = store.pycolmap
        ref = tmp_path / "brute.db"
        shutil.copyfile(store.db, ref)
        store.match(pairs)
        listing = tmp_path / "pairs.txt"
        listing.write_text("".join(f"{store.name(a)} {store.name(b)}\n" for a, b in pairs))
        matching = pc.FeatureMatchingOptions()
        matching.sift.cpu_brute_force_matcher = True
        pairing = pc.ImportedPairingOptions()
        pairing.match_list_path = str(listing)
        geometry = pc.TwoViewGeometryOptions()
        pc.match_image_pairs(ref, matching_options=matching, pairing_options=pairing, device=pc.Device.cpu)
        ours, theirs = pc.Database.open(store.db), pc.Database.open(ref)
        try:
            kept = 0
            for a, b in pairs:
                ia, ib = (ours.read_image_with_name(store.name(i)).image_id for i in (a, b))
                mine = match_descriptors(ours.read_descriptors(ia).data, ours.read_descriptors(ib).data)
                colmap = theirs.read_matches(ia, ib)
                expected = mine if len(mine) >= geometry.min_num_inliers else mine[:0]
                assert np.array_equal(colmap, expected), (a, b)
                assert np.array_equal(ours.read_matches(ia, ib), expected), (a, b)
                kept += len(expected) > 0
            assert kept >= len(pairs) // 2
            assert ours.num_verified_image_pairs() == theirs.num_verified_image_pairs() > 0
        finally:
            ours.close(), theirs.close()
    with pytest.raises(ValueError, match="matcher 'faiss'"):
        FrameStore(lambda i: jpegs[i], (480, 144), range(8), 2, matcher="faiss")
    # the plain anchor's store keeps COLMAP's own matcher: its matches are COLMAP's, made and verified there
    with FrameStore(lambda i: jpegs[i], (480, 144), range(8), 2, matcher="colmap") as store:
        store.match(pairs)
        db = store.pycolmap.Database.open(store.db)
        try:
            assert db.num_matched_image_pairs() > 0 and db.num_verified_image_pairs() > 0
        finally:
            db.close()
