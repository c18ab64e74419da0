"""The training loop: mixed shard data, the CamLess model and losses, exact resume, logging, DDP."""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import torch

from camless_wild import run_folder
from camless_wild.camera import video_cameras
from camless_wild.config import TrainConfig
from camless_wild.cpu_memory import keep_freed_memory
from camless_wild.data.datasets import (
    MixSampler,
    TripletDataset,
    check_given,
)
from camless_wild.device import autocast_dtype
from camless_wild.errors import CamlessError, ConfigError, DataError, WeightsError
from camless_wild.eval.protocols import depth_on_datasets
from camless_wild.inference import LoadedModel
from camless_wild.losses import LossOutput
from camless_wild.model_card import write_model_card
from camless_wild.train import checkpoint as ckpt
from camless_wild.train import distributed
from camless_wild.train.builders import build_model, build_optimizer, ddp
from camless_wild.train.data_feed import load_datasets, to_device, train_loader
from camless_wild.train.focal_refinement import FocalRefinement
from camless_wild.train.run_log import RunLog

SEED_STRIDE = 7919  # a prime: the per-step generator seed (seed * SEED_STRIDE + step) never repeats across seeds < 7919 steps apart


def model_changes(saved: TrainConfig, cfg: TrainConfig) -> list[str]:
    """What a resume may not change: config.model (but `pretrained`, which only chose the initial weights) and the size."""
    out = [
        f"model.{f.name} {getattr(saved.model, f.name)!r} -> {getattr(cfg.model, f.name)!r}"
        for f in fields(cfg.model)
        if f.name != "pretrained" and getattr(saved.model, f.name) != getattr(cfg.model, f.name)
    ]
    out += [
        f"{k} {getattr(saved, k)!r} -> {getattr(cfg, k)!r}"
        for k in ("width", "height", "refine_focal")
        if getattr(saved, k) != getattr(cfg, k)
    ]
    return out


@dataclass
class StepResult:
    """One optimizer step: the loss (None when it was not finite and the step was skipped), the model outputs and the loss
    terms (None when skipped)."""

    loss: float | None
    outputs: dict
    terms: LossOutput | None


