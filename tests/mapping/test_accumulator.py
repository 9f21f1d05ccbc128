"""Voxel index and streaming accumulation against brute-force references."""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from chamelion_cli.geometry.voxels import VoxelIndex, lookup_keys, pack_keys, packable, voxelize
from chamelion_cli.mapping.accumulator import UNLABELLED, VoxelAccumulator


def _reference(scans, voxel):
    """Dict-of-voxels reference: sum, count, scans that hit, label votes."""
    sums = defaultdict(lambda: np.zeros(3))
    counts = Counter()
    obs = defaultdict(set)
    votes = defaultdict(Counter)
    for s, (pts, labels) in enumerate(scans):
        for p, lab in zip(pts, labels, strict=True):
            k = tuple(int(v) for v in np.floor(p / voxel))
            sums[k] += p
            counts[k] += 1
            obs[k].add(s)
            votes[k][int(lab)] += 1
    return sums, counts, obs, votes


def test_voxel_index_assigns_stable_dense_ids():
    rng = np.random.default_rng(0)
    index = VoxelIndex()
    seen: dict[int, int] = {}
    for _ in range(30):
        keys = rng.integers(-5000, 5000, size=rng.integers(0, 3000))
        before = len(seen)
        ids = index.insert(keys)
        for k, i in zip(keys.tolist(), ids.tolist(), strict=True):
            assert seen.setdefault(k, i) == i  # a key keeps its id forever
        # new keys got the next dense ids, in key order
        new = sorted(k for k in set(keys.tolist()) if seen[k] >= before)
        assert [seen[k] for k in new] == list(range(before, before + len(new)))
    assert len(index) == len(seen)
    probe = np.array([*list(seen)[:50], 10**9, -(10**9)])
    expect = [seen[k] for k in list(seen)[:50]] + [-1, -1]
    assert index.lookup(probe).tolist() == expect
    by_id = index.keys_by_id()
    assert all(by_id[i] == k for k, i in seen.items())


def test_voxel_index_survives_merges():
    # More new keys than the delta threshold forces merges into the main index.
    index = VoxelIndex()
    keys = np.random.default_rng(1).permutation(300_000)
    for chunk in np.array_split(keys, 7):
        index.insert(chunk)
    ids = index.lookup(keys)
    assert np.array_equal(np.sort(ids), np.arange(300_000))
    assert np.array_equal(index.keys_by_id()[ids], keys)


def test_accumulator_matches_brute_force():
    rng = np.random.default_rng(2)
    voxel = 0.25
    scans = []
    for _ in range(6):
        n = int(rng.integers(50, 400))
        pts = rng.uniform(-2, 2, size=(n, 3))
        labels = rng.choice([0, 251, 7], size=n, p=[0.6, 0.3, 0.1])
        scans.append((pts, labels))
    acc = VoxelAccumulator(voxel, initial_capacity=16)  # small: growth is exercised too
    for s, (pts, labels) in enumerate(scans):
        acc.add(pts, labels, scan=s)
    sums, counts, obs, votes = _reference(scans, voxel)
    ids = acc.alive_ids()
    assert len(ids) == len(counts) == len(acc)
    keys = acc.voxel_keys(ids)
    ref_keys = pack_keys(np.array(list(counts)))
    order = {k: i for i, k in enumerate(ref_keys.tolist())}
    refs = list(counts)
    cent = acc.centroids(ids)
    np_counts = acc.point_counts(ids)
    np_obs = acc.observations(ids)
    maj = acc.majority_labels(ids)
    for j, key in enumerate(keys.tolist()):
        k = refs[order[key]]
        assert np_counts[j] == counts[k]
        assert np_obs[j] == len(obs[k])
        np.testing.assert_allclose(cent[j], sums[k] / counts[k], rtol=0, atol=1e-12)
        best = max(votes[k].items(), key=lambda kv: (kv[1], -kv[0]))[0]
        assert maj[j] == best
    assert acc.points_added == sum(len(p) for p, _ in scans)


def test_same_scan_twice_is_one_observation_and_removal_drops_voxels():
    acc = VoxelAccumulator(1.0)
    pts = np.array([[0.5, 0.5, 0.5], [0.6, 0.5, 0.5], [3.5, 0.5, 0.5]])
    acc.add(pts[:2], scan=4)
    acc.add(pts[2:], scan=4)
    acc.add(pts[:1], scan=4)  # a later batch from the same scan: no new observation
    acc.add(pts[:1], scan=5)
    assert sorted(acc.observations().tolist()) == [1, 2]
    assert acc.majority_labels().tolist() == [UNLABELLED, UNLABELLED]
    ids = acc.alive_ids()
    removed = acc.remove_voxels(ids[:1])
    assert removed == 1 and len(acc) == 1
    assert acc.points_removed == 4
    np.testing.assert_allclose(acc.centroids(), [[3.5, 0.5, 0.5]])


