"""Kernel maps: for each kernel offset, the (input row, output row) pairs a convolution connects.

Convention (as in MinkowskiEngine): output site ``c`` gathers input site ``c + o * s`` for every
offset ``o`` of the kernel, ``s`` the input stride in ``x, y, z`` (``t`` is never strided). Per axis
an odd kernel size ``k`` spans offsets ``-(k//2) .. k//2``; an even one ``0 .. k-1`` (so a kernel-2
stride-2 down-sampling reads the 2x2x2 block of fine voxels below each coarse voxel). Offsets are
ordered x-major, t fastest, which is the order of a dense ``conv3d`` weight's ``(kx, ky, kz)``.

Search: both the queries ``key + delta`` and the reference keys are sorted and packed linearly, so
the offsets that differ only in ``z, t`` (one "column" ``(dx, dy)``) fall into one contiguous key
range. One pair of ``searchsorted`` calls per column finds every candidate in it; a small table maps
the key difference back to the offset. Submanifold maps search only half the columns and mirror
the rest (offset ``-o`` pairs are offset ``o`` pairs with input and output swapped). On CPU the
same column walk runs as one compiled loop (:mod:`~chamelion_cli.model.sparse.search_numba`),
which gives the same pairs in the same order without the per-call overhead of small tensor ops.
"""

from __future__ import annotations

import itertools
import warnings
from typing import cast

import numpy as np
import torch

from chamelion_cli.model.sparse.coords import _MULT, Coords, key_delta

__all__ = [
    "KernelMap",
    "assemble",
    "down_kernel_map",
    "kernel_offsets",
    "mirrored",
    "search_pieces",
    "submanifold_kernel_map",
    "up_kernel_map",
]

KernelSize = tuple[int, int, int, int]