class Trainer:
    def __init__(
        self,
        cfg: TrainConfig,
        run: Path,
        resume: bool = False,
        device: str | None = None,
        on_event: Callable[[str, dict], None] | None = None,
    ):
        self.info = distributed.setup(device)
        if self.info.device.type == "cpu":
            keep_freed_memory()
        self.run = Path(run)
        self.on_event = on_event or (lambda kind, d: None)
        cfg.validate()
        self.cfg = cfg = cfg.with_absolute_data()  # config.json: a run that travels (resumed, reused, from any folder)
        self.resume_from = self._run_to_resume(resume)
        self._open_data()
        self._seed()
        self.model = build_model(cfg.model, self.info.device, cfg.kernels)
        self.forward = ddp(self.model, cfg, self.info) if self.info.world > 1 else self.model  # what runs a batch
        self.refinement = None  # --refine-focal: one learned scale of each video's focal length
        if cfg.refine_focal:
            self.refinement = FocalRefinement(len(self.cameras.videos)).to(self.info.device)
        self.optimizer = build_optimizer(self.model, cfg, self.info.device, self.refinement)
        self.scheduler = torch.optim.lr_scheduler.StepLR(
            self.optimizer, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma
        )
        self.amp_dtype = autocast_dtype(self.info.device) if cfg.amp else None
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype == torch.float16)
        self._sampling()
        self.step = 0
        self.nonfinite = 0
        self.nonfinite_run = 0
        self.stop_requested = False
        self.log = RunLog(self.run, self.info.main)
        if self.resume_from is not None:
            self._load(self.resume_from)
        self._write_run_config()
        if self.cameras is not None:
            self.on_event("cameras", self.cameras.summary())

    def _run_to_resume(self, resume: bool) -> Path | None:
        existing = run_folder.latest(self.run)
        if existing is not None and not resume:
            raise ConfigError(
                f"{self.run} already holds a training run (checkpoints/); pass --resume to continue it, "
                f"or choose another --out"
            )
        return existing if resume else None

    def _open_data(self) -> None:
        """The mixed training datasets, the K of every video (--camera video | given), the validation datasets."""
        cfg = self.cfg
        self.datasets, self.weights = load_datasets(cfg.data, cfg.mix)
        check_given(self.datasets, cfg.model)
        self.cameras = (
            None  # --camera video | given: the K of every video (video_cameras.py), saved as RUN/cameras.json
        )
        if cfg.model.k_from_data:
            self.cameras = video_cameras.assign(
                [v for d in self.datasets for v in d.camera_inputs()], cfg.model.camera, cfg.focal, cfg.model.lens
            )
            for d in self.datasets:
                d.use_cameras(self.cameras)
        self.val_datasets = load_datasets(cfg.val_data, None, "--val")[0] if cfg.val_data else []

    def _seed(self) -> None:
        torch.manual_seed(self.cfg.seed)
        if self.cfg.deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        elif self.info.device.type == "cuda":
            torch.backends.cudnn.benchmark = True  # the input size never changes: let cuDNN pick the fastest kernels

    def _sampling(self) -> None:
        """The triplet dataset, the epoch-deterministic sampler, the steps of an epoch and of the run."""
        cfg = self.cfg
        self.dataset = TripletDataset(self.datasets, cfg.width, cfg.height, augment_on=cfg.augment)
        self.sampler = MixSampler(
            [len(d) for d in self.datasets], self.weights, cfg.seed, cfg.epoch_length, self.info.rank, self.info.world
        )
        self.per_epoch = (self.sampler.epoch_length // self.info.world) // cfg.batch_size
        if self.per_epoch < 1:
            raise DataError(
                f"{self.sampler.epoch_length} training triplets cannot fill one batch of {cfg.batch_size} per process; "
                f"use a smaller --batch-size or more data"
            )
        self.total_steps = cfg.steps if cfg.steps is not None else cfg.epochs * self.per_epoch

    def _write_run_config(self) -> None:
        if not self.info.main:
            return
        self.run.mkdir(parents=True, exist_ok=True)
        config = self.cfg.to_dict()
        if self.cameras is not None:
            run_folder.save_cameras(self.run, self.run_cameras())
            config["cameras"] = self.cameras.summary()  # what the run found; TrainConfig.from_dict skips it
        run_folder.write_config(self.run, config)

    # --- checkpoints -------------------------------------------------------------------------
    def save(self) -> Path | None:
        if not self.info.main:
            return None
        state = ckpt.training_state(
            self.model,
            self.optimizer,
            self.scheduler,
            self.scaler,
            step=self.step,
            epoch=self.step // self.per_epoch,
            nonfinite=self.nonfinite,
            config=self.cfg.to_dict(),
        )
        if self.refinement is not None:
            state["focal_refinement"] = self.refinement.state_dict()
            run_folder.save_cameras(self.run, self.run_cameras())
        p = run_folder.save_checkpoint(run_folder.checkpoint_path(self.run, self.step), state)
        run_folder.prune(self.run, self.cfg.keep_checkpoints)
        self.on_event("checkpoint", {"path": str(p), "step": self.step})
        return p

    def _load(self, path: Path) -> None:
        try:
            ck = run_folder.load_checkpoint(path)
        except WeightsError:
            before = [p for p in run_folder.list_checkpoints(self.run) if p != path]
            then = f"delete it and rerun: --resume goes on from {before[-1].name}" if before else "start a new --out"
            raise WeightsError(f"--resume: checkpoint {path} cannot be read (damaged or cut short); {then}") from None
        changed = model_changes(TrainConfig.from_dict(ck.get("config", {}), f"checkpoint {path}"), self.cfg)
        if changed:
            raise ConfigError(
                f"--resume: {', '.join(changed)} differ from the run being resumed; keep them or start a new --out"
            )
        ckpt.restore_training_state(ck, path, self.model, self.optimizer, self.scheduler, self.scaler)
        if self.refinement is not None:
            self.refinement.load_state_dict(ck["focal_refinement"])
        self.step = int(ck["step"])
        self.nonfinite = int(ck.get("nonfinite", 0))
        self.log.truncate(self.step)

    def run_cameras(self) -> video_cameras.RunCameras | None:
        """The K of every video as trained so far (refined, with --refine-focal)."""
        if self.refinement is None:
            return self.cameras
        return self.cameras.refined(self.refinement.scales())

    # --- the loop -------------------------------------------------------------------------------
    def _handle_signal(self, signum, frame) -> None:
        self.stop_requested = True

    def train_step(self, batch: dict) -> StepResult:
        cfg = self.cfg
        gen = torch.Generator(device=self.info.device).manual_seed(
            cfg.seed * SEED_STRIDE + self.step
        )  # automask tie-breaks
        self.model.freeze_camera = self.step < cfg.camera_warmup
        if self.refinement is not None:
            frozen = self.step < cfg.refine_focal_warmup
            batch = {**batch, "K_norm": self.refinement(batch["K_norm"], batch["video"], frozen=frozen)}
        with torch.autocast(
            self.info.device.type, dtype=self.amp_dtype or torch.float32, enabled=self.amp_dtype is not None
        ):
            out = self.forward(batch)
            terms = self.model.loss(batch, out, cfg.loss, generator=gen)
        finite = distributed.all_true(bool(torch.isfinite(terms.total)), self.info)
        self.optimizer.zero_grad(set_to_none=True)
        if not finite:
            self.nonfinite += 1
            self.nonfinite_run += 1
            if self.nonfinite_run >= cfg.max_nonfinite:
                raise CamlessError(
                    f"training diverged: {self.nonfinite_run} non-finite losses in a row at step {self.step}; "
                    f"lower --lr, or try --no-amp; --resume restarts from the last checkpoint"
                )
            return StepResult(None, out, None)
        self.nonfinite_run = 0
        self.scaler.scale(terms.total).backward()
        if self.refinement is not None:
            distributed.average_gradient(self.refinement.log_scale, self.info)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        return StepResult(float(terms.total.detach()), out, terms)

    def _record(self, r: StepResult, epoch: int, images: int, seconds: float) -> dict:
        k = r.outputs["K_norm"].detach().float().mean(0).tolist()
        rec = {
            "step": self.step,
            "epoch": epoch,
            "loss": r.loss,
            "lr": self.optimizer.param_groups[0]["lr"],
            "images_per_s": images / max(seconds, 1e-9),
            "fx": k[0],
            "fy": k[1],
            "cx": k[2],
            "cy": k[3],
            "nonfinite_skipped": self.nonfinite,
        }
        for s, ps in enumerate(r.terms.per_scale):
            rec[f"loss/photometric_{s}"] = float(ps["photometric"])
            rec[f"loss/smoothness_{s}"] = float(ps["smoothness"])
            rec[f"automask_{s}"] = float(ps["automask_fraction"])
        if self.refinement is not None:
            scales = self.refinement.scales()
            rec["focal_scale_min"], rec["focal_scale_max"] = min(scales), max(scales)
        return rec

    def fit(self) -> dict:
        cfg = self.cfg
        config = cfg.to_dict()
        if self.cameras is not None:
            config["cameras"] = self.cameras.summary()
        self.log.open(self.step, config)
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        for s in old:
            signal.signal(s, self._handle_signal)
        last: dict = {}
        t_log, n_log = time.time(), 0
        self.on_event("start", {"step": self.step, "total": self.total_steps, "per_epoch": self.per_epoch})
        loader = train_loader(self.dataset, self.sampler, cfg, self.info.device)
        try:
            while self.step < self.total_steps and not self.stop_requested:
                epoch, b0 = divmod(self.step, self.per_epoch)
                self.sampler.set_epoch(epoch, b0 * cfg.batch_size)  # read when the loader starts its next pass
                for batch in loader:
                    batch = to_device(batch, self.info.device)
                    r = self.train_step(batch)
                    self.step += 1
                    n_log += cfg.batch_size * self.info.world
                    end_of_epoch = self.step % self.per_epoch == 0
                    if r.loss is not None and (
                        self.step % cfg.log_every == 0 or self.step == self.total_steps or end_of_epoch
                    ):
                        last = self._record(r, epoch, n_log, time.time() - t_log)
                        self.log.write(last)
                        t_log, n_log = time.time(), 0
                    if r.loss is not None and cfg.image_every and self.step % cfg.image_every == 0:
                        out = r.outputs
                        self.log.images(
                            self.step,
                            batch["color"][0][0],
                            out["disp"][0][0],
                            None if out["uncertainty"] is None else out["uncertainty"][0][0],
                        )
                    self.on_event("step", {"step": self.step, "loss": r.loss, "epoch": epoch})
                    if end_of_epoch:
                        self.scheduler.step()  # at the END of the epoch
                    if self._validation_due(end_of_epoch):
                        self._validate(epoch)
                    if end_of_epoch or self.step % cfg.save_every == 0:
                        self.save()
                    if self.step >= self.total_steps or self.stop_requested:
                        break
            validated = self.step % (cfg.val_every or self.per_epoch) == 0
            if not validated and not self.stop_requested:
                self._validate(self.step // self.per_epoch)
            if self.step % self.per_epoch != 0 or self.stop_requested:
                self.save()
            if last:
                self.log.hparams(cfg.to_dict(), {k: last[k] for k in ("step", "loss", "fx", "fy", "cx", "cy")})
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            self.log.close()
            distributed.barrier(self.info)
        if self.info.main:
            write_model_card(self.run)
        result = {
            "step": self.step,
            "total_steps": self.total_steps,
            "interrupted": self.stop_requested,
            "last": last,
            "nonfinite_skipped": self.nonfinite,
        }
        self.on_event("end", result)
        return result

    def _validation_due(self, end_of_epoch: bool) -> bool:
        """Every val_every steps, or at each epoch's end when val_every is None (the paper)."""
        if self.cfg.val_every is None:
            return end_of_epoch
        return self.step % self.cfg.val_every == 0

    def _validate(self, epoch: int) -> None:
        """Depth on every frame of the validation shards with ground truth, through the model as `eval shards` runs it."""
        if not self.info.main or not any(d.has_depth for d in self.val_datasets):
            return

        self.model.eval()
        try:
            m = depth_on_datasets(
                LoadedModel(self.model, self.cfg, self.run, self.step, self.info.device),
                self.val_datasets,
                cameras=self.run_cameras(),
            )
        finally:
            self.model.train()
        rec = {
            "step": self.step,
            "epoch": epoch,
            **{f"val/{k}": v for k, v in m.items() if isinstance(v, (int, float))},
        }
        self.log.write(rec)
        self.on_event("val", rec)
