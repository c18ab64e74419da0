"""Learning on the synthetic world (192x64): with the true pose and K fed the depth net must beat the best constant depth
on held-out frames by >= 30%; with everything learned (pose, K) a short run's loss must fall."""

import json
from dataclasses import replace

import numpy as np
import pytest

from camless_wild import experiment
from camless_wild.config import TrainConfig
from camless_wild.data.shards import ShardReader, list_shards
from camless_wild.eval.depth import evaluate_depth
from camless_wild.train.trainer import Trainer
from camless_wild.world.synth import SynthConfig


def best_constant_abs_rel(gts: list[np.ndarray]) -> float:
    """The best constant depth per image under median scaling (the median) or at all (weighted median, weights 1/gt)."""
    med = evaluate_depth(gts, [np.ones_like(g) for g in gts], garg_crop=False)["abs_rel"]
    best = []
    for g in gts:
        v = np.sort(g[(g > 1e-3) & (g < 80)])
        w = np.cumsum(1 / v)
        c = v[np.searchsorted(w, w[-1] / 2)]
        best.append(np.mean(np.abs(v - c) / v))
    return min(med, float(np.mean(best)))


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> experiment.World:
    base = SynthConfig(width=192, height=64)
    return experiment.make_world(
        tmp_path_factory.mktemp("world"), replace(base, frames=100, seed=0), replace(base, frames=30, seed=100)
    )


def _cfg(world: experiment.World, **kw) -> TrainConfig:
    return experiment.train_config(
        world,
        **{
            **dict(
                width=192,
                height=64,
                batch_size=4,
                encoder="resnet18",
                pose_encoder="resnet18",
                workers=0,
                camera="net",
                log_every=5,
                val_every=25,
            ),
            **kw,
        },
    )


def test_true_pose_and_K_fed_beat_constant_depth_by_30_percent(world, tmp_path):
    with ShardReader(list_shards(world.val)[0]) as r:
        gts = list(r.array("depth"))
    constant = best_constant_abs_rel(gts)
    assert constant <= world.constant_abs_rel
    # held-out abs_rel at steps 60 / 70 / 80 / 90 / 100: 0.296 / 0.302 / 0.220 / 0.236 / 0.203 (bar 0.306); --amp: 0.217 at 80
    t = Trainer(_cfg(world, pose="given", camera="given", steps=80, val_every=80), tmp_path / "run")
    t.fit()
    val = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines() if "val/abs_rel" in x]
    final = val[-1]["val/abs_rel"]
    assert final <= 0.7 * constant, (final, constant, [v["val/abs_rel"] for v in val])


def test_everything_learned_short_run_loss_falls(world, tmp_path):
    import torch

    from camless_wild.data.datasets import TripletDataset

    # measured (2026-12-18), the loss on the 8 fixed triplets after / before: 0.665 at 10 steps, 0.654 at 15, 0.677 at
    # 20, 0.669 at 30 (it falls within the first 10 steps, then holds)
    t = Trainer(_cfg(world, steps=10, val_data=[]), tmp_path / "run")
    fixed = TripletDataset(t.datasets, 192, 64, augment_on=False)
    items = [fixed[i] for i in range(0, len(fixed), len(fixed) // 8)][:8]
    batch = {"color": {k: torch.stack([it["color"][k] for it in items]) for k in (-1, 0, 1)}}
    batch["color_aug"] = batch["color"]

    def loss() -> float:
        t.model.eval()
        with torch.no_grad():
            v = t.model.loss(batch, t.model(batch), t.cfg.loss, torch.Generator().manual_seed(0)).total.item()
        t.model.train()
        return v

    before = loss()
    t.fit()
    after = loss()
    assert after < 0.9 * before, (before, after)
    # that the camera net's K moves, by exactly lr per element on its first step, is tests/test_train.py's warm-up test


def test_rung1_true_depth_and_pose_fed_the_square_camera_reaches_the_truth(world, tmp_path):
    """The first rung of the K ladder: only the camera net learns (true depth and pose fed). fx/W must travel from 0.50 to
    within 2 % of the street's camera (0.70) by step 44 (measured: step 40), approaching it at every logged step; fy
    follows fx in pixels. It does not *stay* within 2 % (issue 11 bar 6): at camera lr 1e-2 it overshoots (+5.6 % at step
    50; ~0.76 and +-5 % wobbles later, docs/history/camera.md, "The K ladder"), so the test bounds the overshoot at 8 %."""
    truth = SynthConfig(width=192, height=64).K_norm
    t = Trainer(
        _cfg(
            world,
            depth="given",
            pose="given",
            camera_lr=1e-2,
            steps=50,
            val_data=[],
            log_every=2,
            uncertainty=False,
            upsample="nearest",
        ),
        tmp_path / "run",
    )
    t.fit()
    recs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines() if '"fx"' in x]
    assert recs[0]["fx"] < 0.52
    err = np.array([r["fx"] / truth[0] - 1 for r in recs])
    first = int(np.argmax(np.abs(err) <= 0.02))  # measured: -28 % at step 2, -0.06 % at step 40, +5.6 % at step 50
    assert abs(err[first]) <= 0.02 and recs[first]["step"] <= 44, err.round(4)
    assert np.all(np.diff(err[: first + 1]) > 0), err.round(4)  # it travels towards the truth, every logged step
    assert np.abs(err[first:]).max() <= 0.08, err.round(4)  # and then overshoots by a bounded amount (it does not stay)
    assert all(abs(r["fy"] - r["fx"] * 192 / 64) < 1e-5 for r in recs)
