"""The map grows: confirmed positive changes are inserted into map_updated.pcd, with its free space.

The insertion map on hand-made frames (which labels enter, what rays take away, bounded memory),
the free space of an updated map, and the chain through the CLI on a ray-cast world: a box added
for the whole of session B is in the updated map, one there for a single scan is not, and a later
``detect --map RUN/map_updated.pcd`` gates with the updated free space and no longer calls the
added box new.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from chamelion_cli.cli import run
from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.map_insert import InsertionMap
from chamelion_cli.io.bagwriter import BagWriter
from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.mapping.free_space import FreeSpace, read_free_space, update_free_space
from chamelion_cli.types import Label, Scan
from worlds import StaticBox, cast_static, count_in_box

SENSOR_Z = 1.8
WALL = StaticBox((12.0, -10.0, 0.0), (12.5, 10.0, 3.0))
STAYS = StaticBox((5.0, -2.5, 0.0), (6.0, -1.5, 1.2))  # added in B, there in every scan
PASSES = StaticBox((5.0, 2.0, 0.0), (6.0, 3.0, 1.2))  # added in B, there in one scan only
ONE_SCAN = 4


def _config(**kw: object) -> DetectConfig:
    """A config with insertion on (detect's default is off), and ``kw`` on top."""
    return DetectConfig(**{"insert": True, **kw})  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------
# The insertion map on hand-made frames
# ---------------------------------------------------------------------------------------------------


def _blob(center: tuple[float, float, float], n: int = 60, seed: int = 0) -> np.ndarray:
    """Points of a 0.3 m cube around ``center`` (one small object's surface, roughly)."""
    return np.asarray(center) + np.random.default_rng(seed).uniform(-0.15, 0.15, (n, 3))


def _frame(parts: list[tuple[np.ndarray, int]]) -> tuple[np.ndarray, np.ndarray]:
    """A frame result's points and labels, from (points, label) parts."""
    return np.concatenate([p for p, _ in parts]), np.concatenate(
        [np.full(len(p), c, np.uint8) for p, c in parts]
    )


SENSOR = np.array([0.0, 0.0, 1.8])
GROUND = np.c_[np.random.default_rng(1).uniform(-3, 3, (400, 2)), np.zeros(400)]  # static returns


def test_ten_sightings_insert_one_does_not_and_moving_points_never_enter():
    imap = InsertionMap(_config().insert_config())
    box, glimpse, walker = _blob((4.0, 0.0, 0.5)), _blob((-4.0, 0.0, 0.5)), _blob((0.0, 4.0, 0.5))
    for i in range(10):
        # the walker's points are labelled 251 in every scan, at the very same place: seen ten
        # times, they still never enter (only label 1 does)
        parts = [(GROUND, Label.STATIC), (box, Label.POSITIVE), (walker, Label.HIGH_DYNAMIC)]
        if i == 3:
            parts.append((glimpse, Label.POSITIVE))
        pts, labels = _frame(parts)
        imap.fold(SENSOR, pts, labels)
    grown = imap.inserted()
    assert len(grown) > 0
    near = lambda c: np.linalg.norm(grown.points - np.asarray(c), axis=1) < 0.4  # noqa: E731
    assert near((4.0, 0.0, 0.5)).all()  # everything inserted is the box
    assert not near((-4.0, 0.0, 0.5)).any() and not near((0.0, 4.0, 0.5)).any()
    assert grown.observations.max() == 10  # the scans that saw each cell, as build-map counts them
    # centroids of the box's own points, one per 0.1 m cell
    lo, hi = box.min(axis=0) - 1e-9, box.max(axis=0) + 1e-9
    assert ((grown.points >= lo) & (grown.points <= hi)).all()
    assert len(grown) == len(np.unique(np.floor(box / 0.1).astype(int), axis=0))


def test_what_later_rays_pass_through_is_not_inserted():
    """An object that stood for twelve scans and then left: the rays of the later scans pass
    through where it was, to the wall behind, and take its evidence away."""
    imap = InsertionMap(_config().insert_config())
    sensor = np.array([0.0, 0.0, 1.0])
    thing = _blob((4.0, 0.0, 1.0))
    g = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 21), np.linspace(0.5, 1.5, 21)), -1).reshape(-1, 2)
    behind = np.c_[np.full(len(g), 8.0), g]  # the wall behind it, twice as far as the object
    for i in range(25):
        parts = [(thing, Label.POSITIVE)] if i < 12 else [(behind, Label.STATIC)]
        imap.fold(sensor, *_frame(parts))
    assert len(imap.inserted()) == 0
    # without the later scans it would have been
    early = InsertionMap(_config().insert_config())
    for _ in range(12):
        early.fold(sensor, *_frame([(thing, Label.POSITIVE)]))
    assert len(early.inserted()) > 0


