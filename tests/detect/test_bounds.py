"""No array is sized by a coordinate span: the local origin, the map index, the ground grid, range
images and voxel keys stay bounded (or raise a typed error) whatever the coordinates."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.detect.config import DetectConfig
from chamelion_cli.detect.detectors._ground import MapGround
from chamelion_cli.detect.detectors.base import get_detector
from chamelion_cli.detect.local_map import LocalMapIndex
from chamelion_cli.detect.processor import FrameProcessor
from chamelion_cli.errors import InputError
from chamelion_cli.geometry.local_frame import MAX_EXTENT, choose_origin, within_extent
from chamelion_cli.geometry.range_image import MAX_PIXELS, RangeImageSpec
from chamelion_cli.geometry.voxels import KeyRangeError, pack_keys, packable_extent, voxel_coords
from chamelion_cli.mapping.free_space import FreeSpace, read_free_space, write_free_space
from chamelion_cli.types import PriorMap


def _cloud(n: int = 5000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-40, 60, (n, 2)), rng.uniform(-1, 4, n)]


def test_origin_is_exactly_zero_for_a_local_map_and_rounded_for_a_georeferenced_one():
    pts = _cloud()
    assert choose_origin(pts).tolist() == [0.0, 0.0, 0.0]
    assert choose_origin(pts + np.array([9_000.0, -9_000.0, 0.0])).tolist() == [0.0, 0.0, 0.0]  # still local
    geo = pts + np.array([500_000.0, 5_000_000.0, 100.0])
    assert choose_origin(geo).tolist() == [500_000.0, 5_000_000.0, 100.0]
    assert choose_origin(pts + np.array([512_345.6, 0.0, 0.0])).tolist() == [512_400.0, 0.0, 0.0]
    # a few absurd or non-finite points do not move it
    odd = geo.copy()
    odd[:3] = [[1e9, 0, 0], [np.nan, 0, 0], [-1e12, 1e12, np.inf]]
    assert choose_origin(odd).tolist() == [500_000.0, 5_000_000.0, 100.0]
    assert choose_origin(np.full((4, 3), np.nan)).tolist() == [0.0, 0.0, 0.0]
    # float32 points far out: the same origin
    assert choose_origin(geo.astype(np.float32)).tolist() == [500_000.0, 5_000_000.0, 100.0]


def test_within_extent():
    o = np.array([500_000.0, 5_000_000.0, 0.0])
    edge, beyond = np.array([MAX_EXTENT, 0.0, 0.0]), np.array([0.0, -MAX_EXTENT - 1, 0.0])
    pts = np.array([o, o + edge, o + beyond, [np.nan, 0, 0], [np.inf, 0, 0]])
    assert within_extent(pts, o).tolist() == [True, True, False, False, False]


def test_map_index_of_far_apart_points_is_small_and_exact():
    pts = _cloud().astype(np.float32)
    far = np.vstack([pts, [[1e9, 0, 0], [-1e9, 1e9, 0]]]).astype(np.float32)
    index = LocalMapIndex(far, cell=5.0)  # a dense grid would be 4e16 cells
    assert index._keys.nbytes == 8 * len(far)
    c = np.array([10.0, 0.0, 1.0])
    got = np.sort(index.crop(c, 30.0))
    d2 = (pts[:, 0] - c[0]) ** 2 + (pts[:, 1] - c[1]) ** 2
    np.testing.assert_array_equal(got, np.flatnonzero(d2 <= 30.0**2))
    assert index.crop(np.array([1e9, 0.0, 0.0]), 1.0).tolist() == [len(pts)]
    with pytest.raises(InputError, match="spans"):
        LocalMapIndex(np.array([[0, 0, 0], [3e38, 0, 0]], np.float32), cell=0.01)
    with pytest.raises(InputError, match="finite"):
        LocalMapIndex(np.array([[0, 0, 0], [np.nan, 0, 0]], np.float32))


@pytest.mark.parametrize("cell", [1.0, 0.7])
def test_map_ground_dense_and_sparse_agree(monkeypatch, cell):
    import chamelion_cli.detect.detectors._ground as ground

    rng = np.random.default_rng(1)
    g = np.arange(0.0, 30.0, 0.2)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    xy = xy[(xy[:, 0] < 10) | (xy[:, 0] >= 11)]  # a one-metre gap the neighbours bridge
    pts = np.c_[xy, 0.05 * xy[:, 1] + rng.normal(0, 0.01, len(xy))]
    q = np.c_[rng.uniform(-5, 35, (4000, 2)), np.zeros(4000)]
    q[:3] = [[np.nan, 0, 0], [1e30, 0, 0], [10.5, 10.0, 0]]
    dense = MapGround(pts, cell)
    assert dense.height is not None
    monkeypatch.setattr(ground, "_DENSE_COLUMNS", 0)
    sparse = MapGround(pts, cell)
    assert sparse.height is None
    np.testing.assert_array_equal(dense.at(q), sparse.at(q))
    assert np.isfinite(dense.at(q[2:3]))[0]  # the gap column took a neighbour's height
    assert np.isnan(dense.at(q[:2])).all()


def test_map_ground_of_far_apart_points_stays_small():
    pts = np.vstack([_cloud(), [[1e9, 0, 0], [-1e9, 1e9, 5]]])
    ground = MapGround(pts, 1.0)  # a dense grid would be 4e18 cells
    assert ground.height is None and ground._keys.size < 20 * len(pts)
    assert np.isfinite(ground.at(np.array([[1e9, 0.0, 0.0], [10.0, 10.0, 0.0]]))).all()
    assert np.isnan(ground.at(np.array([[5e8, 0.0, 0.0]])))[0]


def test_range_image_grids_of_gigabytes_are_refused():
    assert RangeImageSpec(0.1, 0.1, -90, 90).height * RangeImageSpec(0.1, 0.1, -90, 90).width <= MAX_PIXELS
    for h, v in ((0.001, 0.4), (0.4, 1e-6), (float("nan"), 0.4)):
        with pytest.raises(ValueError):
            RangeImageSpec(h, v, -90, 90)
    with pytest.raises(InputError, match="pixels"):
        get_detector("occupancy", h_res_deg="0.001")
    with pytest.raises(InputError, match="pixels"):
        get_detector("visibility", v_res_deg="0.0001")


def test_voxel_keys_out_of_range_raise_a_typed_error():
    assert packable_extent(0.1) == pytest.approx(104857.5, abs=0.1)
    with pytest.raises(KeyRangeError):
        pack_keys(voxel_coords(np.array([[2e5, 0.0, 0.0]]), 0.1))
    # a detector whose voxel keys cannot reach the map: one typed error, not a crash
    pts = np.array([[0.0, 0.0, 0.0], [90_000.0, 0.0, 0.0]], np.float32)
    detector = get_detector("occupancy", voxel="0.01")
    with pytest.raises(InputError, match="voxel"):
        FrameProcessor(PriorMap(pts), detector, DetectConfig(method="occupancy"))


def test_free_space_origin_round_trip(tmp_path):
    origin = (500_000.0, 5_000_000.0, 100.0)
    local = np.array([[1.2, -3.4, 0.6], [10.0, 10.0, 1.0]])
    keys = np.unique(pack_keys(voxel_coords(local, 0.5)))
    free = FreeSpace(0.5, keys, 0.3, 2, "0" * 64, origin)
    write_free_space(tmp_path / "f.npz", free)
    with np.load(tmp_path / "f.npz") as z:
        assert z["origin"].tolist() == list(origin)
    back = read_free_space(tmp_path / "f.npz")
    assert back.origin == origin
    assert back.contains(local + origin).tolist() == [True, True]
    assert back.contains(local).tolist() == [False, False]  # local coordinates are not map frame
    # a free space without an origin is written as before: no origin array
    write_free_space(tmp_path / "g.npz", FreeSpace(0.5, keys, 0.3, 2, "0" * 64))
    with np.load(tmp_path / "g.npz") as z:
        assert "origin" not in z.files
    assert read_free_space(tmp_path / "g.npz").contains(local).tolist() == [True, True]


def test_free_space_of_a_fine_voxel_is_walked_in_small_chunks(monkeypatch):
    import chamelion_cli.geometry.raymarch as raymarch
    import chamelion_cli.mapping.free_space as free_space
    from chamelion_cli.mapping.free_space import FreeSpaceBuilder

    rng = np.random.default_rng(2)
    d = rng.normal(size=(3000, 3))
    ends = 40.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    walk, rays = raymarch.crossed_voxels, []

    def counted(origin, e, *args):
        rays.append(len(e))
        return walk(origin, e, *args)

    monkeypatch.setattr(raymarch, "crossed_voxels", counted)
    fine = FreeSpaceBuilder(voxel=0.05)
    fine.add(np.zeros(3), ends)
    per_ray = 2 * 40.0 / 0.05 + 1
    assert max(rays) * per_ray <= free_space._VOXELS_PER_CHUNK < len(ends) * per_ray
    monkeypatch.setattr(free_space, "_VOXELS_PER_CHUNK", 1 << 40)  # one chunk, as before
    whole = FreeSpaceBuilder(voxel=0.05)
    whole.add(np.zeros(3), ends)
    np.testing.assert_array_equal(fine.result().keys, whole.result().keys)


def test_learned_view_grid_of_gigabytes_is_refused():
    with pytest.raises(InputError, match="pixels"):
        get_detector("chamelion", fov_res="0.001")
