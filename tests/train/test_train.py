"""Training: a short run lowers the loss and writes a loadable checkpoint; resume continues the steps."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from chamelion_cli.augment.compose import ComposeConfig
from chamelion_cli.augment.dataset import TrainingSet
from chamelion_cli.augment.pipeline import augment_session
from chamelion_cli.cli import run
from chamelion_cli.errors import InputError
from chamelion_cli.geometry.neighbors import NearestNeighbors
from chamelion_cli.model.checkpoint import load_checkpoint
from chamelion_cli.model.examples import ExampleConfig, TrainData, carve_footprints
from chamelion_cli.model.losses import LossConfig, change_loss
from chamelion_cli.model.network import build_input
from chamelion_cli.model.train_state import last_path
from chamelion_cli.model.trainer import TrainConfig, train
from chamelion_cli.types import Scan
from worlds import RING_SENSOR_HEIGHT as SENSOR_HEIGHT
from worlds import box_object, ring_scan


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


@pytest.mark.slow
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


@pytest.mark.slow
def test_select_last_keeps_the_final_weights(tiny_set, tmp_path):
    out = tmp_path / "last.pt"
    train([tiny_set], out, _cfg(epochs=2, select="last"))
    net, meta = load_checkpoint(out)
    final = torch.load(last_path(out), weights_only=True)["model"]
    for k, v in net.state_dict().items():
        torch.testing.assert_close(v, final[k], rtol=0, atol=0)
    assert meta["training"]["best"]["epoch"] == 1  # the second (last) epoch, whatever its score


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
            "--widths", "4,8", "--decoder-convs", "1,2", "--threads", "1", "--device", "cpu",
            "--map-holdout", "1", "--select", "last"]  # fmt: skip
    assert run(args) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["config"]["widths_down"] == [4, 8] and meta["config"]["decoder_convs"] == [1, 2]
    assert meta["training"]["config"]["example"]["map_holdout"] == 1
    assert meta["training"]["config"]["select"] == "last"
    bad = [("1" if a == "1,2" else a) for a in args] + ["--force"]  # one value for two stages
    assert run(bad) == 2
    assert "--decoder-convs needs 2 values" in capsys.readouterr().err
    # An existing model is not overwritten without --force; a bad directory is a one-line error.
    assert run(args) == 2
    assert "exists" in capsys.readouterr().err
    assert run(["train", str(tmp_path / "nope"), "-o", str(tmp_path / "x.pt")]) == 2
    assert "not a training directory" in capsys.readouterr().err


@pytest.mark.slow
def test_init_starts_from_given_weights_and_refuses_other_architectures(tiny_set, tmp_path):
    first = tmp_path / "a.pt"
    train([tiny_set], first, _cfg(epochs=1))
    # lr 0: the weights can only be the init model's (batch-norm running statistics still move).
    second = tmp_path / "b.pt"
    train([tiny_set], second, _cfg(epochs=1, lr=0.0, weight_decay=0.0, init=str(first)))
    a, b = load_checkpoint(first)[0], load_checkpoint(second)[0]
    for (name, pa), (_, pb) in zip(a.named_parameters(), b.named_parameters(), strict=True):
        assert torch.equal(pa, pb), name
    fresh = tmp_path / "c.pt"
    train([tiny_set], fresh, _cfg(epochs=1, lr=0.0, weight_decay=0.0, seed=11))
    c = load_checkpoint(fresh)[0]
    assert not all(torch.equal(pa, pc) for pa, pc in zip(a.parameters(), c.parameters(), strict=True))
    with pytest.raises(InputError, match="architecture"):
        train([tiny_set], tmp_path / "d.pt", _cfg(epochs=1, widths=(4, 8), init=str(first)))


def test_map_thinning_removes_map_points_in_discs_only(tiny_set):
    data = TrainData([tiny_set], 0.2, 3)
    pair = data.train[0]
    base = ExampleConfig(voxel=0.25, crop=7.0, crop_jitter=0.0, map_keep=(1.0, 1.0), scan_keep=(1.0, 1.0),
                         pose_sigma_xyz=0.0, scale=(1.0, 1.0))  # fmt: skip
    plain = data.example(pair, base, np.random.default_rng(0))
    thin_cfg = ExampleConfig(**{**base.__dict__, "map_thin_regions": 3, "map_thin_keep": (0.0, 0.0),
                                "map_thin_radius": (3.0, 3.0)})  # fmt: skip
    thinned = [data.example(pair, thin_cfg, np.random.default_rng(s)) for s in range(6)]
    assert min(len(plain.map_xyz) - len(t.map_xyz) for t in thinned) >= 0
    assert max(len(plain.map_xyz) - len(t.map_xyz) for t in thinned) > 0.05 * len(plain.map_xyz)
    for t in thinned:
        # The scan and its labels are untouched (thinly mapped static places stay static).
        assert len(t.scan_xyz) == len(plain.scan_xyz)
        np.testing.assert_array_equal(np.sort(t.scan_labels), np.sort(plain.scan_labels))
    # Same seed, same sample.
    again = data.example(pair, thin_cfg, np.random.default_rng(2))
    np.testing.assert_array_equal(again.map_xyz, thinned[2].map_xyz)


def test_augment_records_which_scans_saw_each_map_point(tiny_set):
    ts = TrainingSet(tiny_set)
    first, last = ts.map_span
    n = len(ts.map_points) // 3
    # The tiny map is the three scans' points side by side: block i was seen by scan i alone.
    for i in range(3):
        assert np.mean((first[i * n : (i + 1) * n] == i) & (last[i * n : (i + 1) * n] == i)) > 0.99


def test_map_holdout_drops_only_what_the_samples_own_scans_saw(tiny_set, tmp_path):
    data = TrainData([tiny_set], 0.2, 3)
    # A sample of the first or last of the three scans: a +-1 hold-out then leaves one block.
    pair = next(p for p in data.train if data.sets[0][p[1]].scan_index != 1)
    sample = data.sets[0][pair[1]]
    base = ExampleConfig(voxel=0.25, crop=7.0, augment=False)
    plain = data.example(pair, base, np.random.default_rng(0))
    held = data.example(pair, ExampleConfig(**{**base.__dict__, "map_holdout": 0}), np.random.default_rng(0))
    assert len(held.map_xyz) == len(plain.map_xyz)  # 0: off
    held = data.example(pair, ExampleConfig(**{**base.__dict__, "map_holdout": 1}), np.random.default_rng(0))
    # Expected, from how the tiny map was made (block i = scan i's points): the crop's points of
    # the blocks of scans k-1..k+1 leave, the rest stays.
    k = sample.scan_index
    origin = sample.pose[:3, 3]
    local = data.sets[0].map_points - origin
    block = np.arange(len(local)) // (len(local) // 3)
    in_box = np.all((local >= [-7.0, -7.0, base.z_min]) & (local <= [7.0, 7.0, base.z_max]), axis=1)
    gone = in_box & (np.abs(block - k) <= 1)
    assert 0 < gone.sum() < in_box.sum()  # something leaves, something stays
    removed = len(plain.map_xyz) - len(held.map_xyz)
    assert abs(removed - gone.sum()) <= 0.01 * gone.sum()
    left = NearestNeighbors(held.map_xyz).query(local[gone].astype(np.float32))[0]
    assert np.mean(left > 1e-4) > 0.99  # the held-out blocks are (all but ties) gone
    # A set written without the spans cannot be held out: a clear error, not a silent no-op.
    old = tmp_path / "old"
    shutil.copytree(tiny_set, old)
    with np.load(old / "map.npz") as z:
        pts = z["points"]
    np.savez(old / "map.npz", points=pts)
    old_data = TrainData([old], 0.2, 3)
    with pytest.raises(InputError, match="map-holdout"):
        old_data.example(pair, ExampleConfig(**{**base.__dict__, "map_holdout": 1}), np.random.default_rng(0))


def test_carve_footprints_removes_floor_under_chosen_objects_only():
    # A flat mapped floor (0.1 m grid, z = 0) with a wall, and two 1 m boxes inserted 3 m apart.
    g = np.arange(-5.0, 5.0, 0.1) + 0.05
    xx, yy = np.meshgrid(g, g, indexing="ij")
    floor = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)
    wall = np.stack([np.full(50, 4.95), np.zeros(50), np.linspace(0.0, 2.0, 50)], axis=1)
    mp = np.concatenate([floor, wall])
    rng = np.random.default_rng(1)
    boxes = [rng.uniform([x0, -0.5, 0.02], [x0 + 1.0, 0.5, 1.0], (300, 3)) for x0 in (-2.5, 1.5)]
    nc = np.concatenate(boxes)

    def under(b):
        return (
            (floor[:, 0] >= b[:, 0].min() - 0.2)
            & (floor[:, 0] <= b[:, 0].max() + 0.2)
            & (np.abs(floor[:, 1]) <= 0.7)
        )

    kept = carve_footprints(mp, nc, 1.0, 0.2, 0.1, np.random.default_rng(0))
    removed = len(mp) - len(kept)
    # Every floor point under both footprints (1 m x 1 m, +- one 0.2 m cell of rounding) goes, the wall stays.
    assert 2 * 100 <= removed <= under(boxes[0]).sum() + under(boxes[1]).sum()
    assert np.sum(kept[:, 0] > 4.9) == 50 + np.sum(floor[:, 0] > 4.9)
    far = NearestNeighbors(kept.astype(np.float32)).query(
        np.array([[-2.0, 0.0, 0.0], [2.0, 0.0, 0.0]], np.float32)
    )[0]
    assert np.all(far > 0.2)  # the footprints' centres have no floor left
    assert len(carve_footprints(mp, nc, 0.0, 0.2, 0.1, np.random.default_rng(0))) == len(mp)
    # Objects are carved independently: with probability 0.5 some draws carve exactly one box.
    counts = {
        len(mp) - len(carve_footprints(mp, nc, 0.5, 0.2, 0.1, np.random.default_rng(s))) for s in range(12)
    }
    assert 0 in counts and removed in counts and len(counts) >= 3
    # Higher structure over the footprint (a table top 0.5 m above the box's base) is kept.
    top = np.stack([np.full(10, -2.0), np.linspace(-0.4, 0.4, 10), np.full(10, 0.5)], axis=1)
    kept2 = carve_footprints(np.concatenate([mp, top]), nc, 1.0, 0.2, 0.1, np.random.default_rng(0))
    assert len(kept2) == len(kept) + 10


def test_nc_carve_applies_only_when_augmenting(tiny_set):
    data = TrainData([tiny_set], 0.2, 3)
    pair = next(p for p in data.train if len(data.sets[0][p[1]].nc_points))
    fixed = dict(voxel=0.25, crop=7.0, crop_jitter=0.0, map_keep=(1.0, 1.0), scan_keep=(1.0, 1.0),
                 pose_sigma_xyz=0.0, scale=(1.0, 1.0))  # fmt: skip
    plain = data.example(pair, ExampleConfig(**fixed), np.random.default_rng(0))
    carved = data.example(pair, ExampleConfig(**fixed, nc_carve=1.0), np.random.default_rng(0))
    assert len(carved.map_xyz) < len(plain.map_xyz)
    # The inserted objects themselves (label 2) and the scan are untouched.
    assert (carved.map_labels == 2).sum() == (plain.map_labels == 2).sum()
    assert len(carved.scan_xyz) == len(plain.scan_xyz)
    val = dict(fixed, augment=False)
    a = data.example(pair, ExampleConfig(**val), np.random.default_rng(0))
    b = data.example(pair, ExampleConfig(**val, nc_carve=1.0), np.random.default_rng(0))
    assert len(a.map_xyz) == len(b.map_xyz)
