"""Checkpoints: round trip, metadata, and refusal of corrupted or mismatching files."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from chamelion_cli.errors import CheckpointError
from chamelion_cli.model.checkpoint import (
    load_checkpoint,
    metadata_path,
    read_metadata,
    save_checkpoint,
    update_training_metadata,
)
from chamelion_cli.model.inference import predict_points
from chamelion_cli.model.network import ChangeNet, ChangeNetConfig

SMALL = ChangeNetConfig(widths_down=(8, 8), widths_up=(8, 8), stem_width=4, voxel_size=0.2)


def _points(seed: int) -> tuple[np.ndarray, np.ndarray]:
    r = np.random.default_rng(seed)
    return r.uniform(-3, 3, (400, 3)).astype(np.float32), r.uniform(-3, 3, (900, 3)).astype(np.float32)


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(3)
    net = ChangeNet(SMALL)
    # Non-trivial batch-norm statistics, so the round trip must carry the buffers too.
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 1.5)
    net.eval()
    path = save_checkpoint(tmp_path / "model.pt", net, training={"epochs": 3, "loss": 0.25})
    return net, path


def test_round_trip(saved):
    net, path = saved
    meta = read_metadata(path)
    assert meta["config"] == SMALL.to_dict()
    assert meta["voxel_size"] == 0.2
    assert meta["label_codes"] == {"static": 0, "positive": 1, "negative": 2}
    assert meta["training"] == {"epochs": 3, "loss": 0.25}
    assert meta["weights_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    loaded, meta2 = load_checkpoint(path, map_location="cpu")
    assert meta2 == meta and not loaded.training
    for (k, a), (k2, b) in zip(net.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(a, b)
    scan, mp = _points(0)
    a, b = predict_points(net, scan, mp), predict_points(loaded, scan, mp)
    np.testing.assert_array_equal(a.scan_probs, b.scan_probs)
    np.testing.assert_array_equal(a.map_confidence, b.map_confidence)
    # The temp files are gone.
    assert sorted(p.name for p in path.parent.iterdir()) == ["model.json", "model.pt"]


def test_training_metadata_update_keeps_weights_loadable(saved):
    net, path = saved
    weights = path.read_bytes()
    assert path.stat().st_mode & 0o777 == 0o644  # readable by others, like any data file
    update_training_metadata(path, {"recommended_thresholds": {"tau_scan": 0.9, "obs_min": 0.38}})
    assert path.read_bytes() == weights  # only the JSON changes
    loaded, meta = load_checkpoint(path)  # the sha256 still matches
    assert meta["training"]["recommended_thresholds"] == {"tau_scan": 0.9, "obs_min": 0.38}
    assert meta["training"]["epochs"] == 3 and meta["training"]["loss"] == 0.25  # the rest kept
    for k, v in net.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)
    with pytest.raises(CheckpointError, match="JSON"):
        update_training_metadata(path, {"bad": object()})
    assert read_metadata(path)["training"]["recommended_thresholds"]["tau_scan"] == 0.9  # not half-written


def test_fused_round_trip(tmp_path):
    net = ChangeNet(SMALL).fused()
    path = save_checkpoint(tmp_path / "fused.pt", net)
    loaded, meta = load_checkpoint(path)
    assert meta["fused"] is True and loaded.is_fused
    scan, mp = _points(1)
    np.testing.assert_array_equal(
        predict_points(net, scan, mp).scan_probs, predict_points(loaded, scan, mp).scan_probs
    )


def test_corrupted_weights_refused(saved):
    _, path = saved
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="does not match its metadata"):
        load_checkpoint(path)


def test_truncated_weights_with_matching_hash_refused(saved):
    _, path = saved
    data = path.read_bytes()[:100]
    path.write_bytes(data)
    meta = json.loads(metadata_path(path).read_text())
    meta["weights_sha256"] = hashlib.sha256(data).hexdigest()
    metadata_path(path).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="not a readable weights file"):
        load_checkpoint(path)


def test_metadata_problems_refused(saved):
    _, path = saved
    mpath = metadata_path(path)
    good = json.loads(mpath.read_text())
    cases = [
        ({**good, "config": {**good["config"], "widths_down": [16, 16]}}, "does not fit"),
        ({**good, "config": {**good["config"], "bogus": 1}}, "bad architecture config"),
        ({**good, "label_codes": {"static": 0, "positive": 2, "negative": 1}}, "label codes"),
        ({**good, "format": "other"}, "not a chamelion-changenet"),
        ({k: v for k, v in good.items() if k != "weights_sha256"}, "lacks 'weights_sha256'"),
    ]
    for meta, msg in cases:
        mpath.write_text(json.dumps(meta))
        with pytest.raises(CheckpointError, match=msg):
            load_checkpoint(path)
    mpath.write_text("{ not json")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(path)
    mpath.unlink()
    with pytest.raises(CheckpointError, match="metadata not found"):
        load_checkpoint(path)


def test_failed_save_leaves_no_files(tmp_path):
    net = ChangeNet(SMALL)
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(tmp_path / "m.pt", net, training={"bad": object()})
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(CheckpointError, match=r"\.pt"):
        save_checkpoint(tmp_path / "m.bin", net)
