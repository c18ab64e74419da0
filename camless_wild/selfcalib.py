"""Test-time self-calibration of one video: feature tracks and a bundle adjustment in which the focal length is free.

The camera net sees two frames at a time, and in forward driving a focal error is then absorbed by the rotation and the
depth almost exactly (METHOD.md 2b). Across many frames it is not: one 3D point seen while the heading changes traces
a path whose shape depends on f. This is what structure-from-motion self-calibration uses, and what `camless calibrate
--method fit` does, for square pixels and the principal point at the image centre:

1. KLT tracks (OpenCV), checked forward-backward and by a per-pair fundamental-matrix RANSAC (moving objects drop out);
2. a bundle adjustment over all frames of a window: per-frame pose, per-track inverse depth (anchored at its first
   view) and log f, minimising the Huber reprojection error in float64 with L-BFGS, started from a few focal lengths;
   the start with the lowest final cost wins;
3. the median over the windows whose starts ended within 2 % of each other (f is determined there); over all windows,
   with a warning, when none did.

Inside the fit, pixel coordinates have their edges at integers (OpenCV's track positions + 0.5) and the principal
point is the geometric centre, (W/2, H/2) there. In geometry.py's convention (centres at integers) that point is
((W - 1)/2, (H - 1)/2): half a pixel from the normalised 0.5 that the networks and `calibrate`'s output call the centre.
Only f leaves the fit; how much that half pixel moves it has not been measured.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from camless_wild import geometry

FOCAL_STARTS = (0.45, 0.7, 1.1)  # f/W the bundle adjustment is started from (wide, normal, long lens)
HUBER_PX = 1.0


@dataclass
class Tracks:
    frame: np.ndarray  # [M] frame index of each observation
    track: np.ndarray  # [M] track index
    uv: np.ndarray  # [M, 2] continuous pixel coordinates
    n_frames: int
    n_tracks: int
    size: tuple[int, int]  # (W, H) of the frames tracked


def track_features(
    gray: list[np.ndarray],
    max_corners: int = 400,
    min_distance: int = 6,
    fb_max: float = 0.5,
    min_length: int = 4,
    anchor_refine: bool = True,
) -> Tracks:
    """Grayscale uint8 frames [H, W] -> tracks of at least min_length frames."""
    h, w = gray[0].shape
    lk = dict(winSize=(15, 15), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    tracks: list[list[tuple[int, float, float]]] = []
    active: list[int] = []
    prev = None
    for i, g in enumerate(gray):
        if prev is not None and active:
            p0 = np.array([tracks[t][-1][1:] for t in active], np.float32).reshape(-1, 1, 2)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, g, p0, None, **lk)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(g, prev, p1, None, **lk)
            a, b = p0.reshape(-1, 2), p1.reshape(-1, 2)
            ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back.reshape(-1, 2) - a, axis=1) < fb_max)
            ok &= (b[:, 0] >= 0) & (b[:, 0] <= w - 1) & (b[:, 1] >= 0) & (b[:, 1] <= h - 1)
            if ok.sum() >= 8:  # rigid-scene check: outliers of the pair's fundamental matrix end their track
                _, inl = cv2.findFundamentalMat(a[ok], b[ok], cv2.FM_RANSAC, 1.0, 0.999)
                if inl is not None:
                    ok[np.nonzero(ok)[0][inl.ravel() == 0]] = False
            if anchor_refine and ok.any():
                # refine against each track's first view (frame-to-frame KLT drifts: its template is re-sampled every frame)
                for fa in np.unique([tracks[t][0][0] for t, good in zip(active, ok) if good]):
                    sel = [k for k, t in enumerate(active) if ok[k] and tracks[t][0][0] == fa]
                    pa = np.array([tracks[active[k]][0][1:] for k in sel], np.float32).reshape(-1, 1, 2)
                    guess = b[sel].reshape(-1, 1, 2).copy()
                    ref, st3, _ = cv2.calcOpticalFlowPyrLK(
                        gray[fa], g, pa, guess, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk
                    )
                    ref = ref.reshape(-1, 2)
                    close = (st3.ravel() == 1) & (np.linalg.norm(ref - b[sel], axis=1) < 1.0)
                    b[np.array(sel)[close]] = ref[close]
            keep = []
            for t, good, p in zip(active, ok, b):
                if good:
                    tracks[t].append((i, float(p[0]), float(p[1])))
                    keep.append(t)
            active = keep
        if len(active) < 0.7 * max_corners:
            mask = np.full((h, w), 255, np.uint8)
            for t in active:
                cv2.circle(mask, (int(tracks[t][-1][1]), int(tracks[t][-1][2])), min_distance, 0, -1)
            new = cv2.goodFeaturesToTrack(g, max_corners - len(active), 0.01, min_distance, mask=mask, blockSize=5)
            for p in [] if new is None else new.reshape(-1, 2):
                tracks.append([(i, float(p[0]), float(p[1]))])
                active.append(len(tracks) - 1)
        prev = g
    kept = [t for t in tracks if len(t) >= min_length]
    if not kept:
        return Tracks(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), len(gray), 0, (w, h))
    frame = np.array([o[0] for t in kept for o in t])
    track = np.array([j for j, t in enumerate(kept) for _ in t])
    uv = np.array([(o[1] + 0.5, o[2] + 0.5) for t in kept for o in t])
    return Tracks(frame, track, uv, len(gray), len(kept), (w, h))


@dataclass
class Fit:
    f: float  # focal length in pixels of the tracked frames
    cost: float  # mean robust reprojection cost per observation at the optimum
    rms_px: float  # RMS reprojection error of the inlier observations (pixels)
    n_observations: int
    n_tracks: int
    start: float  # the f/W this fit started from


def initial_poses(tr: Tracks, f: float) -> np.ndarray:
    """Frame 0 -> frame i [n, 4, 4], chained from the essential matrix of each consecutive pair at focal f (unit steps:
    a steady speed); a pair with too few tracks repeats the previous motion."""
    w, h = tr.size
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    n = tr.n_frames
    out = np.tile(np.eye(4), (n, 1, 1))
    step = np.eye(4)
    step[2, 3] = -1.0
    by_frame = {}
    for i in range(n):
        m = tr.frame == i
        by_frame[i] = dict(zip(tr.track[m], tr.uv[m] - 0.5))
    for i in range(n - 1):
        a, b = by_frame[i], by_frame[i + 1]
        common = [t for t in a if t in b]
        if len(common) >= 12:
            p0 = np.array([a[t] for t in common], np.float64)
            p1 = np.array([b[t] for t in common], np.float64)
            K2 = K.copy()
            K2[:2, 2] -= 0.5  # OpenCV pixel centres
            E, inl = cv2.findEssentialMat(p0, p1, K2, cv2.RANSAC, 0.999, 1.0)
            if E is not None and E.shape == (3, 3):
                _, R, t, _ = cv2.recoverPose(E, p0, p1, K2, mask=inl)
                t = t.ravel() / max(np.linalg.norm(t), 1e-12)
                if t[2] > 0:  # the camera moves forward: scene points approach, t (in frame i+1) = -forward
                    t = -t
                step = np.eye(4)
                step[:3, :3], step[:3, 3] = R, t
        out[i + 1] = step @ out[i]
    return out


def triangulate_inverse_depth(tr: Tracks, f: float, poses: np.ndarray) -> np.ndarray:
    """One inverse depth per track in its anchor view, from its first and last observation (midpoint); far if degenerate."""
    w, h = tr.size
    Kinv = np.linalg.inv(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]]))
    q = np.full(tr.n_tracks, 0.01)
    for j in range(tr.n_tracks):
        m = np.nonzero(tr.track == j)[0]
        ia, ib = m[tr.frame[m].argmin()], m[tr.frame[m].argmax()]
        fa, fb = tr.frame[ia], tr.frame[ib]
        Ta, Tb = poses[fa], poses[fb]
        rel = Tb @ np.linalg.inv(Ta)  # anchor camera -> camera b
        da = Kinv @ np.r_[tr.uv[ia], 1.0]
        db = Kinv @ np.r_[tr.uv[ib], 1.0]
        R, t = rel[:3, :3], rel[:3, 3]
        # z * R da + t = s * db  ->  least squares in (z, s)
        A = np.stack([R @ da, -db], 1)
        sol, *_ = np.linalg.lstsq(A, -t, rcond=None)
        if sol[0] > 1e-3 and sol[1] > 1e-3:
            q[j] = 1.0 / sol[0]
    return q


def _residual(log_f, pose_i, pose_a, log_q, uv_a, uv_o, centre):
    """One observation: the anchor's ray at inverse depth q, moved from the anchor frame to frame i and projected. [2]"""
    f = log_f.exp()
    ray = torch.cat([(uv_a - centre) / f, torch.ones(1, dtype=uv_a.dtype)])
    x = ray / log_q.exp()
    Ra, Ri = geometry.axis_angle_to_matrix(pose_a[:3]), geometry.axis_angle_to_matrix(pose_i[:3])
    xw = Ra.T @ (x - pose_a[3:])
    xc = Ri @ xw + pose_i[3:]
    return f * xc[:2] / xc[2].clamp_min(1e-3) + centre - uv_o


