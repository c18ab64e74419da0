"""Camera geometry: disparity <-> depth, back-projection, projection, SE(3) and intrinsics.

Pixel convention, the one used everywhere (warp, renderer, KITTI calibration, resize, crop, flip):
pixel (row v, column u) has its centre at integer coordinates (u, v), u in 0..W-1, v in 0..H-1, and
K is expressed in those coordinates. Normalised intrinsics are (fx/W, fy/H, cx/W, cy/H) of an image
of that size. Under this convention a resize by s (OpenCV's half-pixel alignment) maps u -> s(u + 1/2) - 1/2,
so cx moves to s(cx + 1/2) - 1/2 (`adjust_intrinsics`), and a horizontal flip maps u -> W - 1 - u, so cx
moves to W - 1 - cx (`flip_intrinsics`); tested against rendered images and the warp. Converting pixel
coordinates to grid_sample's [-1, 1] range depends on `align_corners`; both conversions sample exactly
the same image point, so warping results do not depend on the flag as long as the same flag is passed.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from camless_wild.options import MAX_DEPTH, MIN_DEPTH


def disp_to_depth(disp: torch.Tensor, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH) -> torch.Tensor:
    """Sigmoid disparity sigma in [0,1] -> depth D = 1/(a*sigma + b), b = 1/max_depth, a = 1/min_depth - b."""
    b = 1.0 / max_depth
    a = 1.0 / min_depth - b
    return 1.0 / (a * disp + b)


def depth_to_disp(depth: torch.Tensor, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH) -> torch.Tensor:
    """Inverse of `disp_to_depth`: sigma = (1/D - b)/a."""
    b = 1.0 / max_depth
    a = 1.0 / min_depth - b
    return (1.0 / depth - b) / a


def pixel_grid(height: int, width: int, device=None, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Homogeneous pixel coordinates [3, H*W]: rows u, v, 1 with pixel centres at integers."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(height * width, device=device, dtype=dtype)])


def backproject(depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """depth [B,1,H,W], inv_K [B,3,3] -> camera points [B,3,H*W] = D * K^-1 p."""
    b, _, h, w = depth.shape
    pix = pixel_grid(h, w, device=depth.device, dtype=depth.dtype)
    rays = inv_K[:, :3, :3] @ pix.unsqueeze(0)
    return rays * depth.reshape(b, 1, h * w)


def project(
    points: torch.Tensor, K: torch.Tensor, T: torch.Tensor, eps: float = 1e-7
) -> tuple[torch.Tensor, torch.Tensor]:
    """points [B,3,N] in the target camera, K [B,3,3], T [B,4,4] target->source.

    Returns pixel coordinates [B,2,N] in the source image and the source-camera depth [B,1,N].
    """
    cam = T[:, :3, :3] @ points + T[:, :3, 3:4]
    z = cam[:, 2:3]
    pix = K[:, :3, :3] @ cam
    uv = pix[:, :2] / (pix[:, 2:3] + eps)
    return uv, z


def pixels_to_grid(uv: torch.Tensor, height: int, width: int, align_corners: bool) -> torch.Tensor:
    """Pixel coordinates [B,2,H*W] -> grid_sample grid [B,H,W,2] for the given align_corners."""
    b = uv.shape[0]
    u, v = uv[:, 0], uv[:, 1]
    if align_corners:
        gu = 2.0 * u / (width - 1) - 1.0
        gv = 2.0 * v / (height - 1) - 1.0
    else:
        gu = (2.0 * u + 1.0) / width - 1.0
        gv = (2.0 * v + 1.0) / height - 1.0
    return torch.stack([gu, gv], dim=-1).reshape(b, height, width, 2)


def warp(
    source: torch.Tensor,
    depth: torch.Tensor,
    T: torch.Tensor,
    K: torch.Tensor,
    inv_K: torch.Tensor | None = None,
    align_corners: bool = True,
) -> torch.Tensor:
    """Synthesise the target view from `source` [B,C,H,W] given target depth [B,1,H,W], T target->source [B,4,4], K [B,3,3].

    p_s ~ K T D_t(p_t) K^-1 p_t, bilinear sampling with border padding. Several depths of one source: `Reprojection`.
    """
    _, _, h, w = depth.shape
    if inv_K is None:
        inv_K = torch.linalg.inv(K[:, :3, :3])
    return Reprojection(K, T, inv_K, h, w).warp(source, depth, align_corners)


class Reprojection:
    """The depth-independent part of a warp for one source, computed once and used at every scale.

    K (R D K^-1 p + t) = D (K R K^-1 p) + K t (as `project(backproject(...))`): the rays H p with H = K R K^-1
    [B,3,H*W] and K t [B,3,1] do not depend on depth, so the four scales' warps of a source share them.
    """

    def __init__(self, K: torch.Tensor, T: torch.Tensor, inv_K: torch.Tensor, height: int, width: int):
        pix = pixel_grid(height, width, device=K.device, dtype=K.dtype)
        H = K[:, :3, :3] @ T[:, :3, :3] @ inv_K[:, :3, :3]
        self.rays = H @ pix.unsqueeze(0)
        self.kt = K[:, :3, :3] @ T[:, :3, 3:4]
        self.height, self.width = height, width

    def warp(
        self, source: torch.Tensor, depth: torch.Tensor, align_corners: bool = True, eps: float = 1e-7
    ) -> torch.Tensor:
        """source [B,C,H,W] sampled at the source pixels of the target depth [B,1,H,W] (bilinear, border padding)."""
        b = depth.shape[0]
        pix = torch.addcmul(self.kt, self.rays, depth.reshape(b, 1, -1))
        uv = pix[:, :2] / (pix[:, 2:3] + eps)
        grid = pixels_to_grid(uv, self.height, self.width, align_corners)
        return F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=align_corners)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrices."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def axis_angle_to_matrix(vec: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle [..., 3] -> rotation [..., 3, 3]; exact at angle 0 (Taylor terms)."""
    theta2 = (vec * vec).sum(-1, keepdim=True).unsqueeze(-1)
    theta = torch.sqrt(theta2.clamp_min(1e-24))
    small = theta2 < 1e-8
    # sin(t)/t and (1 - cos t)/t^2 with series near zero
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2.clamp_min(1e-24))
    K = _skew(vec)
    eye = torch.eye(3, dtype=vec.dtype, device=vec.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation [..., 3, 3] -> axis-angle [..., 3] (angle in [0, pi])."""
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    theta = torch.acos(cos)
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sin(theta)
    small = theta < 1e-4
    scale = torch.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * sin.clamp_min(1e-12)))
    out = w * scale.unsqueeze(-1)
    near_pi = theta > torch.pi - 1e-3
    if near_pi.any():
        # axis from the symmetric part: R = 2 a a^T - I at angle pi
        S = (R + torch.eye(3, dtype=R.dtype, device=R.device)) / 2.0
        diag = S.diagonal(dim1=-2, dim2=-1).clamp_min(0.0)
        idx = diag.argmax(-1, keepdim=True)
        col = torch.gather(S, -1, idx.unsqueeze(-2).expand(*S.shape[:-1], 1)).squeeze(-1)
        axis = col / torch.sqrt(torch.gather(diag, -1, idx)).clamp_min(1e-12)
        axis = axis * torch.sign((axis * w).sum(-1, keepdim=True) + 1e-12)
        out = torch.where(near_pi.unsqueeze(-1), axis * theta.unsqueeze(-1), out)
    return out


def transformation_from_parameters(
    axisangle: torch.Tensor, translation: torch.Tensor, invert: bool = False
) -> torch.Tensor:
    """(axis-angle [B,3], translation [B,3]) -> 4x4 [B,4,4] mapping x to R x + t; `invert` gives R^T (x - t)."""
    R = axis_angle_to_matrix(axisangle)
    t = translation.unsqueeze(-1)
    if invert:
        R = R.transpose(-1, -2)
        t = -R @ t
    M = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype, device=R.device)
    M[..., :3, :3] = R
    M[..., :3, 3:] = t
    M[..., 3, 3] = 1.0
    return M


def invert_transformation(T: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of rigid transforms [..., 4, 4]."""
    R = T[..., :3, :3].transpose(-1, -2)
    t = -R @ T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3:] = t
    out[..., 3, 3] = 1.0
    return out


