"""Torch-native sparse convolution: kernel maps from hashed coordinates, then gather + GEMM.

A kernel map says, for every output site and kernel offset, which input row feeds it. The
convolution gathers those rows into an (outputs, K * C_in) matrix (a missing neighbour gathers
a zero row) and multiplies once by the weight reshaped to (K * C_in, C_out). One large GEMM on
gathered rows beat K small GEMMs plus an index_add scatter on this 2-core CPU, and it needs no
scatter at all, so no atomics and no races: the backward pass gathers through the transposed
map the same way. Everything is plain torch, so it is multithreaded by torch and runs on CUDA.

Coordinates follow spconv exactly: ``indices`` are (M, 1 + D) int32, batch index first; a
strided conv's output site o receives input site i through offset k when
``i = o * stride - padding + k * dilation``; the output spatial shape is
``floor((n + 2p - d (k - 1) - 1) / s) + 1``. A submanifold conv keeps the input sites and reads
neighbour ``o + (k - (ksize - 1) / 2) * dilation``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

#: Key spaces up to this many cells are looked up through a dense table (one gather per
#: query); larger ones through binary search on sorted keys (``torch.searchsorted``).
DENSE_TABLE_LIMIT = 1 << 24
#: Upper bound on gathered elements held at once (rows * K * C); larger maps run in chunks.
GATHER_CHUNK_ELEMENTS = 1 << 23


@dataclass(frozen=True)
class ConvGeometry:
    """Kernel size, stride, padding and dilation of one conv, one entry per spatial dim."""

    kernel_size: tuple[int, ...]
    stride: tuple[int, ...]
    padding: tuple[int, ...]
    dilation: tuple[int, ...]

    @property
    def ndim(self) -> int:
        return len(self.kernel_size)

    @property
    def kernel_volume(self) -> int:
        v = 1
        for k in self.kernel_size:
            v *= k
        return v

    def output_shape(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        """Spatial shape of a strided conv's output (spconv's and torch's formula)."""
        return tuple(
            (n + 2 * p - d * (k - 1) - 1) // s + 1
            for n, k, s, p, d in zip(
                shape, self.kernel_size, self.stride, self.padding, self.dilation, strict=True
            )
        )


@dataclass(frozen=True)
class KernelMap:
    """Which input row feeds which output row through each kernel offset.

    ``nbr[o, k]`` is the input row feeding output row o through offset k, or ``num_in`` when
    there is none; ``nbr_t[i, k]`` is the output row that input row i feeds through offset k,
    or ``num_out``. Offsets are numbered row-major over the kernel, matching a weight of shape
    (C_out, *kernel_size, C_in).
    """

    in_indices: torch.Tensor  # (num_in, 1 + D) int32
    out_indices: torch.Tensor  # (num_out, 1 + D) int32
    in_shape: tuple[int, ...]
    out_shape: tuple[int, ...]
    nbr: torch.Tensor  # (num_out, K) int64
    nbr_t: torch.Tensor  # (num_in, K) int64
    geometry: ConvGeometry
    subm: bool

    @property
    def num_in(self) -> int:
        return int(self.in_indices.shape[0])

    @property
    def num_out(self) -> int:
        return int(self.out_indices.shape[0])

    @property
    def num_pairs(self) -> int:
        """Non-empty (input, output, offset) triples: the multiply-adds per channel pair."""
        return int((self.nbr < self.num_in).sum())


def kernel_offsets(kernel_size: tuple[int, ...], device: torch.device) -> torch.Tensor:
    """(K, D) int64 kernel positions in row-major order."""
    offs = list(itertools.product(*(range(k) for k in kernel_size)))
    return torch.tensor(offs, dtype=torch.int64, device=device).reshape(-1, len(kernel_size))


def _strides_of(shape: tuple[int, ...]) -> list[int]:
    strides, acc = [], 1
    for n in reversed(shape):
        strides.append(acc)
        acc *= n
    return strides[::-1]


