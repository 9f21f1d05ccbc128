"""Sparse ops against dense references (conv3d / conv_transpose3d and a direct 4D loop)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from chamelion_cli.model.sparse import (
    Coords,
    DownConv,
    SparseTensor,
    SubmConv,
    UpConv,
    cat,
    down_kernel_map,
    kernel_offsets,
    pack,
    quantize,
    quantize_points,
    sparse_conv,
    sparse_conv_naive,
    submanifold_kernel_map,
    unpack,
    up_kernel_map,
)

D = 7  # dense grid edge for the references


def _dense(x: SparseTensor, channels: int, size: int) -> torch.Tensor:
    """Differentiable dense (1, C, size, size, size) grid of a t=0 sparse tensor (stride-divided)."""
    c = x.coords.coords
    s = x.stride
    flat = (c[:, 1] // s * size + c[:, 2] // s) * size + c[:, 3] // s
    grid = x.feats.new_zeros((size**3, channels)).index_add(0, flat, x.feats)
    return grid.t().reshape(1, channels, size, size, size)


def _at_sites(dense: torch.Tensor, coords: Coords) -> torch.Tensor:
    c = coords.coords
    s = coords.stride
    return dense[0][:, c[:, 1] // s, c[:, 2] // s, c[:, 3] // s].t()


def _dense_weight(weight: torch.Tensor, kernel: tuple[int, ...], cin: int, cout: int) -> torch.Tensor:
    """(K, Cin, Cout) sparse weight -> conv3d weight (Cout, Cin, kx, ky, kz) for kt = 1."""
    return weight.reshape(*kernel[:3], cin, cout).permute(4, 3, 0, 1, 2)


def _features(n: int, c: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, c, generator=g, dtype=torch.float64).requires_grad_(True)


@pytest.mark.parametrize("kernel", [(3, 3, 3, 1), (5, 5, 5, 1), (3, 1, 5, 1), (2, 2, 2, 1), (1, 1, 1, 1)])
def test_submanifold_matches_conv3d_forward_and_grad(make_coords, kernel):
    coords = make_coords(160, D)
    x = SparseTensor(_features(len(coords), 3), coords)
    conv = SubmConv(3, 4, kernel).double()
    y = conv(x)
    w = _dense_weight(conv.weight, kernel, 3, 4)
    dense = _dense(x, 3, D)
    if kernel[0] % 2:
        ref = F.conv3d(dense, w, padding=[k // 2 for k in kernel[:3]])
    else:  # even kernels read offsets 0..k-1: pad on the high side only
        ref = F.conv3d(F.pad(dense, (0, 1, 0, 1, 0, 1)), w)
    ref = _at_sites(ref, coords)
    torch.testing.assert_close(y.feats, ref, rtol=1e-10, atol=1e-10)
    g = torch.randn_like(ref)
    gx, gw = torch.autograd.grad((y.feats * g).sum(), (x.feats, conv.weight))
    rx, rw = torch.autograd.grad((ref * g).sum(), (x.feats, conv.weight))
    torch.testing.assert_close(gx, rx)
    torch.testing.assert_close(gw, rw)


def _loop_reference(feats, coords_rows, weight, kernel, out_rows, stride=1):
    """Direct loop: out[c] = sum_k x[c + o_k * stride] @ W_k (differentiable)."""
    index = {tuple(r): i for i, r in enumerate(coords_rows.tolist())}
    offs = kernel_offsets(kernel, stride).tolist()
    rows = []
    for r in out_rows.tolist():
        acc = feats.new_zeros(weight.shape[2])
        for k, o in enumerate(offs):
            j = index.get(tuple(a + b for a, b in zip(r, o, strict=True)))
            if j is not None:
                acc = acc + feats[j] @ weight[k]
        rows.append(acc)
    return torch.stack(rows)


@pytest.mark.parametrize("kernel", [(3, 3, 3, 3), (3, 3, 3, 2), (1, 3, 1, 3)])
def test_4d_submanifold_matches_loop(make_coords, kernel):
    coords = make_coords(120, 5, t_values=(-1, 0, 1))
    x = SparseTensor(_features(len(coords), 2), coords)
    conv = SubmConv(2, 3, kernel).double()
    y = conv(x)
    ref = _loop_reference(x.feats, coords.coords, conv.weight, kernel, coords.coords)
    torch.testing.assert_close(y.feats, ref)
    g = torch.randn_like(ref)
    gx, gw = torch.autograd.grad((y.feats * g).sum(), (x.feats, conv.weight))
    rx, rw = torch.autograd.grad((ref * g).sum(), (x.feats, conv.weight))
    torch.testing.assert_close(gx, rx)
    torch.testing.assert_close(gw, rw)


def test_kernel_map_equals_brute_force(make_coords):
    coords = make_coords(300, 6, t_values=(-1, 0))
    km = submanifold_kernel_map(coords, (3, 3, 3, 3))
    offs = kernel_offsets((3, 3, 3, 3))
    rows = {tuple(r): i for i, r in enumerate(coords.coords.tolist())}
    expected = set()
    for i, r in enumerate(coords.coords.tolist()):
        for k, o in enumerate(offs.tolist()):
            j = rows.get(tuple(a + b for a, b in zip(r, o, strict=True)))
            if j is not None:
                expected.add((j, i, k))
    got = set()
    for k in range(km.volume):
        s, e = km.bounds[k], km.bounds[k + 1]
        got |= {(a, b, k) for a, b in zip(km.in_idx[s:e].tolist(), km.out_idx[s:e].tolist(), strict=True)}
    assert got == expected
    assert km.num_pairs == len(expected)
    # Cached within the coordinate set: the same object comes back.
    assert submanifold_kernel_map(coords, (3, 3, 3, 3)) is km


@pytest.mark.parametrize("kernel", [(2, 2, 2, 1), (3, 3, 3, 1)])
@pytest.mark.parametrize("in_stride", [1, 2])
def test_down_conv_matches_strided_conv3d(rng, kernel, in_stride):
    xyz = rng.integers(0, D, (150, 3)) * in_stride
    rows = torch.from_numpy(np.unique(np.c_[np.zeros(150, np.int64), xyz, np.zeros(150, np.int64)], axis=0))
    base, _ = quantize(rows)
    coords = Coords(base.coords, in_stride)
    x = SparseTensor(_features(len(coords), 3), coords)
    conv = DownConv(3, 5, kernel).double()
    y = conv(x)
    assert y.stride == 2 * in_stride
    # Coarse coordinates are the floored fine ones.
    expect = torch.unique(torch.div(rows[:, 1:4], 2 * in_stride, rounding_mode="floor"), dim=0)
    got = torch.unique(y.coords.coords[:, 1:4] // (2 * in_stride), dim=0)
    assert torch.equal(expect, got)
    w = _dense_weight(conv.weight, kernel, 3, 5)
    pad = 1 if kernel[0] == 3 else 0
    ref = _at_sites(F.conv3d(_dense(x, 3, D + 1), w, stride=2, padding=pad), y.coords)
    torch.testing.assert_close(y.feats, ref)
    g = torch.randn_like(ref)
    gx, gw = torch.autograd.grad((y.feats * g).sum(), (x.feats, conv.weight))
    rx, rw = torch.autograd.grad((ref * g).sum(), (x.feats, conv.weight))
    torch.testing.assert_close(gx, rx)
    torch.testing.assert_close(gw, rw)


def test_up_conv_matches_conv_transpose3d(make_coords):
    fine = make_coords(200, 8)
    x_f = SparseTensor(torch.zeros(len(fine), 1, dtype=torch.float64), fine)
    coarse, _ = down_kernel_map(fine, (2, 2, 2, 1))
    xc = SparseTensor(_features(len(coarse), 4), coarse)
    up = UpConv(4, 3).double()
    y = up(xc, x_f)
    assert y.coords is fine
    w = up.weight.reshape(2, 2, 2, 4, 3).permute(3, 4, 0, 1, 2)
    ref = _at_sites(F.conv_transpose3d(_dense(xc, 4, 4), w, stride=2), fine)
    torch.testing.assert_close(y.feats, ref)
    g = torch.randn_like(ref)
    gx, gw = torch.autograd.grad((y.feats * g).sum(), (xc.feats, up.weight))
    rx, rw = torch.autograd.grad((ref * g).sum(), (xc.feats, up.weight))
    torch.testing.assert_close(gx, rx)
    torch.testing.assert_close(gw, rw)
    # The up map is the transposed down map: identical pairs, roles swapped.
    _, down = down_kernel_map(fine, (2, 2, 2, 1))
    _, upm = up_kernel_map(fine, (2, 2, 2, 1))
    assert torch.equal(down.in_idx, upm.out_idx) and torch.equal(down.out_idx, upm.in_idx)


def test_gradcheck_float64(make_coords):
    coords = make_coords(40, 4, t_values=(-1, 0))
    for km in (
        submanifold_kernel_map(coords, (3, 3, 3, 3)),
        down_kernel_map(coords, (2, 2, 2, 1))[1],
        up_kernel_map(coords, (2, 2, 2, 1))[1],
    ):
        x = torch.randn(km.n_in, 2, dtype=torch.float64, requires_grad=True)
        w = torch.randn(km.volume, 2, 2, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda a, b, km=km: sparse_conv(a, b, km), (x, w), fast_mode=True)


def test_custom_backward_equals_plain_autograd(make_coords):
    coords = make_coords(400, 9, t_values=(-1, 0))
    km = submanifold_kernel_map(coords, (3, 3, 3, 3))
    x = torch.randn(len(coords), 6, dtype=torch.float64, requires_grad=True)
    w = torch.randn(81, 6, 5, dtype=torch.float64, requires_grad=True)
    g = torch.randn(len(coords), 5, dtype=torch.float64)
    a = torch.autograd.grad((sparse_conv(x, w, km) * g).sum(), (x, w))
    b = torch.autograd.grad((sparse_conv_naive(x, w, km) * g).sum(), (x, w))
    for u, v in zip(a, b, strict=True):
        torch.testing.assert_close(u, v)


def test_empty_and_single_voxel():
    empty, _ = quantize(torch.zeros((0, 5), dtype=torch.int64))
    x = SparseTensor(torch.zeros(0, 3, requires_grad=True), empty)
    conv = SubmConv(3, 4, (3, 3, 3, 3))
    y = conv(x)
    assert y.feats.shape == (0, 4)
    y.feats.sum().backward()
    assert conv.weight.grad is not None and torch.count_nonzero(conv.weight.grad) == 0
    d = DownConv(3, 2)(x)
    assert d.feats.shape == (0, 2) and len(d.coords) == 0

    one, _ = quantize(torch.tensor([[0, 3, -4, 5, 0]]))
    f = torch.randn(1, 3, requires_grad=True)
    y = conv(SparseTensor(f, one))
    centre = 40  # the (0, 0, 0, 0) offset of a 3x3x3x3 kernel
    torch.testing.assert_close(y.feats, f @ conv.weight[centre])
    y.feats.sum().backward()
    torch.testing.assert_close(f.grad, conv.weight[centre].sum(1, keepdim=True).t().detach())
    dn = DownConv(3, 2)(SparseTensor(f, one))
    assert dn.coords.coords.tolist() == [[0, 2, -4, 4, 0]]


def _det_run(coords: Coords, seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(len(coords), 16, generator=g).requires_grad_(True)
    w = (torch.randn(81, 16, 16, generator=g) * 0.1).requires_grad_(True)
    km = submanifold_kernel_map(coords, (3, 3, 3, 3))
    y = sparse_conv(x, w, km)
    (y * y).sum().backward()
    return [y.detach(), x.grad, w.grad]


def test_identical_results_for_1_and_2_threads_and_run_to_run(rng):
    rows = np.unique(
        np.c_[np.zeros(15000, np.int64), rng.integers(0, 40, (15000, 3)), rng.integers(-1, 1, 15000)], axis=0
    )
    coords, _ = quantize(torch.from_numpy(rows))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _det_run(coords, 0)
        torch.set_num_threads(2)
        two = _det_run(coords, 0)
        two_again = _det_run(Coords(coords.coords.clone()), 0)
    finally:
        torch.set_num_threads(before)
    for a, b, c in zip(one, two, two_again, strict=True):
        assert torch.equal(a, b)
        assert torch.equal(b, c)


def test_pack_roundtrip_and_range():
    rows = torch.tensor([[0, -65000, 3, 65000, -1], [5, 0, 0, 0, 0], [127, 1, -1, 2, 3]])
    assert torch.equal(unpack(pack(rows)), rows)
    # Packing is linear for small offsets, and keys sort like (batch, x, y, z, t).
    o = torch.tensor([[0, 1, -1, 1, 1]])
    assert torch.equal(
        pack(rows[1:2] + o), pack(rows[1:2]) + (pack(o) - pack(torch.zeros(1, 5, dtype=torch.int64)))
    )
    with pytest.raises(ValueError, match="re-centre"):
        pack(torch.tensor([[0, 70000, 0, 0, 0]]))


def test_quantize_points_keeps_point_to_voxel_index(rng):
    pts = rng.uniform(-3, 3, (500, 3))
    coords, inv = quantize_points(pts, 0.5, t=-1)
    assert inv.shape == (500,)
    expect = np.floor(pts / 0.5).astype(np.int64)
    assert np.array_equal(coords.coords[inv, 1:4].numpy(), expect)
    assert (coords.coords[:, 4] == -1).all()
    assert len(coords) == len(np.unique(expect, axis=0))


def test_cat_linear_batchnorm_and_bf16_autocast(make_coords):
    from chamelion_cli.model.sparse import BatchNorm, Linear, ReLU

    coords = make_coords(200, 8)
    a = SparseTensor(torch.randn(len(coords), 3), coords)
    b = SparseTensor(torch.randn(len(coords), 2), coords)
    c = cat(a, b)
    assert c.feats.shape == (len(coords), 5)
    torch.testing.assert_close(c.feats[:, 3:], b.feats)
    y = ReLU()(BatchNorm(4)(Linear(5, 4)(c)))
    assert (y.feats >= 0).all() and y.feats.shape == (len(coords), 4)
    other, _ = quantize(torch.zeros((1, 5), dtype=torch.int64))
    with pytest.raises(ValueError):
        cat(a, SparseTensor(torch.zeros(1, 3), other))
    conv = SubmConv(3, 4, (3, 3, 3, 1))
    ref = conv(a).feats
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = conv(SparseTensor(a.feats.bfloat16(), coords)).feats
    torch.testing.assert_close(low.float(), ref, rtol=0.05, atol=0.05)


def test_offsets_order_matches_dense_layout():
    offs = kernel_offsets((3, 3, 3, 1))
    assert offs.shape == (27, 5)
    assert offs[0].tolist() == [0, -1, -1, -1, 0] and offs[13].tolist() == [0, 0, 0, 0, 0]
    assert [tuple(o) for o in offs[:, 1:4].tolist()] == list(itertools.product((-1, 0, 1), repeat=3))
    assert kernel_offsets((2, 2, 2, 1), stride=4)[-1].tolist() == [0, 4, 4, 4, 0]


def test_fused_numba_kernel_matches_torch_path(make_coords):
    from chamelion_cli.model.sparse import fused
    from chamelion_cli.model.sparse.ops import get_backend, set_backend

    if not fused.available():
        pytest.skip("numba not installed")
    coords = make_coords(500, 10, t_values=(-1, 0))
    km = submanifold_kernel_map(coords, (3, 3, 3, 3))
    g = torch.Generator().manual_seed(5)
    x = torch.randn(len(coords), 6, generator=g)
    w = torch.randn(81, 6, 8, generator=g)
    bias = torch.randn(8, generator=g)
    before = get_backend()
    try:
        set_backend("torch")
        ref = sparse_conv(x, w, km, bias)
        set_backend("numba")
        got = sparse_conv(x, w, km, bias)
        # A composite map (blocks over row ranges, as the map cache builds) gives the same too.
        _, dkm = down_kernel_map(coords, (2, 2, 2, 1))
        set_backend("torch")
        dref = sparse_conv(x, w[:8], dkm)
        set_backend("numba")
        dgot = sparse_conv(x, w[:8], dkm)
        torch.set_num_threads(2)
        again = sparse_conv(x, w, km, bias)
    finally:
        set_backend(before)
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(dgot, dref, rtol=1e-5, atol=1e-5)
    assert torch.equal(got, again)  # thread count does not change the bits
    with pytest.raises(ValueError):
        set_backend("fast")


def test_deterministic_batchnorm_and_linear_match_torch():
    from chamelion_cli.model.sparse import BatchNorm, Linear

    g = torch.Generator().manual_seed(7)
    feats = torch.randn(3000, 5, generator=g, dtype=torch.float64) * 3 + 1
    coords, _ = quantize(
        torch.cat(
            [
                torch.zeros(3000, 1, dtype=torch.int64),
                torch.arange(3000)[:, None],
                torch.zeros(3000, 3, dtype=torch.int64),
            ],
            1,
        )
    )
    x = SparseTensor(feats.clone().requires_grad_(True), coords)
    ours = BatchNorm(5).double()
    ref = torch.nn.BatchNorm1d(5).double()
    with torch.no_grad():
        for m in (ours, ref):
            m.weight.copy_(torch.linspace(0.5, 1.5, 5))
            m.bias.copy_(torch.linspace(-1, 1, 5))
    xr = feats.clone().requires_grad_(True)
    y, yr = ours(x).feats, ref(xr)
    torch.testing.assert_close(y, yr)
    w = torch.randn(3000, 5, generator=g, dtype=torch.float64)
    a = torch.autograd.grad((y * w).sum(), (x.feats, ours.weight, ours.bias))
    b = torch.autograd.grad((yr * w).sum(), (xr, ref.weight, ref.bias))
    for u, v in zip(a, b, strict=True):
        torch.testing.assert_close(u, v)
    torch.testing.assert_close(ours.running_mean, ref.running_mean)
    torch.testing.assert_close(ours.running_var, ref.running_var)
    lin = Linear(5, 3).double()
    out = lin(x).feats
    torch.testing.assert_close(out, torch.nn.functional.linear(x.feats, lin.weight, lin.bias))
    a = torch.autograd.grad(out.square().sum(), (x.feats, lin.weight, lin.bias))
    b = torch.autograd.grad(
        torch.nn.functional.linear(x.feats, lin.weight, lin.bias).square().sum(),
        (x.feats, lin.weight, lin.bias),
    )
    for u, v in zip(a, b, strict=True):
        torch.testing.assert_close(u, v)


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_compiled_search_gives_the_torch_search_pieces(make_coords, rng, stride):
    from chamelion_cli.model.sparse import search_numba
    from chamelion_cli.model.sparse.kernel_map import search_pieces

    if not search_numba.available():
        pytest.skip("numba not installed")
    fine = make_coords(900, 12, t_values=(-1, 0))
    ref = fine if stride == 1 else fine.downsample(stride)[0]
    # sorted and shuffled queries: another coordinate set's keys (stride 1) or the set's own
    q_sorted = make_coords(500, 12, t_values=(0,)).keys if stride == 1 else ref.keys
    perm = torch.randperm(len(q_sorted), generator=torch.Generator().manual_seed(3))
    queries = [q_sorted, q_sorted[perm]]
    offs = kernel_offsets((3, 3, 3, 3), stride)
    for q in queries:
        for select in (None, offs[:, 4] == -1):
            a = search_pieces(q, ref, offs, select=select, engine="torch")
            b = search_pieces(q, ref, offs, select=select, engine="numba")
            assert a.keys() == b.keys() and len(a) > 3
            for k in a:
                assert torch.equal(a[k][0], b[k][0]) and torch.equal(a[k][1], b[k][1]), k
                assert bool((b[k][1][1:] > b[k][1][:-1]).all())  # ascending query order
    with pytest.raises(ValueError):
        search_pieces(q_sorted, ref, offs, engine="cuda-magic")