def intrinsics_matrix(norm: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Normalised (fx/W, fy/H, cx/W, cy/H) [B,4] -> K [B,3,3] at an image of size H x W."""
    fx, fy, cx, cy = norm.unbind(-1)
    z = torch.zeros_like(fx)
    o = torch.ones_like(fx)
    return torch.stack([fx * width, z, cx * width, z, fy * height, cy * height, z, z, o], -1).reshape(
        *norm.shape[:-1], 3, 3
    )


def inverse_intrinsics_matrix(norm: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Closed-form K^-1 [B,3,3] = [[1/fx, 0, -cx/fx], [0, 1/fy, -cy/fy], [0, 0, 1]] in pixels of H x W."""
    fx, fy, cx, cy = (norm * torch.tensor([width, height, width, height], dtype=norm.dtype, device=norm.device)).unbind(
        -1
    )
    z = torch.zeros_like(fx)
    o = torch.ones_like(fx)
    return torch.stack([1 / fx, z, -cx / fx, z, 1 / fy, -cy / fy, z, z, o], -1).reshape(*norm.shape[:-1], 3, 3)


def adjust_intrinsics(
    norm: tuple[float, float, float, float],
    src_size: tuple[int, int],
    scale: float | tuple[float, float],
    crop: tuple[int, int, int, int],
) -> tuple[float, float, float, float]:
    """Normalised intrinsics of an image of src_size (W, H) after resizing by `scale` ((sx, sy) or one
    factor) and cropping (x0, y0, w, h) in resized pixels -> normalised intrinsics of the crop.

    Pixel centres at integers (the module's convention): a resize maps u -> s(u + 1/2) - 1/2, as OpenCV's
    INTER_AREA / INTER_LINEAR and swscale do, so the principal point moves with the image content.
    """
    w0, h0 = src_size
    sx, sy = (scale, scale) if isinstance(scale, (int, float)) else scale
    fx, fy, cx, cy = norm[0] * w0, norm[1] * h0, norm[2] * w0, norm[3] * h0
    x0, y0, w, h = crop
    return (fx * sx / w, fy * sy / h, (sx * (cx + 0.5) - 0.5 - x0) / w, (sy * (cy + 0.5) - 0.5 - y0) / h)


def flip_intrinsics(norm, width: int):
    """Normalised intrinsics of an image of `width` columns after a horizontal flip: u -> W - 1 - u, so cx -> W - 1 - cx.

    norm: a [..., 4] tensor or a 4-tuple; returns the same kind.
    """
    if isinstance(norm, torch.Tensor):
        out = norm.clone()
        out[..., 2] = 1.0 - norm[..., 2] - 1.0 / width
        return out
    fx, fy, cx, cy = norm
    return (fx, fy, 1.0 - cx - 1.0 / width, cy)