def test_insertion_off_and_the_threshold():
    box = _blob((4.0, 0.0, 0.5))
    for cfg, scans, expect in (
        (_config(insert=False), 10, False),
        (_config(insert_threshold=3.0), 3, True),
        (_config(insert_threshold=3.0), 2, False),
    ):
        imap = InsertionMap(cfg.insert_config())
        for _ in range(scans):
            imap.fold(SENSOR, *_frame([(GROUND, Label.STATIC), (box, Label.POSITIVE)]))
        assert (len(imap.inserted()) > 0) is expect, (cfg.insert, cfg.insert_threshold, scans)


def test_memory_is_per_voxel_not_per_scan():
    imap = InsertionMap(_config().insert_config())
    box = _blob((4.0, 0.0, 0.5))
    rng = np.random.default_rng(3)
    sizes = []
    for i in range(200):
        noise = box + rng.normal(0, 0.01, box.shape)  # the same surface, sampled anew each scan
        imap.fold(SENSOR, *_frame([(GROUND, Label.STATIC), (noise, Label.POSITIVE)]))
        if i in (20, 199):
            sizes.append((len(imap), len(imap._cells), imap._c.cap, imap._v.cap))
    # the same voxels and arrays after 200 scans as after 20; the cells are those of the surface's
    # place (at most 5 x 5 x 5 of 0.1 m around a 0.3 m cube with 1 cm noise), never per scan
    assert sizes[0][0] == sizes[1][0] and sizes[0][2:] == sizes[1][2:]
    assert sizes[1][1] <= 125


@pytest.mark.parametrize("bad", [{"insert_hit": 0.0}, {"insert_threshold": 9.0, "insert_clamp": 8.0}])
def test_bad_insertion_options_are_input_errors(bad):
    from chamelion_cli.errors import InputError

    with pytest.raises(InputError):
        _config(**bad)


def test_updated_free_space_is_the_union_minus_the_new_surfaces():
    prior = FreeSpace(0.5, np.array([1, 5, 9], np.int64), 0.3, 4, "ab" * 32, (10.0, 0.0, 0.0))
    from chamelion_cli.geometry.voxels import pack_keys

    k = pack_keys(np.array([[0, 0, 0], [2, 0, 0], [3, 0, 0]]))
    seen = FreeSpace(0.5, np.sort(k), 0.3, 3)
    # a new surface at 1.2 m (relative to the origin): voxel (2, 0, 0) is no longer free
    up = update_free_space(prior, seen, np.array([[1.2, 0.1, 0.1]]))
    assert set(up.keys.tolist()) == {1, 5, 9, int(k[0]), int(k[2])}
    assert np.all(np.diff(up.keys) > 0)
    assert up.scans == 7 and up.origin == (10.0, 0.0, 0.0) and up.map_sha256 is None
    with pytest.raises(ValueError, match="cannot be merged"):
        update_free_space(prior, FreeSpace(0.25, k, 0.3, 1), np.zeros((0, 3)))


# ---------------------------------------------------------------------------------------------------
# Through the CLI: a ray-cast world, session A (the prior), session B (two boxes added), session C
# ---------------------------------------------------------------------------------------------------


def _scans(boxes_of_scan, xs: np.ndarray, stamp0: int) -> list[Scan]:
    out = []
    for i, x in enumerate(xs):
        origin = np.array([x, 0.0, SENSOR_Z])
        pts, _ = cast_static(origin, boxes_of_scan(i), beams=32, columns=720)
        pose = np.eye(4)
        pose[:3, 3] = origin
        out.append(Scan(i, stamp0 + i * 100_000_000, "lidar", pts, {}, pose=pose))
    return out


def _write_bag(path, scans: list[Scan]) -> None:
    with BagWriter(path) as bw:
        for s in scans:
            p = s.points
            bw.write_pointcloud2("/lidar", s.stamp_ns, "lidar", {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2]})
            bw.write_odometry("/odom", s.stamp_ns, "map", "lidar", s.pose)


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    root = tmp_path_factory.mktemp("grow")
    xs = np.linspace(-3.0, 0.0, 10)
    _write_bag(root / "a", _scans(lambda i: [WALL], xs, 1_000_000_000))
    b_boxes = lambda i: [WALL, STAYS] + ([PASSES] if i == ONE_SCAN else [])  # noqa: E731
    _write_bag(root / "b", _scans(b_boxes, xs, 5_000_000_000))
    _write_bag(root / "c", _scans(lambda i: [WALL, STAYS], xs[::-1], 9_000_000_000))
    prior = root / "prior.pcd"
    assert run(["build-map", str(root / "a"), "-o", str(prior), "--hd-removal", "none", "-q"]) == 0

    def detect(session: str, map_path, name: str, *extra: str) -> dict:
        code = run(["detect", str(root / session), "--map", str(map_path), "-o", str(root / name),
                    "--method", "visibility", "--no-align", "-q", *extra])  # fmt: skip
        assert code == 0
        return json.loads((root / name / "run.json").read_text())

    runs = {
        "b": detect("b", prior, "run_b", "--insert"),
        "b_off": detect("b", prior, "run_b_off", "--no-insert"),
    }
    runs["c"] = detect("c", root / "run_b" / "map_updated.pcd", "run_c")
    runs["c_prior"] = detect("c", prior, "run_c_prior")
    return root, runs