def linear_keys(indices: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """(M,) int64 row-major key of (batch, *coords) over a grid of ``shape`` per batch item."""
    idx = indices.to(torch.int64)
    strides = _strides_of(shape)
    key = idx[:, 0] * (strides[0] * shape[0])
    for d, s in enumerate(strides):
        key = key + idx[:, 1 + d] * s
    return key


class CoordIndex:
    """Hash from (batch, *coords) to row number, built once per set of active sites.

    Small key spaces use a dense table (one gather per query); large ones binary search on
    sorted keys, which is the "hash" torch offers on every device.
    """

    def __init__(self, keys: torch.Tensor, space: int) -> None:
        self.num = int(keys.shape[0])
        rows = torch.arange(self.num, device=keys.device)
        self._table: torch.Tensor | None = None
        if space <= DENSE_TABLE_LIMIT:
            self._table = torch.full((space,), -1, dtype=torch.int64, device=keys.device)
            self._table[keys] = rows
        else:
            self._sorted, order = keys.sort()
            self._rows = rows[order]

    def lookup(self, keys: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Row of each key, -1 where the site is inactive or ``valid`` is False."""
        keys = torch.where(valid, keys, torch.zeros_like(keys))
        if self._table is not None:
            rows = _take(self._table, keys)
        elif self.num == 0:
            return torch.full_like(keys, -1)
        else:
            pos = torch.searchsorted(self._sorted, keys).clamp_(max=self.num - 1)
            rows = torch.where(_take(self._sorted, pos) == keys, _take(self._rows, pos), -1)
        return torch.where(valid, rows, -1)


def _take(src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``src[index]`` along dim 0 for any index shape; index_select is 2-3x faster here."""
    return src.index_select(0, index.reshape(-1)).reshape(*index.shape, *src.shape[1:])


def _space(shape: tuple[int, ...], batch_size: int) -> int:
    space = batch_size
    for n in shape:
        space *= n
    return space


def build_subm_map(
    indices: torch.Tensor, shape: tuple[int, ...], batch_size: int, geometry: ConvGeometry
) -> KernelMap:
    """Kernel map of a submanifold conv: outputs are the input sites, in the same order."""
    if any(k % 2 == 0 for k in geometry.kernel_size):
        raise ValueError(f"submanifold conv needs odd kernel sizes, got {geometry.kernel_size}")
    dev = indices.device
    n = int(indices.shape[0])
    k_vol = geometry.kernel_volume
    centre = [(k - 1) // 2 for k in geometry.kernel_size]
    offs = kernel_offsets(geometry.kernel_size, dev)
    keys = linear_keys(indices, shape)
    valid = torch.ones(n, k_vol, dtype=torch.bool, device=dev)
    delta_key = torch.zeros(k_vol, dtype=torch.int64, device=dev)
    for d, (size, step) in enumerate(zip(shape, _strides_of(shape), strict=True)):
        delta = (offs[:, d] - centre[d]) * geometry.dilation[d]  # (K,)
        v = indices[:, 1 + d : 2 + d].to(torch.int64) + delta  # (n, K)
        valid &= (v >= 0) & (v < size)
        delta_key += delta * step
    rows = CoordIndex(keys, _space(shape, batch_size)).lookup(keys[:, None] + delta_key, valid)
    nbr = torch.where(rows >= 0, rows, n)
    # Offset k from o reaches i exactly when offset K-1-k from i reaches o (the kernel is
    # centred), so the transposed map is the same table with offsets reversed.
    nbr_t = nbr.flip(1)
    return KernelMap(indices, indices, shape, shape, nbr, nbr_t, geometry, subm=True)


def build_strided_map(
    indices: torch.Tensor, shape: tuple[int, ...], batch_size: int, geometry: ConvGeometry
) -> KernelMap:
    """Kernel map of a regular conv: an output is active if any input in its field is."""
    out_shape = geometry.output_shape(shape)
    if any(n < 1 for n in out_shape):
        raise ValueError(
            f"sparse conv {geometry} maps spatial shape {shape} to an empty shape {out_shape}"
        )
    dev = indices.device
    n = int(indices.shape[0])
    k_vol = geometry.kernel_volume
    offs = kernel_offsets(geometry.kernel_size, dev)  # (K, D)
    g = geometry
    valid = torch.ones(n, k_vol, dtype=torch.bool, device=dev)
    out_strides = _strides_of(out_shape)
    keys = indices[:, :1].to(torch.int64) * (out_strides[0] * out_shape[0])  # (n, 1)
    for d in range(g.ndim):
        # o * stride = i + padding - k * dilation, when that divides exactly.
        num = indices[:, 1 + d : 2 + d].to(torch.int64) + (
            g.padding[d] - offs[:, d] * g.dilation[d]
        )
        o = torch.div(num, g.stride[d], rounding_mode="floor")
        valid &= (o * g.stride[d] == num) & (o >= 0) & (o < out_shape[d])
        keys = keys + o * out_strides[d]
    in_rows, k_ids = valid.nonzero(as_tuple=True)
    cand = keys.reshape(-1)[valid.reshape(-1)]  # row-major, the order of nonzero()
    uniq, inverse = _unique(cand, _space(out_shape, batch_size))
    m = int(uniq.shape[0])
    out_indices = _unlinearize(uniq, out_shape).to(torch.int32)
    nbr_t = torch.full((n, k_vol), m, dtype=torch.int64, device=dev)
    nbr_t[in_rows, k_ids] = inverse
    # Each (output, offset) has exactly one input (i = o*s - p + k*d), so no writes collide.
    nbr = torch.full((m, k_vol), n, dtype=torch.int64, device=dev)
    nbr[inverse, k_ids] = in_rows
    return KernelMap(indices, out_indices, shape, out_shape, nbr, nbr_t, geometry, subm=False)


def _unique(keys: torch.Tensor, space: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sorted unique keys and each key's position among them."""
    if space > DENSE_TABLE_LIMIT:
        return torch.unique(keys, sorted=True, return_inverse=True)
    # A dense occupancy table replaces the sort: mark, list the marks, number them.
    table = torch.zeros(space, dtype=torch.int64, device=keys.device)
    table[keys] = 1
    uniq = table.nonzero().squeeze(1)
    table[uniq] = torch.arange(uniq.shape[0], device=keys.device)
    return uniq, _take(table, keys)


def _unlinearize(keys: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    cols = []
    rest = keys
    for n in reversed(shape):
        cols.append(rest % n)
        rest = torch.div(rest, n, rounding_mode="floor")
    cols.append(rest)
    return torch.stack(cols[::-1], dim=1)


def _gather_gemm(feats: torch.Tensor, table: torch.Tensor, weight_2d: torch.Tensor) -> torch.Tensor:
    """out[r] = concat_k feats[table[r, k]] @ weight_2d, with row ``len(feats)`` reading zeros.

    ``weight_2d`` is (K * C_in, C_out). Runs in row chunks to bound the gathered matrix.
    """
    rows, k_vol = table.shape
    c_in = feats.shape[1]
    padded = torch.cat([feats, feats.new_zeros(1, c_in)])
    out = feats.new_empty(rows, weight_2d.shape[1])
    step = max(1, GATHER_CHUNK_ELEMENTS // max(1, k_vol * c_in))
    for s in range(0, rows, step):
        cols = _take(padded, table[s : s + step]).reshape(-1, k_vol * c_in)
        torch.mm(cols, weight_2d, out=out[s : s + step])
    return out


def _gather_weight_grad(
    feats: torch.Tensor, table: torch.Tensor, grad_out: torch.Tensor
) -> torch.Tensor:
    """sum_r concat_k feats[table[r, k]]^T grad_out[r]: (K * C_in, C_out)."""
    rows, k_vol = table.shape
    c_in = feats.shape[1]
    padded = torch.cat([feats, feats.new_zeros(1, c_in)])
    grad = feats.new_zeros(k_vol * c_in, grad_out.shape[1])
    step = max(1, GATHER_CHUNK_ELEMENTS // max(1, k_vol * c_in))
    for s in range(0, rows, step):
        cols = _take(padded, table[s : s + step]).reshape(-1, k_vol * c_in)
        grad.addmm_(cols.t(), grad_out[s : s + step])
    return grad


class _GatherConv(torch.autograd.Function):
    """Sparse conv as gather + GEMM; ``table`` gathers inputs, ``table_t`` gathers grads."""

    @staticmethod
    def forward(ctx, feats, weight, table, table_t):  # type: ignore[override]
        c_out, k_vol, c_in = weight.shape
        w2 = weight.permute(1, 2, 0).reshape(k_vol * c_in, c_out)
        ctx.save_for_backward(feats, weight, table, table_t)
        return _gather_gemm(feats, table, w2)

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        feats, weight, table, table_t = ctx.saved_tensors
        c_out, k_vol, c_in = weight.shape
        grad_out = grad_out.contiguous()
        grad_feats = grad_weight = None
        if ctx.needs_input_grad[0]:
            # d in[i] = sum_k g[table_t[i, k]] @ W[:, k, :]: the same gather through the
            # transposed map, with the weight laid out as (K * C_out, C_in).
            w2t = weight.permute(1, 0, 2).reshape(k_vol * c_out, c_in)
            grad_feats = _gather_gemm(grad_out, table_t, w2t)
        if ctx.needs_input_grad[1]:
            g = _gather_weight_grad(feats, table, grad_out)  # (K * C_in, C_out)
            grad_weight = g.reshape(k_vol, c_in, c_out).permute(2, 0, 1)
        return grad_feats, grad_weight, None, None


def native_conv(
    feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, inverse: bool = False
) -> torch.Tensor:
    """Apply a conv of ``weight`` (C_out, *kernel_size, C_in) through ``kmap``.

    ``inverse=True`` runs the map backwards: from the map's output sites to its input sites,
    i.e. a transposed conv evaluated at the original sites (spconv's SparseInverseConv).
    """
    w = weight.reshape(weight.shape[0], -1, weight.shape[-1])
    table, table_t = (kmap.nbr_t, kmap.nbr) if inverse else (kmap.nbr, kmap.nbr_t)
    return _GatherConv.apply(feats.contiguous(), w, table, table_t)
