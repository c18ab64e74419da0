"""CamLessModel: depth net, pose net and camera net, wired for self-supervised training."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from camless_wild import geometry
from camless_wild.losses import LossOptions, LossOutput, total_loss
from camless_wild.networks.camera_net import CameraNet, initial_intrinsics
from camless_wild.networks.depth_decoder import DepthDecoder
from camless_wild.networks.encoders import ResnetEncoder
from camless_wild.networks.matmul_conv import set_matmul
from camless_wild.networks.pose_decoder import PoseDecoder
from camless_wild.options import KERNELS, ModelOptions

SOURCE_OFFSETS = (-1, 1)


def _full_precision(t: torch.Tensor) -> torch.Tensor:
    """An autocast output (float16, bfloat16) as float32; float32 and float64 as they are."""
    return t.float() if t.dtype in (torch.float16, torch.bfloat16) else t


class DepthNet(nn.Module):
    """image [B,3,H,W] in [0,1] -> {"disp": 4 x [B,1,H/2^s,W/2^s], "uncertainty": same or None}."""

    def __init__(self, encoder: str, pretrained: str, upsample: str, uncertainty: bool, init_disp: float | None = None):
        super().__init__()
        self.encoder = ResnetEncoder(encoder, pretrained, num_input_images=1)
        self.decoder = DepthDecoder(
            self.encoder.num_ch_enc, upsample=upsample, uncertainty=uncertainty, init_disp=init_disp
        )

    def forward(self, image: torch.Tensor) -> dict[str, list[torch.Tensor] | None]:
        return self.decoder(self.encoder(image))


class PoseCameraNet(nn.Module):
    """pair [B,6,H,W] (earlier frame first) -> (axis-angle [B,3], translation [B,3], normalised K [B,4]), as read.

    pose_reading "focal" (docs/method.md 2b): the decoder's pitch and yaw and its lateral translation are in units of the
    current focal length relative to the initial one (omega_x = rho_x fy0/fy, omega_y = rho_y fx0/fx, t_x = tau_x fx0/fx,
    t_y = tau_y fy0/fy), so a change of focal leaves the first-order image motion unchanged. "plain" reads them as output.
    pixel_aspect (float or [B]): fy_px / fx_px of a square-pixel scene in the input (the training resize's stretch).
    """

    def __init__(
        self,
        encoder: str,
        pretrained: str,
        camera: str = "square",
        principal_point: str = "centre",
        pose_reading: str = "plain",
    ):
        super().__init__()
        self.encoder = ResnetEncoder(encoder, pretrained, num_input_images=2)
        ch = self.encoder.num_ch_enc[-1]
        self.pose = PoseDecoder(ch)
        self.camera = CameraNet(ch, camera, principal_point)
        self.pose_reading = pose_reading
        self.freeze_camera = False  # set during --camera-warmup: K stays what the camera net gives, no gradient

    def forward(
        self, pair: torch.Tensor, pixel_aspect: float | torch.Tensor = 1.0
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        feat = self.encoder(pair)[-1]
        with torch.autocast(pair.device.type, enabled=False):  # the heads are tiny: pose and K in float32 under --amp
            return self._heads(_full_precision(feat), pixel_aspect * pair.shape[-1] / pair.shape[-2])

    def _heads(
        self, feat: torch.Tensor, ratio: float | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        axisangle, translation = self.pose(feat)
        k = self.camera(feat, ratio)
        if self.freeze_camera:
            k = k.detach()
        if self.pose_reading == "focal":
            f0 = initial_intrinsics(self.camera.camera, ratio)
            sx = f0[0] / k[:, 0]
            sy = torch.as_tensor(f0[1], dtype=k.dtype, device=k.device) / k[:, 1]
            one = torch.ones_like(sx)
            axisangle = axisangle * torch.stack([sy, sx, one], 1)
            translation = translation * torch.stack([sx, sy, one], 1)
        return axisangle, translation, k


class CamLessModel(nn.Module):
    """The one call the trainer makes.

    batch: "color_aug" {-1,0,1: [B,3,H,W]} (network input), "color" {same, un-augmented, used for warping};
    optional "K_norm" [B,4] (K from the data: --camera video or given), "T" {-1,1: [B,4,4]} target->source (pose given), "depth" [B,1,H,W]
    (depth given) and "pixel_aspect" [B] (the resize's stretch of square pixels; 1 if absent).
    Returns "disp"/"uncertainty" (4 scales, decoder sizes, finest first), "depth" (4 scales at input size),
    "warped" (4 scales of {offset: [B,3,H,W]}), "axisangle"/"translation"/"T" per offset, "K_norm" [B,4],
    "K" [B,3,3] at input size and "K_pairs" {offset: [B,4]}.
    With depth given the depth net is not run ("disp" is the true depth's, "uncertainty" None); with pose and K both
    given the pose-camera net is not run ("axisangle", "translation", "K_pairs" empty).
    """

    def __init__(self, options: ModelOptions = ModelOptions()):
        super().__init__()
        options.validate()
        self.options = options
        init_depth = options.init_depth
        if init_depth is None and options.pose == "given":
            init_depth = (
                10.0  # with the true pose a sigmoid(0) start (~0.2 m) puts every point behind the cameras' motion
            )
        init_disp = None
        if init_depth is not None:
            init_disp = float(geometry.depth_to_disp(torch.tensor(init_depth), options.min_depth, options.max_depth))
        self.depth = DepthNet(options.encoder, options.pretrained, options.upsample, options.uncertainty, init_disp)
        self.pose_camera = PoseCameraNet(
            options.pose_encoder,
            options.pretrained,
            options.camera_model,
            options.principal_point,
            options.pose_reading,
        )

        self.kernels = "fast"

    @property
    def kernels(self) -> str:
        """fast: the optimised loss kernels, the decoder's dense gradient and the small convolutions as matrix products
        (networks/matmul_conv.py); reference: the plain formulas and oneDNN's convolutions."""
        return self._kernels

    @kernels.setter
    def kernels(self, value: str) -> None:
        if value not in KERNELS:
            raise ValueError(f"kernels must be one of {', '.join(KERNELS)}, not {value}")
        self._kernels = value
        self.depth.decoder.dense_grad = value == "fast"
        set_matmul(self, value == "fast")

    @property
    def freeze_camera(self) -> bool:
        return self.pose_camera.freeze_camera

    @freeze_camera.setter
    def freeze_camera(self, value: bool) -> None:
        self.pose_camera.freeze_camera = bool(value)

    def predict_pose(
        self, color_aug: dict[int, torch.Tensor], pixel_aspect: float | torch.Tensor = 1.0
    ) -> dict[str, dict[int, torch.Tensor]]:
        """Pairs in temporal order ([I_-1, I_t], [I_t, I_+1]); the earlier pair's transform is inverted."""
        out: dict[str, dict[int, torch.Tensor]] = {"axisangle": {}, "translation": {}, "T": {}, "K_pairs": {}}
        for k in SOURCE_OFFSETS:
            if k not in color_aug:
                continue
            pair = [color_aug[k], color_aug[0]] if k < 0 else [color_aug[0], color_aug[k]]
            aa, tr, kn = self.pose_camera(torch.cat(pair, 1), pixel_aspect)
            out["axisangle"][k] = aa
            out["translation"][k] = tr
            # T_{t->s}: maps points in the target camera (frame 0) into the source camera k (monodepth2's convention). The
            # net reads a pair in temporal order, so its output is T_{earlier->later}: the -1 pair's is inverted.
            with torch.autocast(aa.device.type, enabled=False):
                out["T"][k] = geometry.transformation_from_parameters(aa, tr, invert=k < 0)
            out["K_pairs"][k] = kn
        return out

    def forward(self, batch: dict) -> dict:
        color_aug, color = batch["color_aug"], batch["color"]
        # a net whose every output is given is not run: its parameters would get no gradient from the photometric loss
        if self.options.depth == "given":
            out: dict = {"disp": self._given_disparity(batch), "uncertainty": None}
        else:
            out = dict(self.depth(color_aug[0]))
        if self.options.pose == "given" and self.options.k_from_data:
            out.update({"axisangle": {}, "translation": {}, "T": {}, "K_pairs": {}})
        else:
            out.update(self.predict_pose(color_aug, batch.get("pixel_aspect", 1.0)))
        # the networks may run under autocast (--amp); the geometry may not: bfloat16 holds a pixel coordinate of 640 to
        # +-2 px, float16 to +-0.25 px. The depth net's outputs are cast up and the warp runs in float32.
        with torch.autocast(color[0].device.type, enabled=False):
            for key in ("disp", "uncertainty"):
                if out[key] is not None:
                    out[key] = [_full_precision(t) for t in out[key]]
            return self._warp(batch, out)

    @torch.no_grad()
    def _given_disparity(self, batch: dict) -> list[torch.Tensor]:
        """--depth given: the decoder's 4 disparity scales made from the true depth (what the smoothness term and the logged
        images see; constant, so they train nothing)."""
        depth = self._clamped_depth(batch["depth"])
        h, w = depth.shape[-2:]
        disp = geometry.depth_to_disp(depth, self.options.min_depth, self.options.max_depth)
        return [disp if s == 0 else F.interpolate(disp, size=(h >> s, w >> s), mode="area") for s in range(4)]

    def _clamped_depth(self, gt: torch.Tensor) -> torch.Tensor:
        """Given depth with holes (0) at the far limit and the rest inside the model's depth range."""
        return torch.where(
            gt > 0,
            gt.clamp(self.options.min_depth, self.options.max_depth),
            torch.full_like(gt, self.options.max_depth),
        )

    def _warp(self, batch: dict, out: dict) -> dict:
        color = batch["color"]
        target = color[0]
        b, _, h, w = target.shape
        sources = [k for k in SOURCE_OFFSETS if k in color]
        if self.options.pose == "given":
            out["T"] = {k: batch["T"][k] for k in sources}
        if self.options.k_from_data:
            k_norm = batch["K_norm"]
            out["K_norm"] = k_norm
            k_per = {k: k_norm for k in sources}
        elif self.options.per_pair_intrinsics:
            k_per = out["K_pairs"]
            out["K_norm"] = torch.stack([k_per[k] for k in sources]).mean(0)
        else:
            k_norm = torch.stack([out["K_pairs"][k] for k in sources]).mean(0)
            out["K_norm"] = k_norm
            k_per = {k: k_norm for k in sources}
        out["K"] = geometry.intrinsics_matrix(out["K_norm"], h, w)
        Ks = {k: geometry.intrinsics_matrix(k_per[k], h, w) for k in sources}
        inv_Ks = {k: geometry.inverse_intrinsics_matrix(k_per[k], h, w) for k in sources}
        reproj = {k: geometry.Reprojection(Ks[k], out["T"][k], inv_Ks[k], h, w) for k in sources}
        out["depth"], out["warped"] = [], []
        given_depth = None
        if self.options.depth == "given":
            given_depth = self._clamped_depth(batch["depth"])
        for disp in out["disp"]:
            if given_depth is not None:
                depth = given_depth
            else:
                d = (
                    disp
                    if disp.shape[-2:] == (h, w)
                    else F.interpolate(disp, size=(h, w), mode="bilinear", align_corners=False)
                )
                depth = geometry.disp_to_depth(d, self.options.min_depth, self.options.max_depth)
            out["depth"].append(depth)
            out["warped"].append({k: reproj[k].warp(color[k], depth, self.options.align_corners) for k in sources})
        return out

    def loss(
        self, batch: dict, outputs: dict, options: LossOptions | None = None, generator: torch.Generator | None = None
    ) -> LossOutput:
        """The multi-scale self-supervised loss on the un-augmented frames."""
        opts = options or LossOptions()
        # float32 under --amp too, as the warp: SSIM's variances (E[x^2] - mu^2) cancel
        with torch.autocast(batch["color"][0].device.type, enabled=False):
            return self._loss(batch, outputs, opts, generator)

    def _loss(self, batch: dict, outputs: dict, opts: LossOptions, generator: torch.Generator | None) -> LossOutput:
        color = batch["color"]
        sources = {k: color[k] for k in SOURCE_OFFSETS if k in color}
        uncert = outputs["uncertainty"] if outputs["uncertainty"] is not None else [None] * len(outputs["disp"])
        return total_loss(
            color[0],
            sources,
            outputs["warped"],
            outputs["disp"],
            uncert,
            opts,
            generator,
            kernels=self.kernels,
            valid=batch.get("valid"),
        )