def _inflate(b: StaticBox, m: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(b.lo) - m, np.asarray(b.hi) + m


def test_box_seen_in_ten_scans_is_inserted_one_seen_in_one_scan_is_not(chain):
    root, runs = chain
    prior = read_pcd(root / "prior.pcd")
    updated = read_pcd(root / "run_b" / "map_updated.pcd")
    source = updated.fields["source"]
    labels = read_pcd(root / "run_b" / "map_labels.pcd")
    kept = labels.fields["change"] != Label.NEGATIVE
    # the kept prior points first, in prior order, then the inserted ones
    np.testing.assert_array_equal(source, np.r_[np.zeros(kept.sum()), np.ones(len(source) - kept.sum())])
    np.testing.assert_array_equal(updated.points[source == 0], prior.points[kept])
    np.testing.assert_array_equal(
        updated.fields["observations"][source == 0], prior.fields["observations"][kept]
    )
    new = updated.points[source == 1]
    on_stays = count_in_box(new, *_inflate(STAYS))
    assert on_stays > 100 and on_stays >= 0.95 * len(new)
    assert count_in_box(new, *_inflate(PASSES)) == 0
    obs = updated.fields["observations"][source == 1]
    assert obs.min() >= 1 and obs.max() <= 10
    # map_labels.pcd is as it always was: every prior point, change and p_removed
    np.testing.assert_array_equal(labels.points, prior.points)
    assert sorted(labels.fields) == ["change", "p_removed"]
    info = runs["b"]["map_insert"]
    assert info["enabled"] and info["num_inserted"] == len(new)
    assert info["free_space"] == "map_updated.free.npz"
    # --no-insert: the same format, nothing inserted, the same labels
    off = read_pcd(root / "run_b_off" / "map_updated.pcd")
    assert not off.fields["source"].any() and off.num_points == kept.sum()
    assert runs["b_off"]["map_insert"]["num_inserted"] == 0
    off_labels = read_pcd(root / "run_b_off" / "map_labels.pcd")
    np.testing.assert_array_equal(off_labels.fields["change"], labels.fields["change"])


def test_the_updated_free_space_names_the_updated_map_and_lost_the_new_box(chain):
    root, _ = chain
    updated = root / "run_b" / "map_updated.pcd"
    free = read_free_space(root / "run_b" / "map_updated.free.npz", updated)  # the pair checks out
    assert free.map_sha256 == hashlib.sha256(updated.read_bytes()).hexdigest()
    prior_free = read_free_space(root / "prior.free.npz")
    assert free.voxel == prior_free.voxel and free.margin == prior_free.margin
    assert free.scans == prior_free.scans + 10
    # the inserted box's voxels are no longer free; what was free before mostly still is
    grown = read_pcd(updated)
    new = grown.points[grown.fields["source"] == 1]
    assert not free.contains(new).any()
    assert prior_free.contains(new).mean() > 0.5  # A's rays did cross where the box now stands
    assert np.isin(prior_free.keys, free.keys).mean() > 0.95


def test_a_later_session_on_the_updated_map_picks_up_its_free_space_and_the_box_is_not_new(chain):
    root, runs = chain
    c, c_prior = runs["c"], runs["c_prior"]
    assert c["inputs"]["free_space"] == str((root / "run_b" / "map_updated.free.npz").resolve())
    # against the prior the box is new again in session C; against the updated map it is not
    assert c_prior["summary"]["num_pc"] > 500
    assert c["summary"]["num_pc"] < 0.05 * c_prior["summary"]["num_pc"]
    # and the chain goes on: C's updated map has B's insertion as prior points, its own source
    c_map = read_pcd(root / "run_c" / "map_updated.pcd")
    b_map = read_pcd(root / "run_b" / "map_updated.pcd")
    assert (c_map.fields["source"] == 0).sum() >= 0.99 * b_map.num_points
    assert (root / "run_c" / "map_updated.free.npz").is_file()
