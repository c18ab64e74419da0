"""The procedural street the synthetic world is made of: its geometry (a textured road with lane marks, sidewalks,
facades in blocks of varying setback and height with the side walls between blocks, parked boxes, sky at infinity),
the intersection of camera rays with it and its shading. World frame: X right, Y down, Z forward; the road is the plane
Y = CAM_HEIGHT. The camera, its trajectory and the rendering of frames are synth.py's."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from camless_wild.camera.lens import distort, is_pinhole, undistort

CAM_HEIGHT = 1.5
ROAD_HALF = 5.5
SKY, GROUND, FACADE, SIDEWALL, BOX = 0, 1, 2, 3, 4
FAR = 160.0  # metres: facades and boxes beyond are not intersected (sub-pixel at these resolutions)


def _keep_nearest(tt, rays, t, kind, obj, axis, surface: int, ids: np.ndarray, face: int | np.ndarray) -> None:
    """Candidate hits tt [M, B] (inf: none) of objects ids [B] along rays [M], face axis an int or per candidate [M, B]:
    where the nearest beats the hit so far t, it becomes the hit (in place; ties keep the earlier object)."""
    m = np.arange(len(rays))
    j = tt.argmin(1)
    tb = tt[m, j]
    hit = tb < t[rays]
    hr = rays[hit]
    t[hr], kind[hr], obj[hr] = tb[hit], surface, ids[j[hit]]
    axis[hr] = face if np.isscalar(face) else face[m, j][hit]


@dataclass
class PixelGrid:
    """The rays of one camera view: pixel (u, v) of set k is ray k * width * height + v * width + u; culls objects to
    their projected rectangle (in every set: the sets are sub-pixel offsets of the same pixels)."""

    K: np.ndarray  # [3, 3]
    R: np.ndarray  # [3, 3] camera-to-world rotation
    width: int
    height: int
    sets: int = 1  # ray sets stacked one after the other (the sub-pixel samples), each the full grid
    lens: tuple[float, float] = (0.0, 0.0)  # (k1, k2) of lens.py: the pixels' rays were undistorted

    def _rectangle(self, xs: np.ndarray, ys: np.ndarray) -> tuple[float, float, float, float]:
        """The pixel rectangle (u0, u1, v0, v1) holding the image through the lens of the normalised rectangle spanned by
        xs, ys (undistorted coordinates of one object's corners): the rectangle, clipped to what the frame's rays
        reach, has its boundary sampled and distorted (a monotone radial map takes the boundary to the boundary, so the
        bounding box of the one is the other's), plus 2 pixels for the curve between samples."""
        if not hasattr(self, "_reach"):
            w, h = self.width, self.height
            t = np.linspace(0, 1, 65)
            u = np.r_[t * w - 0.5, np.full(65, w - 0.5), t * w - 0.5, np.full(65, -0.5)]  # the frame's outer edges
            v = np.r_[np.full(65, -0.5), t * h - 0.5, np.full(65, h - 0.5), t * h - 0.5]
            x, y = undistort((u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], *self.lens)
            object.__setattr__(self, "_reach", (x.min(), x.max(), y.min(), y.max()))
        rx0, rx1, ry0, ry1 = self._reach
        x0, x1 = max(float(xs.min()), rx0), min(float(xs.max()), rx1)
        y0, y1 = max(float(ys.min()), ry0), min(float(ys.max()), ry1)
        if x0 > x1 or y0 > y1:
            return 1.0, 0.0, 1.0, 0.0  # empty
        t = np.linspace(0, 1, 33)
        bx = np.r_[x0 + t * (x1 - x0), np.full(33, x1), x0 + t * (x1 - x0), np.full(33, x0)]
        by = np.r_[np.full(33, y0), y0 + t * (y1 - y0), np.full(33, y1), y0 + t * (y1 - y0)]
        dx, dy = distort(bx, by, *self.lens)
        u, v = self.K[0, 0] * dx + self.K[0, 2], self.K[1, 1] * dy + self.K[1, 2]
        return u.min() - 1, u.max() + 1, v.min() - 1, v.max() + 1

    def candidates(self, corners: np.ndarray, o: np.ndarray) -> list[np.ndarray]:
        """Corners of convex objects [B, C, 3] (world) seen from o -> per object the indices of the rays that can hit it:
        those of its projected rectangle; of an object that reaches behind the camera, the rectangle of its part in
        front (clipped at camera z = NEAR: a ray of camera z 1 hits only where t = z > 1e-6); none when off the
        image or wholly behind."""
        near = 1e-6
        cam = (corners - o) @ self.R  # R^T (X - o), row-wise
        z = cam[..., 2]
        front = (z > 1e-3).all(1)
        zs = np.where(z > 1e-3, z, 1.0)
        u = self.K[0, 0] * cam[..., 0] / zs + self.K[0, 2]
        v = self.K[1, 1] * cam[..., 1] / zs + self.K[1, 2]
        out = []
        n = self.width * self.height
        bent = not is_pinhole(*self.lens)
        for b in range(len(corners)):
            ub, vb = u[b], v[b]
            if bent and front[b]:
                ub, vb = cam[b, :, 0] / z[b], cam[b, :, 1] / z[b]  # normalised, to _rectangle below
            if not front[b]:
                ahead, behind = cam[b][z[b] > near], cam[b][z[b] <= near]
                if not len(ahead):
                    out.append(np.zeros(0, np.int64))
                    continue
                # the part in front is the hull of the corners ahead and of the points where the segments from them
                # to the corners behind cross z = near
                s = (near - behind[None, :, 2]) / (ahead[:, None, 2] - behind[None, :, 2])
                cut = behind[None] + s[..., None] * (ahead[:, None] - behind[None])
                pts = np.concatenate([ahead, cut.reshape(-1, 3)])
                pz = np.maximum(pts[:, 2], near)
                ub = np.clip(self.K[0, 0] * pts[:, 0] / pz + self.K[0, 2], -1e7, 1e7)
                vb = np.clip(self.K[1, 1] * pts[:, 1] / pz + self.K[1, 2], -1e7, 1e7)
                if bent:
                    ub, vb = pts[:, 0] / pz, pts[:, 1] / pz
            if bent:
                u0f, u1f, v0f, v1f = self._rectangle(ub, vb)
                ub, vb = np.array([u0f, u1f]), np.array([v0f, v1f])
            # 1 pixel of margin: the rays are within 1/4 pixel of the centres (supersampling), plus round-off
            u0, u1 = max(int(np.floor(ub.min())) - 1, 0), min(int(np.ceil(ub.max())) + 1, self.width - 1)
            v0, v1 = max(int(np.floor(vb.min())) - 1, 0), min(int(np.ceil(vb.max())) + 1, self.height - 1)
            if u0 > u1 or v0 > v1:
                out.append(np.zeros(0, np.int64))
                continue
            one = (np.arange(v0, v1 + 1)[:, None] * self.width + np.arange(u0, u1 + 1)[None, :]).ravel()
            out.append(one if self.sets == 1 else (np.arange(self.sets)[:, None] * n + one[None, :]).ravel())
        return out


class Noise:
    """Seeded value noise on a periodic lattice, bilinear with smoothstep, several octaves."""

    def __init__(self, rng: np.random.Generator, size: int = 256):
        self.table = rng.random((size, size)).astype(np.float32)
        self.size = size

    def __call__(self, u: np.ndarray, v: np.ndarray, scale: float, octaves: int = 3) -> np.ndarray:
        # the plain formula is tests/test_synth.py's: t[j, i] with % size; here one flat gather per corner and & for a
        # power-of-two lattice (the same lattice indices, so the same bits; half the time of a frame's shading)
        size = self.size
        flat = self.table.ravel()
        wrap = (lambda k: k & (size - 1)) if size & (size - 1) == 0 else (lambda k: k % size)
        total = np.zeros(u.shape, np.float32)
        amp, norm = 1.0, 0.0
        for o in range(octaves):
            s = scale / (2**o)
            x, y = u / s, v / s
            x0, y0 = np.floor(x), np.floor(y)
            fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
            fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
            i0 = wrap(x0.astype(np.int64))
            j0 = wrap(y0.astype(np.int64) + 37 * o)
            i1, j1 = wrap(i0 + 1), wrap(j0 + 1)
            r0, r1 = j0 * size, j1 * size
            a = flat.take(r0 + i0) * (1 - fx) + flat.take(r0 + i1) * fx
            b = flat.take(r1 + i0) * (1 - fx) + flat.take(r1 + i1) * fx
            total += amp * (a * (1 - fy) + b * fy)
            norm += amp
            amp *= 0.5
        return total / norm


class World:
    """The street of one seed: blocks of facades, parked boxes, textures."""

    def __init__(self, seed: int, length: float):
        rng = np.random.default_rng(seed)
        self.noise = Noise(rng)
        self.blocks = []  # per side (+1 right, -1 left): arrays z0, z1, setback, top (Y of the roof), colour
        for side in (1, -1):
            z, rows = -30.0, []
            while z < length + 250:
                L = rng.uniform(6, 16)
                rows.append(
                    (z, z + L, rng.uniform(7.0, 13.0), CAM_HEIGHT - rng.uniform(5, 16), *rng.uniform(0.25, 0.85, 3))
                )
                z += L
            a = np.array(rows)
            self.blocks.append((side, a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4:7]))
        boxes, z = [], 4.0
        while z < length + 250:
            z += rng.uniform(5, 25)
            side = rng.choice([-1, 1])
            x_in = 3.6 + rng.uniform(0, 0.3)
            lo = np.array([x_in if side > 0 else -x_in - 1.8, CAM_HEIGHT - rng.uniform(1.3, 1.8), z])
            hi = np.array([x_in + 1.8 if side > 0 else -x_in, CAM_HEIGHT, z + rng.uniform(3.8, 4.8)])
            boxes.append((lo, hi, rng.uniform(0.1, 0.9, 3)))
        self.box_lo = np.array([b[0] for b in boxes])
        self.box_hi = np.array([b[1] for b in boxes])
        self.box_col = np.array([b[2] for b in boxes])

    # --- intersections -------------------------------------------------------------------------
    def intersect(
        self, o: np.ndarray, d: np.ndarray, grid: PixelGrid | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Rays o [3], d [N,3] -> (t [N] (inf: sky), kind [N], object index [N], face normal axis [N]).

        With grid (d is the camera's full pixel grid, row-major, within 1/4 pixel of the pixel centres) each object is
        tested only against the rays of its projected bounding rectangle: the same arithmetic per ray and object, in the
        same order, so the same result bit for bit (tested) at a fraction of the cost."""
        n = len(d)
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)  # no division by zero below
        inv = 1.0 / d
        t = np.full(n, np.inf)
        kind = np.zeros(n, np.int8)
        obj = np.zeros(n, np.int64)
        axis = np.zeros(n, np.int8)
        tg = np.where(d[:, 1] > 1e-9, (CAM_HEIGHT - o[1]) * inv[:, 1], np.inf)
        hit = tg < t
        t[hit], kind[hit], axis[hit] = tg[hit], GROUND, 1
        zc = o[2]
        for bi, (side, z0, z1, setback, top, _) in enumerate(self.blocks):
            heading = d[:, 0] * side > 1e-9  # only rays heading to this side can hit it
            idx = np.nonzero((z1 > zc - 40) & (z0 < zc + FAR))[0]
            xs = side * setback[idx]
            k = idx[:-1]
            near_k = np.where(setback[k] <= setback[k + 1], k, k + 1)
            xa, xb = side * setback[k], side * setback[k + 1]
            lo, hi = np.minimum(xa, xb), np.maximum(xa, xb)
            if grid is None:
                rays = np.nonzero(heading)[0]
                if not len(rays):
                    continue
                self._facades(o, d, inv, rays, t, kind, obj, axis, bi, idx, xs, z0[idx], z1[idx], top[idx])
                if len(k):
                    self._walls(o, d, inv, rays, t, kind, obj, axis, bi, near_k, lo, hi, z1[k], top[near_k])
                continue
            # quads: the facade x = xs, z0 <= z < z1 and the wall z = z1[k] between two blocks, each from its top down to
            # the road (a hit below the road is behind the road's own hit, so bounding at CAM_HEIGHT changes nothing)
            fz0, fz1, ftop = z0[idx], z1[idx], top[idx]
            road = np.full(len(idx), CAM_HEIGHT)
            fq = np.stack([np.broadcast_to(xs[:, None], (len(idx), 4)), np.stack([ftop, ftop, road, road], 1)], 2)
            fq = np.concatenate([fq, np.stack([fz0, fz1, fz0, fz1], 1)[:, :, None]], 2)  # [B, 4, 3]
            for j, rays in enumerate(grid.candidates(fq, o)):
                rays = rays[heading[rays]]
                if len(rays):
                    s = slice(j, j + 1)
                    self._facades(o, d, inv, rays, t, kind, obj, axis, bi, idx[s], xs[s], fz0[s], fz1[s], ftop[s])
            if len(k):
                wz, wtop = z1[k], top[near_k]
                road = np.full(len(k), CAM_HEIGHT)
                wq = np.stack([np.stack([lo, hi, lo, hi], 1), np.stack([wtop, wtop, road, road], 1)], 2)
                wq = np.concatenate([wq, np.broadcast_to(wz[:, None, None], (len(k), 4, 1))], 2)  # [B, 4, 3]
                for j, rays in enumerate(grid.candidates(wq, o)):
                    rays = rays[heading[rays]]
                    if len(rays):
                        s = slice(j, j + 1)
                        self._walls(o, d, inv, rays, t, kind, obj, axis, bi, near_k[s], lo[s], hi[s], wz[s], wtop[s])
        bidx = np.nonzero((self.box_hi[:, 2] > zc - 10) & (self.box_lo[:, 2] < zc + FAR))[0]
        if len(bidx):
            if grid is None:
                self._boxes(o, inv, np.arange(n), t, kind, obj, axis, bidx)
            else:
                lo, hi = self.box_lo[bidx], self.box_hi[bidx]
                ends = np.stack([lo, hi], 1)  # [B, 2, 3]
                corners = np.stack([ends[:, [a, b, c], [0, 1, 2]] for a in (0, 1) for b in (0, 1) for c in (0, 1)], 1)
                for j, rays in enumerate(grid.candidates(corners, o)):
                    if len(rays):
                        self._boxes(o, inv, rays, t, kind, obj, axis, bidx[j : j + 1])
        return t, kind, obj, axis

    @staticmethod
    def _facades(o, d, inv, rays, t, kind, obj, axis, bi, idx, xs, z0, z1, top) -> None:
        """The facades idx (x = xs, z0 <= z < z1, Y >= top) of side bi against rays; updates the nearest hit in place."""
        dr, ir = d[rays], inv[rays]
        tf = (xs[None, :] - o[0]) * ir[:, 0:1]  # [M, B]
        zh = o[2] + tf * dr[:, 2:3]
        yh = o[1] + tf * dr[:, 1:2]
        ok = (tf > 1e-6) & (zh >= z0[None]) & (zh < z1[None]) & (yh >= top[None])
        _keep_nearest(np.where(ok, tf, np.inf), rays, t, kind, obj, axis, FACADE, (bi << 20) + idx, 0)

    @staticmethod
    def _walls(o, d, inv, rays, t, kind, obj, axis, bi, near_k, lo, hi, z, top) -> None:
        """The side walls at z between the setbacks lo..hi (owned by block near_k, Y >= top) against rays; in place."""
        dr, ir = d[rays], inv[rays]
        tw = (z[None, :] - o[2]) * ir[:, 2:3]
        xh = o[0] + tw * dr[:, 0:1]
        yh = o[1] + tw * dr[:, 1:2]
        ok = (tw > 1e-6) & (xh >= lo[None]) & (xh <= hi[None]) & (yh >= top[None])
        _keep_nearest(np.where(ok, tw, np.inf), rays, t, kind, obj, axis, SIDEWALL, (bi << 20) + near_k, 2)

    def _boxes(self, o, inv, rays, t, kind, obj, axis, bidx) -> None:
        """The boxes bidx (slab test) against rays; updates the nearest hit in place."""
        lo, hi = self.box_lo[bidx], self.box_hi[bidx]
        ir = inv[rays]
        t1 = (lo[None] - o) * ir[:, None, :]  # [M, B, 3]
        t2 = (hi[None] - o) * ir[:, None, :]
        tmin = np.minimum(t1, t2)
        tn = tmin.max(2)
        tx = np.maximum(t1, t2).min(2)
        tn = np.where((tn <= tx) & (tn > 1e-6), tn, np.inf)
        _keep_nearest(tn, rays, t, kind, obj, axis, BOX, bidx, tmin.argmax(2))  # face: the slab entered last

    # --- shading -------------------------------------------------------------------------------
    def shade(
        self, o: np.ndarray, d: np.ndarray, t: np.ndarray, kind: np.ndarray, obj: np.ndarray, axis: np.ndarray
    ) -> np.ndarray:
        n = len(d)
        col = np.zeros((n, 3), np.float32)
        p = o[None] + np.where(np.isfinite(t), t, 0)[:, None] * d
        nz = self.noise
        m = kind == SKY
        if m.any():
            up = np.clip(-d[m, 1] / np.linalg.norm(d[m], axis=1), 0, 1)
            col[m] = np.stack([0.75 - 0.35 * up, 0.85 - 0.3 * up, 0.98 - 0.1 * up], 1)
        m = kind == GROUND
        if m.any():
            x, z = p[m, 0], p[m, 2]
            n1 = nz(x, z, 1.5, 4)
            n2 = nz(x + 100, z, 0.25, 2)
            road = np.abs(x) < ROAD_HALF
            base = np.where(road, 0.30 + 0.18 * n1 + 0.08 * n2, 0.52 + 0.15 * n1 + 0.06 * n2)
            tiles = (~road) & ((np.abs((x % 1.2) - 0.6) > 0.56) | (np.abs((z % 1.2) - 0.6) > 0.56))
            base = np.where(tiles, base - 0.15, base)
            centre = (np.abs(x) < 0.09) & ((z % 6.0) < 3.0)
            edge = np.abs(np.abs(x) - (ROAD_HALF - 0.25)) < 0.09
            lane = (np.abs(np.abs(x) - 1.8) < 0.07) & ((z % 9.0) < 2.5)
            white = centre | edge | lane
            base = np.where(white, 0.85 + 0.1 * n2, base)
            col[m] = np.stack([base, base * 0.98, base * 0.95 + 0.02 * (~white)], 1)
        for k in (FACADE, SIDEWALL):
            m = kind == k
            if not m.any():
                continue
            side_i = obj[m] >> 20
            bidx = obj[m] & ((1 << 20) - 1)
            colours = np.zeros((m.sum(), 3), np.float32)
            for si, (_side, *_rest, cols) in enumerate(self.blocks):
                sel = side_i == si
                colours[sel] = cols[bidx[sel]]
            u = p[m, 2] if k == FACADE else p[m, 0]
            v = p[m, 1]
            n1 = nz(u + 13 * bidx, v, 2.0, 4)[:, None]
            wu, wv = (u + 0.37 * bidx) % 2.6, (v + 0.5) % 3.2
            window = (wu > 0.6) & (wu < 2.0) & (wv > 0.8) & (wv < 2.5) & (v < CAM_HEIGHT - 1.0)
            wshade = nz(np.floor(u / 2.6), np.floor(v / 3.2) + 7 * bidx, 1.0, 1)[:, None]
            c = colours * (0.75 + 0.5 * n1)
            c = np.where(window[:, None], np.array([0.15, 0.2, 0.3]) + 0.35 * wshade, c)
            light = 0.95 if k == FACADE else 0.7
            col[m] = c * light
        m = kind == BOX
        if m.any():
            b = obj[m]
            pb = p[m]
            u = np.where(axis[m] == 2, pb[:, 0], pb[:, 2])
            v = pb[:, 1]
            n1 = nz(u * 3 + 50 * b, v * 3, 0.8, 3)[:, None]
            c = self.box_col[b] * (0.7 + 0.5 * n1)
            rel = (v - self.box_lo[b, 1]) / (self.box_hi[b, 1] - self.box_lo[b, 1])
            c = np.where((rel < 0.35)[:, None], c * 0.6 + 0.25, c)  # windows band on top
            c = np.where((rel > 0.85)[:, None], 0.08 + 0.05 * n1, c)  # dark bottom (wheels)
            c = c * np.array([1.0, 0.85, 0.7])[axis[m]][:, None]
            col[m] = c
        return np.clip(col, 0, 1)