def _axis_offsets(k: int) -> list[int]:
    return list(range(-(k // 2), k // 2 + 1)) if k % 2 else list(range(k))


def kernel_offsets(kernel: KernelSize, stride: int = 1, device: torch.device | str = "cpu") -> torch.Tensor:
    """(K, 5) coordinate offsets (batch offset 0) of a kernel at input stride ``stride``."""
    rows = [
        (0, ox * stride, oy * stride, oz * stride, ot)
        for ox, oy, oz, ot in itertools.product(*(_axis_offsets(k) for k in kernel))
    ]
    return torch.tensor(rows, dtype=torch.int64, device=device).reshape(-1, 5)


class KernelMap:
    """The pairs of one convolution, grouped by kernel offset, with the scatter matrices.

    ``in_idx[p]``/``out_idx[p]`` are the input and output rows of pair ``p``; pairs of offset ``k``
    are ``bounds[k]:bounds[k+1]``. The scatter (sum of pair products into output rows) is a CSR
    sparse-matrix product: on this CPU it measured ~10x faster than ``index_add_``, and each output
    row is summed by one thread in a fixed order, so results do not depend on the thread count.
    """

    def __init__(
        self, in_idx: torch.Tensor, out_idx: torch.Tensor, bounds: list[int], n_in: int, n_out: int
    ) -> None:
        self.in_idx = in_idx
        self.out_idx = out_idx
        self.bounds = bounds
        self.n_in = int(n_in)
        self.n_out = int(n_out)
        # Cached layouts by (kind, side or dtype): CSR matrices, row orders, fused-kernel arrays.
        self._csr: dict[tuple[str, str | torch.dtype], object] = {}
        # A composite map is a list of (map, first input row, first output row) blocks; see compose().
        self.parts: list[tuple[KernelMap, int, int]] | None = None

    @staticmethod
    def compose(parts: list[tuple[KernelMap, int, int]], n_in: int, n_out: int) -> KernelMap:
        """A map made of blocks ``(map, in_start, out_start)`` over contiguous row ranges.

        Used where some blocks are cached and others are rebuilt (the prior-map side of a frame
        is fixed while the scan side changes): each block keeps its own scatter matrices.
        """
        vols = {p[0].volume for p in parts}
        if len(vols) != 1:
            raise ValueError("compose: all parts need the same kernel volume")
        empty = torch.zeros(0, dtype=torch.int64)
        km = KernelMap(empty, empty, [0] * (vols.pop() + 1), n_in, n_out)
        km.parts = list(parts)
        return km

    @property
    def num_pairs(self) -> int:
        """Total number of pairs."""
        if self.parts is not None:
            return sum(p[0].num_pairs for p in self.parts)
        return int(self.in_idx.shape[0])

    @property
    def volume(self) -> int:
        """Number of kernel offsets."""
        return len(self.bounds) - 1

    def transposed(self) -> KernelMap:
        """The same pairs with input and output swapped (the map of the transposed convolution)."""
        if self.parts is not None:
            return KernelMap.compose(
                [(p.transposed(), o0, i0) for p, i0, o0 in self.parts], self.n_out, self.n_in
            )
        t = KernelMap(self.out_idx, self.in_idx, self.bounds, self.n_out, self.n_in)
        for (a, b), m in self._csr.items():
            if a == "order":
                t._csr[(a, "in" if b == "out" else "out")] = m
            elif a in ("in", "out"):
                t._csr[("in" if a == "out" else "out", b)] = m
        return t

    def row_order(self, side: str = "out") -> tuple[torch.Tensor, torch.Tensor]:
        """CSR layout over output (or input) rows: row pointers and the pair order (cached).

        Pairs of one row keep their pair order, so sums run in a fixed order. Every offset has at
        most one pair per row (keys are unique), so a counting pass per offset replaces a sort.
        """
        hit = cast("tuple[torch.Tensor, torch.Tensor] | None", self._csr.get(("order", side)))
        if hit is None:
            rows, n = (self.out_idx, self.n_out) if side == "out" else (self.in_idx, self.n_in)
            dev = rows.device
            crow = torch.zeros(n + 1, dtype=torch.int64, device=dev)
            if rows.numel():
                crow[1:] = torch.cumsum(torch.bincount(rows, minlength=n), 0)
            col = torch.empty(rows.shape[0], dtype=torch.int64, device=dev)
            fill = crow[:-1].clone()
            b = self.bounds
            for k in range(self.volume):
                s, e = b[k], b[k + 1]
                if e > s:
                    r = rows[s:e]
                    col[fill[r]] = torch.arange(s, e, device=dev)
                    fill[r] += 1
            hit = (crow, col)
            self._csr[("order", side)] = hit
        return hit

    def _matrix(self, side: str, dtype: torch.dtype) -> torch.Tensor:
        m = cast("torch.Tensor | None", self._csr.get((side, dtype)))
        if m is None:
            crow, col = self.row_order(side)
            n = crow.shape[0] - 1
            vals = torch.ones(col.shape[0], dtype=dtype, device=col.device)
            with warnings.catch_warnings():
                # "Sparse CSR tensor support is in beta state": the CSR @ dense product used here
                # is the stable, MKL-backed part.
                warnings.simplefilter("ignore", UserWarning)
                m = torch.sparse_csr_tensor(crow, col, vals, size=(n, col.shape[0]), check_invariants=False)
            self._csr[(side, dtype)] = m
        return m

    def _scatter(self, side: str, values: torch.Tensor) -> torch.Tensor:
        n = self.n_out if side == "out" else self.n_in
        if values.shape[0] == 0 or n == 0:
            return values.new_zeros((n, values.shape[1]))
        if values.dtype in (torch.float32, torch.float64):
            return self._matrix(side, values.dtype) @ values
        # Half types: the CPU sparse product is float32/float64-only; sum in float32.
        return (self._matrix(side, torch.float32) @ values.float()).to(values.dtype)

    def scatter_out(self, values: torch.Tensor) -> torch.Tensor:
        """Sum per-pair rows (P, C) into output rows (n_out, C)."""
        return self._scatter("out", values)

    def scatter_in(self, values: torch.Tensor) -> torch.Tensor:
        """Sum per-pair rows (P, C) into input rows (n_in, C) (the backward of the gather)."""
        return self._scatter("in", values)

    @staticmethod
    def from_triplets(
        in_idx: torch.Tensor, out_idx: torch.Tensor, k: torch.Tensor, volume: int, n_in: int, n_out: int
    ) -> KernelMap:
        """Group unordered (in, out, offset) triplets by offset."""
        if k.numel():
            k_sorted, perm = torch.sort(k, stable=True)
            in_idx, out_idx = in_idx[perm], out_idx[perm]
            counts = torch.bincount(k_sorted, minlength=volume)
        else:
            counts = torch.zeros(volume, dtype=torch.int64)
        bounds = [0, *torch.cumsum(counts, 0).tolist()]
        return KernelMap(in_idx.contiguous(), out_idx.contiguous(), bounds, n_in, n_out)


Pieces = dict[int, tuple[torch.Tensor, torch.Tensor]]
"""Pairs of a kernel map by offset: ``k -> (in_idx, out_idx)``."""

SEARCH_ENGINE = "auto"
"""The engine :func:`search_pieces` uses when none is given (``auto``, ``torch`` or ``numba``);
benchmarks set ``torch`` to time the baseline in the same process."""


def search_pieces(
    out_keys: torch.Tensor,
    ref: Coords,
    offsets: torch.Tensor,
    select: torch.Tensor | None = None,
    engine: str | None = None,
) -> Pieces:
    """For each offset ``k``: all (in, out) with ``ref.keys[in] == out_keys[out] + key(offsets[k])``.

    ``select`` (K,) bool limits the search to some offsets. Pairs come out grouped by offset
    (no global sort: a per-column mask over a handful of offsets is cheaper), in ascending ``out``
    order within an offset. ``engine``: ``torch`` (tensor ops, any device), ``numba`` (one compiled
    loop, CPU; :mod:`~chamelion_cli.model.sparse.search_numba`) or ``auto`` (numba for CPU tensors
    when it imports); None: :data:`SEARCH_ENGINE`. Both engines give the same pieces.
    """
    pieces: Pieces = {}
    dev = out_keys.device
    if out_keys.numel() == 0 or len(ref) == 0 or offsets.shape[0] == 0:
        return pieces
    sk, order = ref.sorted_keys()
    identity = ref.sorted_is_identity
    n_ref = sk.shape[0]
    zt_mult = torch.tensor(_MULT[3:], dtype=torch.int64)
    off_cpu = offsets.cpu()
    zt = (off_cpu[:, 3:] * zt_mult).sum(1)
    ks = torch.arange(off_cpu.shape[0])
    if select is not None:
        ks = ks[select.cpu()]
    columns: dict[tuple[int, int, int], list[int]] = {}
    for k in ks.tolist():
        columns.setdefault(tuple(off_cpu[k, :3].tolist()), []).append(k)
    engine = engine or SEARCH_ENGINE
    if engine == "auto":
        from chamelion_cli.model.sparse import search_numba

        engine = "numba" if dev.type == "cpu" and search_numba.available() else "torch"
    if engine == "numba":
        return _search_pieces_numba(out_keys, sk, order, identity, zt, columns)
    if engine != "torch":
        raise ValueError(f"engine must be auto, torch or numba, got {engine!r}")
    n_q = out_keys.shape[0]
    q_idx = torch.arange(n_q, device=dev)
    for col, members in columns.items():
        base = int(key_delta(torch.tensor([[*col, 0, 0]]))[0])
        mz = zt[members]
        lo, hi = int(mz.min()), int(mz.max())
        q_lo = out_keys + (base + lo)
        p_lo = torch.searchsorted(sk, q_lo)
        if hi == lo:
            # One offset in this column: a plain exact lookup.
            pc = p_lo.clamp_(max=n_ref - 1)
            hit = torch.nonzero(sk[pc] == q_lo)[:, 0]
            pos = pc[hit]
            pieces[members[0]] = (pos if identity else order[pos], hit)
            continue
        table = torch.full((hi - lo + 1,), -1, dtype=torch.int64)
        table[mz - lo] = torch.tensor(members)
        table = table.to(dev)
        # At most this many reference keys fall in one query's range: one per (z, t) present.
        dz = off_cpu[members, 3]
        window = (int(dz.max() - dz.min()) // max(ref.stride, 1) + 1) * ref.num_t_values
        if window <= 8:
            # Few candidates: read the next `window` sorted keys after the lower bound instead of
            # a second search and a ragged expansion.
            qs, ps, kks = [], [], []
            for j in range(window):
                pos = p_lo + j
                posc = pos.clamp(max=n_ref - 1)
                d = sk[posc] - q_lo
                ok = (pos < n_ref) & (d >= 0) & (d <= hi - lo)
                kk = table[d.clamp(0, hi - lo)]
                hit = torch.nonzero(ok & (kk >= 0))[:, 0]
                qs.append(hit)
                ps.append(posc[hit])
                kks.append(kk[hit])
            qi, pos, kk = torch.cat(qs), torch.cat(ps), torch.cat(kks)
            if qi.numel() == 0:
                continue
            # Keep each offset's pairs in query order (the CSR layout relies on nothing else,
            # but a fixed order keeps maps identical to the general path).
        else:
            p_hi = torch.searchsorted(sk, out_keys + (base + hi), right=True)
            cnt = p_hi - p_lo
            total = int(cnt.sum())
            if total == 0:
                continue
            qi = torch.repeat_interleave(q_idx, cnt)
            start = torch.cumsum(cnt, 0) - cnt
            pos = p_lo[qi] + (torch.arange(total, device=dev) - start[qi])
            d = sk[pos] - out_keys[qi] - (base + lo)
            kk = table[d]
            hit = torch.nonzero(kk >= 0)[:, 0]
            qi, pos, kk = qi[hit], pos[hit], kk[hit]
        if not identity:
            pos = order[pos]
        for m in members:
            sel = torch.nonzero(kk == m)[:, 0]
            if sel.numel():
                # Within one offset every query has at most one partner; window hits arrive
                # grouped by window slot, so restore query order (cheap: sel is short and
                # nearly sorted) to match the general path exactly.
                qm, pm = qi[sel], pos[sel]
                if window <= 8:
                    qm, o = torch.sort(qm)
                    pm = pm[o]
                pieces[m] = (pm, qm)
    return pieces


def _search_pieces_numba(
    out_keys: torch.Tensor,
    sk: torch.Tensor,
    order: torch.Tensor,
    identity: bool,
    zt: torch.Tensor,
    columns: dict[tuple[int, int, int], list[int]],
) -> Pieces:
    """:func:`search_pieces` on CPU through the compiled column walk (same pieces, same order)."""
    from chamelion_cli.model.sparse.search_numba import search_columns

    col_lo, col_span, col_tab, tabs = [], [], [], []
    slot_k: list[int] = []
    start = 0
    for col, members in columns.items():
        base = int(key_delta(torch.tensor([[*col, 0, 0]]))[0])
        mz = zt[members]
        lo, hi = int(mz.min()), int(mz.max())
        tab = torch.full((hi - lo + 1,), -1, dtype=torch.int64)
        tab[mz - lo] = torch.arange(len(slot_k), len(slot_k) + len(members))
        slot_k.extend(members)
        col_lo.append(base + lo)
        col_span.append(hi - lo)
        col_tab.append(start)
        tabs.append(tab)
        start += hi - lo + 1
    pos, qi, cnt = search_columns(
        sk.numpy(),
        out_keys.numpy(),
        np.asarray(col_lo, dtype=np.int64),
        np.asarray(col_span, dtype=np.int64),
        np.asarray(col_tab, dtype=np.int64),
        torch.cat(tabs).numpy(),
        len(slot_k),
    )
    pieces: Pieces = {}
    for m, k in enumerate(slot_k):
        n = int(cnt[m])
        if n:
            p = torch.from_numpy(pos[m, :n].copy())
            pieces[k] = (p if identity else order[p], torch.from_numpy(qi[m, :n].copy()))
    return pieces


def assemble(
    pieces: Pieces, volume: int, n_in: int, n_out: int, device: torch.device | str = "cpu"
) -> KernelMap:
    """A kernel map from per-offset pieces (offsets without pairs may be missing)."""
    ins, outs, bounds = [], [], [0]
    for k in range(volume):
        p = pieces.get(k)
        if p is not None:
            ins.append(p[0])
            outs.append(p[1])
            bounds.append(bounds[-1] + int(p[0].shape[0]))
        else:
            bounds.append(bounds[-1])
    if ins:
        i, o = torch.cat(ins), torch.cat(outs)
    else:
        i = o = torch.zeros(0, dtype=torch.int64, device=device)
    return KernelMap(i, o, bounds, n_in, n_out)


def mirrored(pieces: Pieces, mirror: list[int]) -> Pieces:
    """The pieces of the reversed relation: offset ``mirror[k]`` gets ``(out, in)`` of offset ``k``."""
    return {mirror[k]: (o, i) for k, (i, o) in pieces.items()}


def _mirror_index(offsets: torch.Tensor) -> torch.Tensor:
    """Index of ``-o`` for each offset ``o`` of a symmetric offset set."""
    keys = key_delta(offsets.cpu())
    sk, order = torch.sort(keys)
    pos = torch.searchsorted(sk, -keys)
    return order[pos]


def submanifold_kernel_map(coords: Coords, kernel: KernelSize) -> KernelMap:
    """Map of a stride-1 (submanifold) convolution: outputs on the input coordinates. Cached."""
    ck = ("sub", tuple(kernel))
    km = coords.cache.get(ck)
    if km is not None:
        return km
    offsets = kernel_offsets(kernel, coords.stride)
    volume = offsets.shape[0]
    dev = coords.device
    if all(k % 2 == 1 for k in kernel):
        dx, dy = offsets[:, 1], offsets[:, 2]
        positive = (dx > 0) | ((dx == 0) & (dy > 0))
        center_col = (dx == 0) & (dy == 0)
        pieces = search_pieces(coords.keys, coords, offsets.to(dev), select=positive | center_col)
        mirror = _mirror_index(offsets).tolist()
        pos_k = torch.nonzero(positive)[:, 0].tolist()
        pieces.update(mirrored({k: pieces[k] for k in pos_k if k in pieces}, mirror))
    else:
        pieces = search_pieces(coords.keys, coords, offsets.to(dev))
    km = assemble(pieces, volume, len(coords), len(coords), dev)
    coords.cache[ck] = km
    return km


def down_kernel_map(coords: Coords, kernel: KernelSize, factor: int = 2) -> tuple[Coords, KernelMap]:
    """Coarse coordinates (stride x ``factor``) and the map of a strided convolution onto them. Cached.

    Kernel equal to the stride (e.g. 2x2x2x1, stride 2) maps each fine voxel to exactly one
    coarse voxel, read directly from the down-sampling index; other kernels are searched.
    """
    ck = ("down", tuple(kernel), factor)
    hit = coords.cache.get(ck)
    if hit is not None:
        return hit
    coarse, inverse = coords.downsample(factor)
    s = coords.stride
    volume = 1
    for extent in kernel:
        volume *= extent
    if tuple(kernel[:3]) == (factor,) * 3 and kernel[3] == 1:
        rel = torch.div(coords.coords[:, 1:4] - coarse.coords[inverse, 1:4], s, rounding_mode="floor")
        k = (rel[:, 0] * factor + rel[:, 1]) * factor + rel[:, 2]
        pieces: Pieces = {}
        for kk in range(volume):
            sel = torch.nonzero(k == kk)[:, 0]
            if sel.numel():
                pieces[kk] = (sel, inverse[sel])
        km = assemble(pieces, volume, len(coords), len(coarse), coords.device)
    else:
        offsets = kernel_offsets(kernel, s).to(coords.device)
        pieces = search_pieces(coarse.keys, coords, offsets)
        km = assemble(pieces, volume, len(coords), len(coarse), coords.device)
    coords.cache[ck] = (coarse, km)
    return coarse, km


def up_kernel_map(fine: Coords, kernel: KernelSize, factor: int = 2) -> tuple[Coords, KernelMap]:
    """The coarse set of ``fine`` and the transposed-convolution map from it back onto ``fine``."""
    ck = ("up", tuple(kernel), factor)
    hit = fine.cache.get(ck)
    if hit is None:
        coarse, km = down_kernel_map(fine, kernel, factor)
        hit = (coarse, km.transposed())
        fine.cache[ck] = hit
    return hit