def test_float32_centroids_stay_in_their_voxel():
    # Points just below a voxel boundary: their float32 centroid would round onto it.
    acc = VoxelAccumulator(0.1)
    pts = np.array([[0.99999999, 0.2, 1.99999999], [0.99999998, 0.21, 1.99999998]])
    acc.add(pts)
    c32 = acc.centroids_f32()
    assert np.array_equal(np.floor(c32.astype(np.float64) / 0.1).astype(int), [[9, 2, 19]])


def test_observations_count_distinct_scans_even_out_of_order():
    acc = VoxelAccumulator(1.0)
    p = np.array([[0.5, 0.5, 0.5]])
    for scan in [5, 7, 6, 6, 5, 7, 200, 150, 150, 10]:
        acc.add(p, scan=scan)
    # distinct scans: 5, 6, 7, 200, 150, and 10 (136 scans behind the latest: counted as new)
    assert acc.observations().tolist() == [6]
    rng = np.random.default_rng(5)
    acc = VoxelAccumulator(1.0)
    seen = set()
    for scan in rng.permutation(np.repeat(np.arange(60), 2)):
        acc.add(p, scan=int(scan))
        seen.add(int(scan))
        assert acc.observations().tolist() == [len(seen)]


def test_one_batch_of_many_scans_equals_scan_by_scan():
    rng = np.random.default_rng(6)
    pts = rng.uniform(0, 2, size=(3000, 3))
    scans = rng.integers(0, 90, size=3000)  # beyond the 64-scan window too
    labels = rng.choice([0, 251], size=3000)
    one = VoxelAccumulator(0.5)
    one.add(pts, labels, scan=scans)
    many = VoxelAccumulator(0.5)
    for s in np.unique(scans):
        sel = scans == s
        many.add(pts[sel], labels[sel], scan=int(s))
    a, b = one.alive_ids(), many.alive_ids()
    order_a = np.argsort(one.voxel_keys(a))
    order_b = np.argsort(many.voxel_keys(b))
    np.testing.assert_allclose(one.centroids(a)[order_a], many.centroids(b)[order_b])
    assert np.array_equal(one.observations(a)[order_a], many.observations(b)[order_b])
    assert np.array_equal(one.majority_labels(a)[order_a], many.majority_labels(b)[order_b])
    # the truth: distinct scans per voxel
    keys = one.keys_of(pts)
    truth = {k: len(set(scans[keys == k].tolist())) for k in np.unique(keys).tolist()}
    assert [truth[k] for k in one.voxel_keys(a).tolist()] == one.observations(a).tolist()


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-5, 5)), min_size=1, max_size=200),
    st.sampled_from([0.05, 0.1, 0.3]),
)
def test_streamed_equals_batch_voxelize(points, voxel):
    pts = np.array(points, dtype=np.float64)
    acc = VoxelAccumulator(voxel, initial_capacity=16)
    for chunk in np.array_split(pts, 3):
        acc.add(chunk)
    batch_c, batch_n = voxelize(pts, voxel)
    ids = acc.alive_ids()
    got = sorted(zip(acc.voxel_keys(ids).tolist(), acc.point_counts(ids).tolist(), strict=True))
    from chamelion_cli.geometry.voxels import VoxelGrid

    grid = VoxelGrid(pts, voxel)
    assert got == sorted(zip(grid.keys.tolist(), batch_n.tolist(), strict=True))
    by_key = dict(zip(acc.voxel_keys(ids).tolist(), acc.centroids(ids), strict=True))
    for key, c in zip(grid.keys.tolist(), batch_c, strict=True):
        np.testing.assert_allclose(by_key[key], c, atol=1e-9)


def test_lookup_keys_finds_present_keys_and_marks_absent_ones():
    table = pack_keys(np.array([[0, 0, 0], [1, 2, 3], [-5, 4, 0]]))
    table.sort()
    query = pack_keys(np.array([[1, 2, 3], [9, 9, 9], [-5, 4, 0], [0, 0, 0], [-6, 0, 0]]))
    idx = lookup_keys(table, query)
    assert (idx >= 0).tolist() == [True, False, True, True, False]
    np.testing.assert_array_equal(table[idx[idx >= 0]], query[idx >= 0])
    assert lookup_keys(np.zeros(0, np.int64), query).tolist() == [-1] * 5
    # what pack_keys can hold: +-2^20 voxels per axis
    edge = np.array([[-(1 << 20), 0, 0], [(1 << 20) - 1, 0, 0], [1 << 20, 0, 0], [0, 0, -(1 << 20) - 1]])
    assert packable(edge).tolist() == [True, True, False, False]
    pack_keys(edge[:2])
