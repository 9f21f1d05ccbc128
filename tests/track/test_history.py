"""The site history: per voxel, the session it first appeared in and the session it went in."""

from __future__ import annotations

import numpy as np
import pytest

from chamelion_cli.errors import InputError
from chamelion_cli.track.history import History, read_history, write_history

VOXEL = 0.1


def _points(*cells: tuple[int, int, int]) -> np.ndarray:
    """One point in the middle of each voxel ``cells`` (voxel coordinates)."""
    return (np.asarray(cells, dtype=np.float64) + 0.5) * VOXEL


def _dates(history: History, cell: tuple[int, int, int]) -> tuple[int, int]:
    centre = _points(cell)[0]
    i = int(np.flatnonzero(np.all(np.isclose(history.centres(), centre), axis=1))[0])
    return int(history.first[i]), int(history.removed[i])


def test_fold_dates_appearances_and_removals():
    a, b, c, d = (0, 0, 0), (1, 0, 0), (0, 5, 0), (3, 3, 1)
    h = History.empty(VOXEL, _points(a, b))
    h = h.fold(1, _points(a, b))
    h = h.fold(2, _points(a, c))  # b went, c appeared
    h = h.fold(3, _points(a, c, d))  # d appeared
    h = h.fold(4, _points(c, d, b))  # a went; b is back (first seen in 1, not removed any more)
    assert _dates(h, a) == (1, 4)
    assert _dates(h, b) == (1, -1)
    assert _dates(h, c) == (2, -1)
    assert _dates(h, d) == (3, -1)
    # per session: voxels the map holds, appeared in it, went in it
    assert h.summary_rows() == [(1, 2, 2, 0), (2, 2, 1, 1), (3, 3, 1, 0), (4, 3, 0, 1)]


def test_several_points_in_one_voxel_count_once_and_non_finite_points_none():
    pts = np.vstack([_points((2, 2, 2)), _points((2, 2, 2)) + 0.01, [[np.nan, 0, 0]]])
    h = History.empty(VOXEL, pts).fold(1, pts)
    assert len(h.keys) == 1 and h.summary_rows() == [(1, 1, 1, 0)]


def test_folding_out_of_order_is_refused():
    h = History.empty(VOXEL, _points((0, 0, 0))).fold(1, _points((0, 0, 0)))
    with pytest.raises(ValueError, match="cannot fold session 3"):
        h.fold(3, _points((0, 0, 0)))


def test_a_georeferenced_map_keeps_its_voxels_apart():
    # UTM-like coordinates: beyond what voxel keys reach from 0, so the history counts from an origin
    base = np.array([500_000.0, 5_400_000.0, 300.0])
    first = base + _points((0, 0, 0), (1, 0, 0), (2, 0, 0))
    h = History.empty(VOXEL, first).fold(1, first).fold(2, first[:2])
    assert np.abs(h.origin).max() > 0
    assert h.summary_rows() == [(1, 3, 3, 0), (2, 2, 0, 1)]
    np.testing.assert_allclose(np.sort(h.centres()[:, 0]), np.sort(first[:, 0]))


def test_history_round_trips_and_a_damaged_file_is_one_input_error(tmp_path):
    h = History.empty(VOXEL, _points((0, 0, 0))).fold(1, _points((0, 0, 0), (4, 0, 0)))
    h = h.fold(2, _points((4, 0, 0)))
    path = write_history(tmp_path / "history.npz", h)
    back = read_history(path)
    assert back.sessions == 2 and back.summary_rows() == h.summary_rows()
    np.testing.assert_array_equal(back.keys, h.keys)
    np.testing.assert_array_equal(back.removed, h.removed)
    csv = (tmp_path / "history.csv").read_text().splitlines()
    assert csv == ["session,voxels_present,appeared,removed", "1,2,2,0", "2,1,0,1"]
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(InputError, match="cannot read site history"):
        read_history(path)