def bundle_adjust(tr: Tracks, f_start: float, iterations: int = 60, init_poses: np.ndarray | None = None) -> Fit:
    """Levenberg-Marquardt over log f, the poses of frames 1.. (frame 0 is the world) and one inverse depth per track
    (anchored at its first view), with Huber weights (IRLS). The scale is fixed by a prior on the mean log inverse depth."""
    from torch.func import jacrev, vmap

    dt = torch.float64
    w, h = tr.size
    order = np.lexsort((tr.frame, tr.track))
    fr, tk, uv = tr.frame[order], tr.track[order], tr.uv[order]
    is_anchor = np.r_[True, tk[1:] != tk[:-1]]
    first = np.zeros(tr.n_tracks, int)
    first[tk[is_anchor]] = np.nonzero(is_anchor)[0]
    a_frame = fr[first][tk[~is_anchor]]
    o_frame, o_track = fr[~is_anchor], tk[~is_anchor]
    uv_a = torch.tensor(uv[first][tk[~is_anchor]], dtype=dt)
    uv_o = torch.tensor(uv[~is_anchor], dtype=dt)
    n, T, M = tr.n_frames, tr.n_tracks, len(uv_o)
    centre = torch.tensor([w / 2, h / 2], dtype=dt)
    poses = torch.zeros(n, 6, dtype=dt)
    if init_poses is None:
        init_poses = initial_poses(tr, f_start)
    poses[:, :3] = geometry.matrix_to_axis_angle(torch.tensor(init_poses[:, :3, :3], dtype=dt))
    poses[:, 3:] = torch.tensor(init_poses[:, :3, 3], dtype=dt)
    poses[0] = 0
    log_f = torch.tensor(float(np.log(f_start)), dtype=dt)
    log_q = torch.tensor(np.log(triangulate_inverse_depth(tr, f_start, init_poses)), dtype=dt)
    q0 = float(log_q.mean())  # the scale gauge: the prior keeps the mean log inverse depth where it starts
    # columns: 0 = log f, 1 + 6 (i - 1) .. = pose of frame i >= 1, 1 + 6 (n - 1) + j = track j
    P = 1 + 6 * (n - 1) + T
    ar6 = torch.arange(6)
    cols = torch.cat(
        [
            torch.zeros(M, 1, dtype=torch.long),
            1 + 6 * (torch.tensor(o_frame)[:, None] - 1) + ar6,
            1 + 6 * (torch.tensor(a_frame)[:, None] - 1) + ar6,
            (1 + 6 * (n - 1) + torch.tensor(o_track))[:, None],
        ],
        1,
    )  # [M, 14]
    live = torch.cat(
        [
            torch.ones(M, 1, dtype=torch.bool),
            (torch.tensor(o_frame) > 0)[:, None].expand(M, 6),
            (torch.tensor(a_frame) > 0)[:, None].expand(M, 6),
            torch.ones(M, 1, dtype=torch.bool),
        ],
        1,
    )
    cols = torch.where(live, cols, torch.zeros_like(cols))
    of, af, ot = torch.tensor(o_frame), torch.tensor(a_frame), torch.tensor(o_track)
    res_fn = vmap(_residual, in_dims=(None, 0, 0, 0, 0, 0, None))
    jac_fn = vmap(jacrev(_residual, argnums=(0, 1, 2, 3)), in_dims=(None, 0, 0, 0, 0, 0, None))
    prior_w = 100.0

    def evaluate(lf, ps, lq):
        r = res_fn(lf, ps[of], ps[af], lq[ot], uv_a, uv_o, centre)
        e = r.norm(dim=1)
        rho = torch.where(e < HUBER_PX, 0.5 * e**2, HUBER_PX * (e - 0.5 * HUBER_PX))
        return r, e, float(rho.sum() + 0.5 * prior_w * (lq.mean() - q0) ** 2)

    r, e, cost = evaluate(log_f, poses, log_q)
    lam = None
    for _ in range(iterations):
        jf, jpi, jpa, jq = jac_fn(log_f, poses[of], poses[af], log_q[ot], uv_a, uv_o, centre)
        J = torch.cat([jf[:, :, None], jpi, jpa, jq[:, :, None]], 2) * live[:, None, :]  # [M, 2, 14]
        wt = torch.where(e < HUBER_PX, torch.ones_like(e), HUBER_PX / e.clamp_min(1e-12))
        Hb = torch.einsum("m,mai,maj->mij", wt, J, J)
        gb = torch.einsum("m,mai,ma->mi", wt, J, r)
        H = (
            torch.zeros(P * P, dtype=dt)
            .index_add_(0, (cols[:, :, None] * P + cols[:, None, :]).reshape(-1), Hb.reshape(-1))
            .reshape(P, P)
        )
        g = torch.zeros(P, dtype=dt).index_add_(0, cols.reshape(-1), gb.reshape(-1))
        qs = slice(1 + 6 * (n - 1), P)
        H[qs, qs] += prior_w / T**2
        g[qs] += prior_w * (log_q.mean() - q0) / T
        diag = H.diagonal().clamp_min(1e-9)
        if lam is None:
            lam = 1e-3
        improved = False
        for _try in range(10):
            step = torch.linalg.solve(H + lam * torch.diag(diag), -g)
            lf2 = log_f + step[0]
            ps2 = poses.clone()
            ps2[1:] += step[1 : 1 + 6 * (n - 1)].reshape(n - 1, 6)
            lq2 = log_q + step[qs]
            r2, e2, c2 = evaluate(lf2, ps2, lq2)
            if c2 < cost:
                log_f, poses, log_q, r, e = lf2, ps2, lq2, r2, e2
                done = cost - c2 < 1e-9 * cost
                cost = c2
                lam = max(lam / 3, 1e-9)
                improved = True
                break
            lam *= 4
        if not improved or done:
            break
    inl = e < 3 * HUBER_PX
    rms = float(e[inl].pow(2).mean().sqrt()) if inl.any() else float("nan")
    return Fit(float(log_f.exp()), cost / max(M, 1), rms, M, T, f_start / w)


