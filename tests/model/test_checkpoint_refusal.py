"""A checkpoint holding a pickle that would run code: refused with one line, and no code runs."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.errors import CheckpointError
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import write_pcd
from chamelion_cli.model.checkpoint import load_checkpoint

DEFAULT = (
    Path(__file__).resolve().parents[2] / "src" / "chamelion_cli" / "model" / "weights" / "chamelion_default"
)


class _RunsCode:
    """Unpickling this calls ``os.system`` (what an attacker's checkpoint would do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _evil_checkpoint(folder: Path, protocol: int) -> tuple[Path, Path]:
    """evil.pt (a pickle that creates a marker file) with metadata that matches its hash."""
    marker = folder / "code-ran"
    data = pickle.dumps({"weight": _RunsCode(marker)}, protocol=protocol)
    weights = folder / "evil.pt"
    weights.write_bytes(data)
    meta = json.loads(DEFAULT.with_suffix(".json").read_text())
    meta.update(weights_sha256=hashlib.sha256(data).hexdigest(), weights_file=weights.name)
    weights.with_suffix(".json").write_text(json.dumps(meta))
    return weights, marker


def _inputs(root: Path) -> Path:
    """A one-scan session (a floor seen from the map origin) and its map: enough to reach the model."""
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-10, 10, (3000, 2)), np.full(3000, -1.5)].astype(np.float32)
    write_pcd(root / "map.pcd", floor)
    with BagWriter(root / "session") as bag:
        bag.write_pointcloud2(
            "/points", 1_000_000_000, "lidar", {c: floor[:, k] for k, c in enumerate("xyz")}
        )
        bag.write_odometry("/odom", 1_000_000_000, "map", "lidar", np.eye(4))
    return root


@pytest.mark.parametrize("protocol", [2, 4])
def test_unsafe_pickle_is_refused_in_one_line_without_warnings(tmp_path, protocol):
    weights, marker = _evil_checkpoint(tmp_path, protocol)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch's pickle-protocol warning must not get out
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(weights)
    text = str(err.value)
    assert "\n" not in text and "refused" in text and "could run code" in text
    assert "weights_only" not in text  # torch's advice to turn the protection off is not passed on
    assert not marker.exists()


def test_unsafe_pickle_through_detect_prints_one_line_exit_2(tmp_path):
    root = _inputs(tmp_path)
    weights, marker = _evil_checkpoint(tmp_path, 4)
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "chamelion_cli.cli",
            "detect",
            str(root / "session"),
            "--map",
            str(root / "map.pcd"),
            "-o",
            str(root / "run"),
            "--model",
            str(weights),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"chamelion: error: checkpoint {weights} refused")
    assert not marker.exists() and not (root / "run").exists()
