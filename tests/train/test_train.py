"""Training: a short run lowers the loss and writes a loadable checkpoint; resume continues the steps."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "augment"))
from synth import SENSOR_HEIGHT, box_object, ring_scan

from chamelion_cli.augment.compose import ComposeConfig
from chamelion_cli.augment.run import augment_session
from chamelion_cli.cli import run
from chamelion_cli.model.checkpoint import load_checkpoint
from chamelion_cli.model.losses import LossConfig, change_loss
from chamelion_cli.model.network import build_input
from chamelion_cli.model.train import ExampleConfig, TrainConfig, TrainData, last_path, train
from chamelion_cli.types import Scan


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory) -> Path:
    """10 composed samples of the analytic scene (3 sensor positions)."""
    root = tmp_path_factory.mktemp("tiny")
    scan = ring_scan(n_az=450, rings=16)
    scans, maps = [], []
    for i, x in enumerate((0.0, 2.0, 4.0)):
        pose = np.eye(4)
        pose[:3, 3] = [x, 0.0, SENSOR_HEIGHT]
        scans.append(Scan(i, i, "lidar", scan, pose=pose))
        maps.append(scan + pose[:3, 3])
    objects = [box_object(i, (0.8 + 0.1 * (i % 3), 0.7, 1.0 + 0.1 * (i % 2))) for i in range(8)]
    augment_session(
        scans,
        np.concatenate(maps).astype(np.float32),
        objects,
        root / "set",
        samples=10,
        seed=5,
        config=ComposeConfig(pc_per_sample=(2, 3), nc_per_sample=(2, 3), max_range=9.0),
        ground=lambda p: p[:, 2] < -SENSOR_HEIGHT + 0.05,
    )
    return root / "set"


def _cfg(**kw) -> TrainConfig:
    ex = ExampleConfig(voxel=0.25, crop=7.0, crop_jitter=1.0)
    base = dict(
        epochs=3, lr=5e-3, seed=3, device="cpu", threads=1, widths=(4, 8, 16), val_fraction=0.2, example=ex
    )
    return TrainConfig(**{**base, **kw})


def _mean_loss(net, data: TrainData, cfg: TrainConfig) -> float:
    net.eval()
    ecfg = ExampleConfig(**{**cfg.example.__dict__, "augment": False})
    lc = LossConfig(alpha=cfg.alpha, class_weights=cfg.class_weights, tau_vox=ecfg.voxel, conf_samples=None)
    total = []
    with torch.no_grad():
        for k, pair in enumerate(data.train):
            ex = data.example(pair, ecfg, np.random.default_rng(k))
            inp = build_input(ex.scan_xyz, ex.map_xyz, ecfg.voxel)
            out = net(inp)
            total.append(
                float(
                    change_loss(out, inp, ex.scan_labels, ex.map_labels, ex.scan_dist, ex.map_dist, lc).total
                )
            )
    return float(np.mean(total))


def test_short_run_lowers_loss_and_writes_loadable_checkpoint(tiny_set, tmp_path):
    from chamelion_cli.model.network import ChangeNet, ChangeNetConfig

    cfg = _cfg()
    data = TrainData([tiny_set], cfg.val_fraction, cfg.seed)
    torch.manual_seed(cfg.seed)
    w = cfg.widths
    # The untrained network train() starts from (same seed, same config).
    init = ChangeNet(ChangeNetConfig(widths_down=w, widths_up=w[::-1], stem_width=w[0], voxel_size=0.25))
    before = _mean_loss(init, data, cfg)
    out = tmp_path / "m.pt"
    res = train([tiny_set], out, cfg)
    assert res.steps == 3 * len(data.train)
    net, meta = load_checkpoint(out)
    after = _mean_loss(net, data, cfg)
    assert after < 0.7 * before
    assert meta["config"]["voxel_size"] == 0.25 and meta["config"]["decoder_convs"] == [2, 2, 2]
    assert meta["training"]["data"]["train_samples"] == len(data.train)
    assert len(meta["training"]["history"]) >= 1
    assert set(meta["training"]["best"]) >= {"iou_pc", "pr", "rr", "f1"}
    assert last_path(out).is_file()


def test_resume_continues_step_count(tiny_set, tmp_path):
    out = tmp_path / "m.pt"
    n_train = len(TrainData([tiny_set], 0.2, 3).train)
    first = train([tiny_set], out, _cfg(epochs=2, max_steps=n_train + 3))
    assert first.steps == n_train + 3  # stopped inside the second epoch
    state = torch.load(last_path(out), weights_only=True)
    assert state["step"] == n_train + 3 and state["epoch"] == 1
    second = train([tiny_set], out, _cfg(epochs=2), resume=True)
    assert second.steps == 2 * n_train  # finished the second epoch, not restarted
    hist = load_checkpoint(out)[1]["training"]["history"]
    assert [h["epoch"] for h in hist] == [0, 1]


def test_train_cli(tiny_set, tmp_path, capsys):
    out = tmp_path / "cli.pt"
    args = ["train", str(tiny_set), "-o", str(out), "--epochs", "1", "--voxel", "0.2", "--crop", "8",
            "--widths", "4,8", "--decoder-convs", "1,2", "--threads", "1", "--device", "cpu"]  # fmt: skip
    assert run(args) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["config"]["widths_down"] == [4, 8] and meta["config"]["decoder_convs"] == [1, 2]
    bad = [("1" if a == "1,2" else a) for a in args] + ["--force"]  # one value for two stages
    assert run(bad) == 2
    assert "--decoder-convs needs 2 values" in capsys.readouterr().err
    # An existing model is not overwritten without --force; a bad directory is a one-line error.
    assert run(args) == 2
    assert "exists" in capsys.readouterr().err
    assert run(["train", str(tmp_path / "nope"), "-o", str(tmp_path / "x.pt")]) == 2
    assert "not a training directory" in capsys.readouterr().err