WINDOW = (
    40  # frames per bundle adjustment: shorter windows see too little rotation (f/W 0.52-0.71 on 20 frames, measured)
)


def self_calibrate(
    frames_rgb: list[np.ndarray], window: int = WINDOW, max_width: int = 640, starts: tuple[float, ...] = FOCAL_STARTS
) -> dict:
    """RGB frames of one camera (square pixels, centred principal point) -> f/W per window of frames and their median."""
    h0, w0 = frames_rgb[0].shape[:2]
    s = min(1.0, max_width / w0)
    size = (int(round(w0 * s)), int(round(h0 * s)))
    gray = [
        cv2.cvtColor(cv2.resize(f, size, interpolation=cv2.INTER_AREA) if s < 1 else f, cv2.COLOR_RGB2GRAY)
        for f in frames_rgb
    ]
    n = len(gray)
    spans = [(a, min(a + window, n)) for a in range(0, max(n - window // 2, 1), window)]
    # one thread for torch and OpenCV: with more, round-off in the LM and the order of equally strong corners (OpenCV's
    # dynamically scheduled parallel loops) change with the machine's load, and the fit can land in another minimum
    threads, cv_threads = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        fits = _fit_windows(gray, spans, size, starts)
    finally:
        torch.set_num_threads(threads)
        cv2.setNumThreads(cv_threads)
    if not fits:
        return {
            "f_norm": float("nan"),
            "windows": [],
            "reason": "fewer than 20 feature tracks in every window of frames",
        }
    f_norm, used = combine_windows(fits)
    f = np.array([x["f_norm"] for x in used])
    out = {
        "f_norm": f_norm,
        "f_norm_std": float(f.std()),
        "windows": fits,
        "n_determined": sum(x["determined"] for x in fits),
        "window": window,
        "tracked_size": list(size),
    }
    if not out["n_determined"]:
        out["warning"] = (
            "the focal length is not pinned down by this video (in every window the fits from different starting focal "
            "lengths end apart): treat f/W as a rough guess; a longer clip with turns helps"
        )
    return out


AGREE = 0.02  # starts ending within 2 % of each other: the window determines f (measured: 3-7 % from the truth)


def combine_windows(fits: list[dict]) -> tuple[float, list[dict]]:
    """The median f/W over the windows whose starts agree, and those windows; over all windows when none does.

    Where f is weakly observable (little rotation, tracking noise) the cost is flat in f: each start stops near where it
    began, and the lowest cost among them is arbitrary (measured on the unseen-camera benchmark: +32 % from one such
    window against +6.8 % from the window beside it whose starts agreed)."""
    determined = [x for x in fits if x["determined"]]
    used = determined or fits
    return float(np.median([x["f_norm"] for x in used])), used


def _fit_windows(
    gray: list[np.ndarray], spans: list[tuple[int, int]], size: tuple[int, int], starts: tuple[float, ...]
) -> list[dict]:
    fits = []
    for a, b in spans:
        if b - a < 10:
            continue
        tr = track_features(gray[a:b])
        if tr.n_tracks < 20:
            continue
        runs = [bundle_adjust(tr, x * size[0]) for x in starts]
        best = min(runs, key=lambda x: x.cost)
        ends = [x.f for x in runs]
        fits.append(
            {
                "frames": [a, b],
                "f_norm": best.f / size[0],
                "determined": bool(max(ends) / min(ends) - 1 <= AGREE),
                "rms_px": best.rms_px,
                "n_tracks": tr.n_tracks,
                "starts": {f"{x.start:.2f}": x.f / size[0] for x in runs},
            }
        )
    return fits
