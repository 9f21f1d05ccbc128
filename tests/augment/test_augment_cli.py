"""`chamelion augment` end to end on a simulated session: build-map objects -> composed samples."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chamelion_cli.augment.dataset import TrainingSet
from chamelion_cli.cli import run


@pytest.fixture(scope="module")
def mapped(small_scenario: Path, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("aug")
    session = small_scenario / "session_a"
    prior, objects = root / "prior.pcd", root / "objects"
    code = run(["build-map", str(session), "-o", str(prior), "--objects", str(objects),
                "--object-min-points", "200", "--object-max-side", "4", "--max-scans", "12",
                "-q"])  # fmt: skip
    assert code == 0
    return {"session": session, "prior": prior, "objects": objects, "root": root}


def _augment(m: dict[str, Path], out: Path, seed: int, *extra: str) -> int:
    return run(["augment", str(m["session"]), "--map", str(m["prior"]), "--objects", str(m["objects"]),
                "-o", str(out), "-n", "5", "--seed", str(seed), *extra])  # fmt: skip


@pytest.mark.slow
def test_augment_writes_samples_reproducibly(mapped, capsys):
    a, b = mapped["root"] / "a", mapped["root"] / "b"
    assert _augment(mapped, a, 7) == 0
    assert "positive-change objects pasted" in capsys.readouterr().out
    assert _augment(mapped, b, 7) == 0
    ta, tb = TrainingSet(a), TrainingSet(b)
    assert len(ta) == len(tb) == 5
    assert ta.manifest["seed"] == 7 and ta.manifest["counts"]["samples"] == 5
    assert ta.manifest["counts"]["pc_objects"] > 0 and ta.manifest["counts"]["nc_objects"] > 0
    for i in range(5):
        sa, sb = ta[i], tb[i]
        np.testing.assert_array_equal(sa.scan_points, sb.scan_points)
        np.testing.assert_array_equal(sa.scan_labels, sb.scan_labels)
        np.testing.assert_array_equal(sa.nc_points, sb.nc_points)
        # Labels are the documented codes; added map points lie within the placement range.
        assert set(np.unique(sa.scan_labels)) <= {0, 1, 255}
        if len(sa.nc_points):
            d = np.hypot(*(sa.nc_points[:, :2] - sa.pose[:2, 3]).T)
            assert d.max() < 20.0 + 4.0
    # Every pasted object of the manifest contributed the points it says.
    e = ta.manifest["samples"][0]
    pc = [o for o in e["objects"] if o["kind"] == "pc"]
    assert sum(o["points"] for o in pc) == int((ta[0].scan_labels == 1).sum())
    c = TrainingSet(mapped["root"] / "a")
    assert c.map_points.shape[1] == 3
    # Written through temp files, yet readable by others like any data file (mkstemp makes 0600).
    for f in [a / "manifest.json", *a.glob("*.npz")]:
        assert f.stat().st_mode & 0o777 == 0o644, f


def test_augment_errors(mapped, capsys):
    out = mapped["root"] / "a2"
    assert _augment(mapped, out, 1) == 0
    capsys.readouterr()
    assert _augment(mapped, out, 1) == 2  # exists, no --force
    assert "exists" in capsys.readouterr().err
    assert _augment(mapped, out, 1, "--force") == 0
    bad = run(["augment", str(mapped["session"]), "--map", str(mapped["prior"]), "--objects",
               str(mapped["root"] / "none"), "-o", str(mapped["root"] / "c")])  # fmt: skip
    assert bad == 2
    assert "object database" in capsys.readouterr().err
    assert _augment(mapped, mapped["root"] / "d", 1, "--pc", "5-2") == 2
    assert not (mapped["root"] / "d").exists()


def test_map_ground_share_option(mapped, capsys):
    # 0 gives the paper's scan-ground placement (recorded in the manifest), and a different set.
    a, b = mapped["root"] / "share0", mapped["root"] / "share_default"
    assert _augment(mapped, a, 3, "--map-ground-share", "0") == 0
    assert _augment(mapped, b, 3) == 0
    ta, tb = TrainingSet(a), TrainingSet(b)
    assert ta.manifest["config"]["map_ground_share"] == 0.0
    assert tb.manifest["config"]["map_ground_share"] == 0.5
    assert any(
        len(ta[i].nc_points) != len(tb[i].nc_points)
        or not np.array_equal(ta[i].scan_labels, tb[i].scan_labels)
        for i in range(5)
    )
    capsys.readouterr()
    assert _augment(mapped, mapped["root"] / "share_bad", 3, "--map-ground-share", "1.5") == 2
    assert "map-ground-share" in capsys.readouterr().err
    assert not (mapped["root"] / "share_bad").exists()


def test_place_min_range_option(mapped, capsys):
    # The manifest records the distance floor, and every object's base keeps beyond it.
    assert TrainingSet(mapped["root"] / "a2").manifest["config"]["min_range"] == 3.0
    for floor in ("3", "4.5"):
        a = mapped["root"] / f"near{floor}"
        assert _augment(mapped, a, 4, "--place-min-range", floor) == 0
        ta = TrainingSet(a)
        assert ta.manifest["config"]["min_range"] == float(floor)
        placed = 0
        for i, e in enumerate(ta.manifest["samples"]):
            sensor = ta[i].pose[:2, 3]
            for o in e["objects"]:
                assert np.hypot(*(np.asarray(o["xyz"][:2]) - sensor)) >= float(floor) - 1e-3
                placed += 1
        assert placed > 0
    capsys.readouterr()
    for bad in ("-1", "20", "25"):
        assert _augment(mapped, mapped["root"] / "near_bad", 4, "--place-min-range", bad) == 2
        assert "place-min-range" in capsys.readouterr().err
        assert not (mapped["root"] / "near_bad").exists()
