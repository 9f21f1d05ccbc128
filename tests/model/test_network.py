"""The change network: shapes, slicing back to points, the map cache, BN folding, a tiny overfit, losses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from chamelion_cli.errors import InputError
from chamelion_cli.model.inference import MapCache, predict_points
from chamelion_cli.model.losses import LossConfig, change_loss, confidence_target, cross_domain_distances
from chamelion_cli.model.network import ChangeNet, ChangeNetConfig, build_batch, build_input
from chamelion_cli.model.sparse import ops

SMALL = ChangeNetConfig(widths_down=(8, 16), widths_up=(16, 8), stem_width=8)


def _scene(rng: np.random.Generator, n_map: int = 3000, n_scan: int = 1200):
    """A ground patch and a wall for the map; the scan sees the same plus a new box."""
    g = np.c_[rng.uniform(-4, 4, (n_map, 2)), rng.normal(0, 0.01, n_map)]
    wall = np.c_[rng.uniform(-4, 4, n_map // 3), np.full(n_map // 3, 3.0), rng.uniform(0, 2, n_map // 3)]
    map_pts = np.concatenate([g, wall]).astype(np.float32)
    sg = np.c_[rng.uniform(-4, 4, (n_scan, 2)), rng.normal(0, 0.01, n_scan)]
    box = np.c_[rng.uniform(0.5, 1.5, (300, 2)), rng.uniform(0, 1, 300)]
    scan = np.concatenate([sg, box]).astype(np.float32)
    scan_labels = np.r_[np.zeros(n_scan, np.int64), np.ones(300, np.int64)]
    map_labels = np.zeros(len(map_pts), np.int64)
    map_labels[(map_pts[:, 1] > 2.9) & (map_pts[:, 0] > 2)] = 2  # part of the wall is gone
    return scan, map_pts, scan_labels, map_labels


def _randomize_bn(net: torch.nn.Module, seed: int = 0) -> None:
    g = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)


def test_default_size_and_output_shapes(rng):
    net = ChangeNet()
    assert net.config.decoder_convs == (2, 2, 2, 2)  # a residual block in every decoder stage
    assert 1.80e6 < net.num_parameters() < 1.90e6  # the authors' ~1.85 M
    light = ChangeNet(ChangeNetConfig(decoder_convs=(1, 1, 1, 0)))
    assert light.num_parameters() < 0.8 * net.num_parameters()
    scan, mp, _, _ = _scene(rng)
    inp = build_input(scan, mp, 0.1)
    n_scan_vox = len(np.unique(np.floor((scan - inp.origin) / 0.1).astype(int), axis=0))
    n_map_vox = len(np.unique(np.floor((mp - inp.origin) / 0.1).astype(int), axis=0))
    assert inp.n_map == n_map_vox and inp.num_voxels == n_map_vox + n_scan_vox
    assert (inp.tensor.coords.coords[: inp.n_map, 4] == -1).all()
    assert (inp.tensor.coords.coords[inp.n_map :, 4] == 0).all()
    net.eval()
    with torch.no_grad():
        out = ChangeNet(SMALL).eval()(inp)
    assert out.logits.shape == (inp.num_voxels, 3)
    assert out.confidence.shape == (inp.num_voxels,)
    assert ((out.confidence >= 0) & (out.confidence <= 1)).all()


def test_slicing_back_to_points_and_cache_path_match(rng):
    scan, mp, _, _ = _scene(rng)
    net = ChangeNet(SMALL).eval()
    _randomize_bn(net)
    plain = predict_points(net, scan, mp)
    assert plain.scan_probs.shape == (len(scan), 3) and plain.map_probs.shape == (len(mp), 3)
    assert plain.scan_confidence.shape == (len(scan),) and plain.map_confidence.shape == (len(mp),)
    np.testing.assert_allclose(plain.scan_probs.sum(1), 1.0, rtol=1e-5)
    # Points in one voxel get that voxel's outputs.
    inp = build_input(scan, mp, 0.1)
    si = inp.scan_index.numpy()
    first = {}
    for i, v in enumerate(si):
        first.setdefault(v, i)
    same = np.array([first[v] for v in si])
    np.testing.assert_array_equal(plain.scan_probs, plain.scan_probs[same])
    # Folded batch norm and the cached map half give the same predictions.
    fused = net.fused()
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in fused.modules())
    cache = MapCache(fused, mp)
    for pred in (predict_points(fused, scan, mp), predict_points(fused, scan, cache)):
        np.testing.assert_allclose(pred.scan_probs, plain.scan_probs, atol=1e-5)
        np.testing.assert_allclose(pred.map_probs, plain.map_probs, atol=1e-5)
        np.testing.assert_allclose(pred.map_confidence, plain.map_confidence, atol=1e-5)
        np.testing.assert_allclose(pred.scan_confidence, plain.scan_confidence, atol=1e-5)
    # A second frame against the same cache works (only the scan side is rebuilt).
    moved = scan + np.float32([0.3, -0.2, 0.0])
    np.testing.assert_allclose(
        predict_points(fused, moved, cache).scan_p_change,
        predict_points(net, moved, mp).scan_p_change,
        atol=1e-5,
    )
    assert cache.num_map_voxels == inp.n_map


@pytest.mark.parametrize("convs", [(1, 0), (0, 1), (2, 0)])
def test_light_decoder_stages_cache_path_matches(rng, convs):
    # Light stages change which kernel maps MapCache prebuilds (none at the finest stride when the
    # last stage is a domain-axis conv): the cached path must still equal the plain one.
    scan, mp, _, _ = _scene(rng)
    net = ChangeNet(
        ChangeNetConfig(widths_down=(8, 16), widths_up=(16, 8), stem_width=8, decoder_convs=convs)
    )
    net.eval()
    _randomize_bn(net)
    plain = predict_points(net, scan, mp)
    fused = net.fused()
    cache = MapCache(fused, mp)
    cached = predict_points(fused, scan, cache)
    np.testing.assert_allclose(cached.scan_probs, plain.scan_probs, atol=1e-5)
    np.testing.assert_allclose(cached.map_probs, plain.map_probs, atol=1e-5)
    # The finest-stride block-kernel map is built per frame only when a finest stage convolves with it.
    finest = cache.input(scan).tensor.coords
    assert (("sub", net.config.block_kernel) in finest.cache) == (convs[-1] > 0)


def test_config_from_old_checkpoint_means_residual_decoder():
    d = SMALL.to_dict()
    assert d["decoder_convs"] == [2, 2]
    del d["decoder_convs"]  # checkpoints written before the option existed
    assert ChangeNetConfig.from_dict(d).decoder_convs == (2, 2)
    with pytest.raises(ValueError, match="decoder_convs"):
        ChangeNetConfig(widths_down=(8, 16), widths_up=(16, 8), decoder_convs=(3, 1))
    with pytest.raises(ValueError, match="decoder_convs"):
        ChangeNetConfig(widths_down=(8, 16), widths_up=(16, 8), decoder_convs=(1,))


def test_training_mode_network_refused_for_inference(rng):
    scan, mp, _, _ = _scene(rng, 300, 100)
    net = ChangeNet(SMALL)  # training mode: batch norm would use this frame's statistics
    with pytest.raises(ValueError, match="eval-mode"):
        predict_points(net, scan, mp)
    with pytest.raises(ValueError, match="eval-mode"):
        MapCache(net, mp)


def test_empty_scan_against_cache(rng):
    _, mp, _, _ = _scene(rng)
    net = ChangeNet(SMALL).fused()
    pred = predict_points(net, np.zeros((0, 3), np.float32), MapCache(net, mp))
    assert pred.scan_probs.shape == (0, 3) and pred.map_probs.shape == (len(mp), 3)


def test_bad_points_raise_input_error():
    net = ChangeNet(SMALL).eval()
    good = np.zeros((10, 3), np.float32)
    with pytest.raises(InputError, match="NaN"):
        build_input(np.full((3, 3), np.nan), good)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        build_input(np.zeros((3, 2)), good)
    far = np.array([[0, 0, 0], [20000.0, 0, 0]], np.float32)
    with pytest.raises(InputError, match="re-centre"):
        predict_points(net, far, good)


def test_tiny_overfit_lowers_the_loss(rng):
    torch.manual_seed(0)
    scan, mp, sl, ml = _scene(rng, 1500, 600)
    d_scan, d_map = cross_domain_distances(scan, mp)
    net = ChangeNet(SMALL)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    cfg = LossConfig(conf_samples=256, alpha=1.0)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(12):
        inp = build_input(scan, mp, 0.1)
        out = net(inp)
        terms = change_loss(out, inp, sl, ml, d_scan, d_map, cfg, generator=gen)
        opt.zero_grad()
        terms.total.backward()
        opt.step()
        losses.append(float(terms.total.detach()))
    assert losses[-1] < 0.5 * losses[0]
    assert all(math.isfinite(v) for v in losses)


def test_confidence_target_follows_the_paper():
    d = torch.tensor([0.0, 0.1, 0.2, 0.5, 2.999, 3.0, 10.0, float("inf")])
    c = confidence_target(d, tau_vox=0.1, decay=10.0, tau_ocl=3.0)
    expect = [1.0, 1.0, math.exp(-1.0), math.exp(-4.0), math.exp(-28.99), 0.0, 0.0, 0.0]
    torch.testing.assert_close(c, torch.tensor(expect), rtol=1e-5, atol=1e-12)


def test_cross_domain_distances_brute_force(rng):
    a = rng.uniform(0, 5, (200, 3)).astype(np.float32)
    b = rng.uniform(0, 5, (150, 3)).astype(np.float32)
    da, db = cross_domain_distances(a, b)
    full = np.linalg.norm(a[:, None] - b[None], axis=2)
    np.testing.assert_allclose(da, full.min(1), rtol=1e-5)
    np.testing.assert_allclose(db, full.min(0), rtol=1e-5)


def test_loss_options_and_ignored_labels(rng):
    scan, mp, sl, ml = _scene(rng, 600, 300)
    net = ChangeNet(SMALL).eval()
    inp = build_input(scan, mp, 0.1)
    with torch.no_grad():
        out = net(inp)
    d_scan, d_map = cross_domain_distances(scan, mp)
    base = change_loss(out, inp, sl, ml, d_scan, d_map, LossConfig(conf_samples=None))
    logits = torch.cat([out.logits[inp.scan_index], out.logits[inp.map_index]])
    target = torch.from_numpy(np.r_[sl, ml])
    assert base.cls == pytest.approx(float(torch.nn.functional.cross_entropy(logits, target)), rel=1e-5)
    dist = torch.from_numpy(np.r_[d_scan, d_map])
    conf = torch.cat([out.confidence[inp.scan_index], out.confidence[inp.map_index]])
    want_conf = float(((conf - confidence_target(dist)) ** 2).mean())
    assert base.conf == pytest.approx(want_conf, rel=1e-5)
    assert float(base.total) == pytest.approx(base.cls + 0.01 * base.conf, rel=1e-6)
    # Focal term lowers the loss of well-classified points; class weights follow torch's definition.
    focal = change_loss(out, inp, sl, ml, d_scan, d_map, LossConfig(focal_gamma=2.0))
    assert focal.cls < base.cls
    w = (1.0, 5.0, 3.0)
    weighted = change_loss(out, inp, sl, ml, d_scan, d_map, LossConfig(class_weights=w))
    ref = torch.nn.functional.cross_entropy(logits, target, weight=torch.tensor(w))
    assert weighted.cls == pytest.approx(float(ref), rel=1e-5)
    # High-dynamic (251) and unknown (255) points are ignored.
    sl2 = sl.copy()
    sl2[:50] = 251
    ml2 = ml.copy()
    ml2[:20] = 255
    ign = change_loss(out, inp, sl2, ml2, d_scan, d_map, LossConfig(conf_samples=None))
    keep = torch.from_numpy(np.r_[sl2, ml2] < 3)
    ref = torch.nn.functional.cross_entropy(logits[keep], target[keep])
    assert ign.cls == pytest.approx(float(ref), rel=1e-5)
    with pytest.raises(ValueError):
        change_loss(out, inp, sl[:-1], ml, d_scan, d_map)


def test_training_step_identical_for_1_and_2_threads(rng):
    scan, mp, _, _ = _scene(rng, 4000, 1500)
    results = []
    before = torch.get_num_threads()
    try:
        for threads in (1, 2, 2):
            torch.set_num_threads(threads)
            torch.manual_seed(0)
            net = ChangeNet(SMALL)
            out = net(build_input(scan, mp, 0.1))
            (out.logits.square().sum() + out.confidence.sum()).backward()
            results.append(
                [out.logits.detach(), out.confidence.detach()] + [p.grad for p in net.parameters()]
            )
    finally:
        torch.set_num_threads(before)
    for a, b, c in zip(*results, strict=True):
        assert torch.equal(a, b) and torch.equal(b, c)


def test_batch_of_two_equals_each_sample_alone(rng):
    a_scan, a_map, _, _ = _scene(rng, 1500, 600)
    b_scan, b_map, _, _ = _scene(rng, 1200, 500)
    b_scan, b_map = b_scan + np.float32([100.0, 50.0, 0.0]), b_map + np.float32([100.0, 50.0, 0.0])
    net = ChangeNet(SMALL).eval()
    _randomize_bn(net, 1)
    with torch.no_grad():
        batch = build_batch([(a_scan, a_map), (b_scan, b_map)])
        out = net(batch)
        alone = [build_input(a_scan, a_map), build_input(b_scan, b_map)]
        outs = [net(i) for i in alone]
    assert batch.num_voxels == sum(i.num_voxels for i in alone)
    assert set(batch.tensor.coords.coords[:, 0].tolist()) == {0, 1}
    ns = len(a_scan)
    nm = len(a_map)
    for sl, ml, inp, o in (
        (slice(0, ns), slice(0, nm), alone[0], outs[0]),
        (slice(ns, None), slice(nm, None), alone[1], outs[1]),
    ):
        torch.testing.assert_close(
            out.logits[batch.scan_index[sl]], o.logits[inp.scan_index], atol=1e-5, rtol=1e-5
        )
        torch.testing.assert_close(
            out.confidence[batch.map_index[ml]], o.confidence[inp.map_index], atol=1e-5, rtol=1e-5
        )


def test_training_after_inference_in_the_same_process(rng):
    # the engine reuses scratch buffers; one made under inference_mode must not leak into training
    scan, mp, sl, ml = _scene(rng, 800, 300)
    d_scan, d_map = cross_domain_distances(scan, mp)
    net = ChangeNet(SMALL)
    net.eval()
    previous = ops._backend
    ops.set_backend("torch")  # the fused numba kernel would bypass the scratch buffers
    try:
        before = predict_points(net, scan, mp)  # runs under torch.inference_mode()
    finally:
        ops.set_backend(previous)
    net.train()
    inp = build_input(scan, mp, 0.1)
    terms = change_loss(net(inp), inp, sl, ml, d_scan, d_map, LossConfig(conf_samples=64))
    terms.total.backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert before.scan_probs.shape == (len(scan), 3)
