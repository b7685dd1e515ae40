"""Sparse convolution behind one interface, on spconv or on plain torch.

The detectors build their sparse backbones from the modules here: :class:`SubMConv2d` /
:class:`SubMConv3d` (submanifold: output sites = input sites), :class:`SparseConv2d` /
:class:`SparseConv3d` (regular strided: an output is active where any input of its receptive
field is), :class:`SparseInverseConv2d` / :class:`SparseInverseConv3d` (back to the input sites
of the strided conv sharing its ``indice_key``) and :class:`SparseSequential`, which also
applies ordinary elementwise modules (BatchNorm1d, ReLU) to the features.

Two interchangeable backends give the same active sites, in the same coordinate convention
(spconv's) and the same values, and share one weight layout, (C_out, *kernel_size, C_in)
(spconv 2's), so a state dict loads into either:

``"native"`` (:mod:`mural.ops.sparse_native`): kernel maps from hashed coordinates, gather +
GEMM; multithreaded by torch; runs on CUDA too.

``"spconv"``: spconv 2.3.8 with its CPU traps handled here: its CPU scatter-add races when
the OpenMP pool that ``torch.set_num_threads`` sizes has more than one thread (spconv issue
#679; measured here: 17-20 of 20 runs wrong on 2 threads, 0 on 1, and setting only torch's
thread count fixes it, so the race is in that shared pool, not a pool of spconv's own), so
every spconv call, forward and backward, runs on one thread; on a CPU-only torch its backward
asks for a CUDA stream, so stream 0 is returned when CUDA is absent; in eval mode it refuses a
bias on CPU, so the bias is added outside; it reads int32 indices as contiguous whatever their
strides (a transposed ``nonzero()`` result silently gives wrong sums), so indices are made
contiguous.

The default backend is chosen by measurement: see :data:`DEFAULT_BACKEND`.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from mural.ops.sparse_native import (
    ConvGeometry,
    KernelMap,
    build_strided_map,
    build_subm_map,
    native_conv,
)

BACKENDS: tuple[str, ...] = ("spconv", "native")

#: Backend a conv module gets when none is named, chosen by benchmarks/sparse_conv.py on this
#: 2-core CPU (torch on 2 threads, spconv on 1 inside its calls). Quiet machine: native was
#: 0.65-0.8x spconv's time on 2-D submanifold forwards but 1.2-5x slower on strided convs
#: and 1.8-4x slower on the 41x256x256 voxel grid; forward+backward tied on 2-D subm and
#: spconv won the rest. Loaded machine (other jobs on the second core): spconv 1.1-13x faster
#: in every case, since a single-threaded kernel does not stall on a busy core. So spconv,
#: with native as the fallback where spconv is missing and the plain-torch path on GPUs.
DEFAULT_BACKEND = "spconv"

__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "ConvGeometry",
    "SparseInputError",
    "SparseTensor",
    "SparseModule",
    "SparseConvNd",
    "SparseConv2d",
    "SparseConv3d",
    "SubMConv2d",
    "SubMConv3d",
    "SparseInverseConv2d",
    "SparseInverseConv3d",
    "SparseSequential",
    "set_default_backend",
    "get_default_backend",
    "set_backend",
    "sparse_convs",
    "recording",
]


class SparseInputError(ValueError):
    """A sparse tensor or conv call that cannot be used as given."""


@dataclass
class SparseTensor:
    """Active sites of a batch of sparse grids and their features.

    ``features`` (M, C) float; ``indices`` (M, 1 + D) int32, batch index first, then one
    coordinate per entry of ``spatial_shape``; ``maps`` holds the kernel maps built so far,
    by ``indice_key``, so later layers with the same key reuse them (spconv's indice_dict).
    Construct through :meth:`create` to validate; the constructor trusts its input.
    """

    features: torch.Tensor
    indices: torch.Tensor
    spatial_shape: tuple[int, ...]
    batch_size: int
    maps: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def create(
        features: torch.Tensor,
        indices: torch.Tensor,
        spatial_shape: tuple[int, ...] | list[int],
        batch_size: int,
        *,
        check_unique: bool = True,
    ) -> SparseTensor:
        """Validate and build; indices become contiguous int32 on the features' device."""
        shape = tuple(int(s) for s in spatial_shape)
        if features.ndim != 2:
            raise SparseInputError(f"features: expected (M, C), got shape {tuple(features.shape)}")
        if not features.is_floating_point():
            raise SparseInputError(f"features: expected a float tensor, got {features.dtype}")
        if indices.ndim != 2 or indices.shape[1] != 1 + len(shape):
            raise SparseInputError(
                f"indices: expected (M, {1 + len(shape)}) for spatial shape {shape}, "
                f"got {tuple(indices.shape)}"
            )
        if indices.is_floating_point() or indices.dtype == torch.bool:
            raise SparseInputError(f"indices: expected an integer tensor, got {indices.dtype}")
        if indices.shape[0] != features.shape[0]:
            raise SparseInputError(
                f"{indices.shape[0]} index rows but {features.shape[0]} feature rows"
            )
        if batch_size < 1 or any(s < 1 for s in shape):
            raise SparseInputError(
                f"batch_size {batch_size} and spatial shape {shape} must be >= 1"
            )
        idx = indices.to(device=features.device, dtype=torch.int32).contiguous()
        if idx.shape[0]:
            lo = idx.amin(0).tolist()
            hi = idx.amax(0).tolist()
            limits = (batch_size, *shape)
            for col, (a, b, n) in enumerate(zip(lo, hi, limits, strict=True)):
                if a < 0 or b >= n:
                    what = "batch index" if col == 0 else f"coordinate {col - 1}"
                    raise SparseInputError(f"indices: {what} spans [{a}, {b}], outside [0, {n})")
            if check_unique and _has_duplicates(idx, shape):
                raise SparseInputError("indices: some sites appear more than once")
        return SparseTensor(features, idx, shape, int(batch_size))

    @staticmethod
    def from_dense(dense: torch.Tensor) -> SparseTensor:
        """Sites where any channel of ``dense`` (N, C, *spatial) is non-zero."""
        if dense.ndim < 3:
            raise SparseInputError(f"dense: expected (N, C, *spatial), got {tuple(dense.shape)}")
        active = (dense != 0).any(dim=1)
        idx = active.nonzero().to(torch.int32).contiguous()
        feats = dense.movedim(1, -1)[active]
        return SparseTensor(feats, idx, tuple(dense.shape[2:]), int(dense.shape[0]))

    @property
    def ndim(self) -> int:
        return len(self.spatial_shape)

    @property
    def num_active(self) -> int:
        return int(self.indices.shape[0])

    def replace_features(self, features: torch.Tensor) -> SparseTensor:
        """Same sites and maps, new features (e.g. after BatchNorm1d or ReLU)."""
        if features.shape[0] != self.features.shape[0]:
            raise SparseInputError(
                f"replacement features have {features.shape[0]} rows, tensor has "
                f"{self.features.shape[0]} sites"
            )
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.maps)

    def to_dense(self) -> torch.Tensor:
        """(N, C, *spatial_shape) with zeros at inactive sites."""
        c = self.features.shape[1]
        out = self.features.new_zeros(self.batch_size, *self.spatial_shape, c)
        out[tuple(self.indices.long().unbind(1))] = self.features
        return out.movedim(-1, 1)

    def to_spconv(self) -> Any:
        """The same data as a ``spconv.pytorch.SparseConvTensor`` (maps as its indice_dict)."""
        import spconv.pytorch as spc

        return spc.SparseConvTensor(
            self.features,
            self.indices.contiguous(),
            list(self.spatial_shape),
            self.batch_size,
            indice_dict=dict(self.maps),
        )

    @staticmethod
    def from_spconv(t: Any) -> SparseTensor:
        return SparseTensor(
            t.features,
            t.indices.to(torch.int32).contiguous(),
            tuple(int(s) for s in t.spatial_shape),
            int(t.batch_size),
            dict(t.indice_dict),
        )


def _has_duplicates(idx: torch.Tensor, shape: tuple[int, ...]) -> bool:
    key = idx[:, 0].to(torch.int64)
    for n, col in zip(shape, idx[:, 1:].unbind(1), strict=True):
        key = key * n + col
    return int(torch.unique(key).shape[0]) != int(idx.shape[0])


# --------------------------------------------------------------------------- backends

_default_backend: str | None = None  # resolved on first use: spconv's import is slow


def set_default_backend(name: str) -> None:
    """Backend for conv modules constructed from now on without a ``backend`` argument."""
    global _default_backend
    _default_backend = _check_backend(name)


def get_default_backend() -> str:
    """:data:`DEFAULT_BACKEND`, or ``"native"`` where spconv is not installed."""
    global _default_backend
    if _default_backend is None:
        _default_backend = DEFAULT_BACKEND if _spconv_available() else "native"
    return _default_backend


def _check_backend(name: str) -> str:
    if name not in BACKENDS:
        raise ValueError(f"unknown sparse conv backend {name!r}; choose one of {BACKENDS}")
    if name == "spconv" and not _spconv_available():
        raise ValueError("sparse conv backend 'spconv' needs spconv 2.x; use backend='native'")
    return name


def _spconv_available() -> bool:
    try:
        import spconv.pytorch  # noqa: F401
    except ImportError:
        return False
    return True


_PATCHED = False


def _patch_spconv_stream() -> None:
    """On a CPU-only torch, spconv's backward asks torch for a CUDA stream; answer 0."""
    global _PATCHED
    if _PATCHED or torch.cuda.is_available():
        return
    import spconv.pytorch.cppcore as cppcore
    import spconv.pytorch.ops as ops

    def no_stream() -> int:
        return 0

    for mod in (cppcore, ops):
        if hasattr(mod, "get_current_stream"):
            mod.get_current_stream = no_stream
    _PATCHED = True


@contextlib.contextmanager
def _one_thread(enabled: bool) -> Iterator[None]:
    """Run spconv's CPU kernels on one thread: they race on more (spconv issue #679)."""
    prev = torch.get_num_threads()
    if not enabled or prev == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def _single_thread_backward(out: torch.Tensor) -> None:
    """Make the autograd node that produced ``out`` (spconv's) run on one thread too."""
    node = out.grad_fn
    if node is None:
        return
    saved: list[int] = []

    def before(grad_outputs: Any) -> None:
        saved.append(torch.get_num_threads())
        torch.set_num_threads(1)

    def after(grad_inputs: Any, grad_outputs: Any) -> None:
        if saved:
            torch.set_num_threads(saved.pop())

    node.register_prehook(before)
    node.register_hook(after)


# --------------------------------------------------------------------------- modules


class SparseModule(nn.Module):
    """A module that takes and returns a :class:`SparseTensor` (not just features)."""


def _tuple(v: int | tuple[int, ...] | list[int], ndim: int, name: str) -> tuple[int, ...]:
    t = (int(v),) * ndim if isinstance(v, int) else tuple(int(x) for x in v)
    if len(t) != ndim:
        raise ValueError(f"{name}: expected {ndim} values, got {v}")
    return t


class SparseConvNd(SparseModule):
    """One sparse convolution; see the subclasses for the three kinds.

    Geometry attributes (read by the active-site emulator): ``ndim``, ``kernel_size``,
    ``stride``, ``padding``, ``dilation`` (tuples), ``subm``, ``inverse``, ``indice_key``.
    With ``record = True`` each forward appends (input active count, output active count)
    to ``counts``; see :func:`recording`.
    """

    def __init__(
        self,
        ndim: int,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, ...],
        stride: int | tuple[int, ...] = 1,
        padding: int | tuple[int, ...] = 0,
        dilation: int | tuple[int, ...] = 1,
        bias: bool = False,
        indice_key: str | None = None,
        *,
        subm: bool = False,
        inverse: bool = False,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        self.ndim = ndim
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.kernel_size = _tuple(kernel_size, ndim, "kernel_size")
        self.stride = _tuple(stride, ndim, "stride")
        self.dilation = _tuple(dilation, ndim, "dilation")
        self.padding = _tuple(padding, ndim, "padding")
        self.subm = subm
        self.inverse = inverse
        self.indice_key = indice_key
        self._check_geometry()
        self.weight = nn.Parameter(torch.empty(out_channels, *self.kernel_size, in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()
        self.record = False
        self.counts: list[tuple[int, int]] = []
        self.backend = ""
        self._spconv: Any = None
        self.set_backend(backend or get_default_backend())

    def _check_geometry(self) -> None:
        if min(self.kernel_size + self.stride + self.dilation) < 1 or min(self.padding) < 0:
            raise ValueError(
                f"{type(self).__name__}: kernel_size {self.kernel_size}, stride {self.stride}, "
                f"dilation {self.dilation} must be >= 1 and padding {self.padding} >= 0"
            )
        if self.subm:
            if any(k % 2 == 0 for k in self.kernel_size) or set(self.stride) != {1}:
                raise ValueError(
                    f"{type(self).__name__}: submanifold convs need odd kernel sizes and "
                    f"stride 1, got kernel_size {self.kernel_size}, stride {self.stride}"
                )
            centred = tuple(
                (k - 1) // 2 * d for k, d in zip(self.kernel_size, self.dilation, strict=True)
            )
            if self.padding not in (centred, (0,) * self.ndim):
                raise ValueError(
                    f"{type(self).__name__}: a submanifold conv is centred; padding must be "
                    f"{centred} (or 0), got {self.padding}"
                )
            # The kernel is centred whatever was passed, as in spconv.
            self.padding = centred
        if self.inverse and self.indice_key is None:
            raise ValueError(f"{type(self).__name__} needs the indice_key of its strided conv")

    def reset_parameters(self) -> None:
        fan_in = self.in_channels * math.prod(self.kernel_size)
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound * math.sqrt(3.0), bound * math.sqrt(3.0))
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    @property
    def geometry(self) -> ConvGeometry:
        return ConvGeometry(self.kernel_size, self.stride, self.padding, self.dilation)

    def set_backend(self, name: str) -> None:
        """Switch backend; the weights are shared, the cached spconv module is rebuilt."""
        self.backend = _check_backend(name)
        self._spconv = None

    def extra_repr(self) -> str:
        kind = "subm" if self.subm else ("inverse" if self.inverse else "strided")
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, padding={self.padding}, dilation={self.dilation}, "
            f"{kind}, indice_key={self.indice_key}, bias={self.bias is not None}, "
            f"backend={self.backend}"
        )

    def forward(self, x: SparseTensor) -> SparseTensor:
        if not isinstance(x, SparseTensor):
            raise SparseInputError(f"{type(self).__name__} expects a SparseTensor, got {type(x)}")
        if x.ndim != self.ndim or x.features.shape[1] != self.in_channels:
            raise SparseInputError(
                f"{type(self).__name__}: expected {self.ndim}-D sites with {self.in_channels} "
                f"channels, got {x.ndim}-D sites with {x.features.shape[1]} channels"
            )
        out = self._forward_spconv(x) if self.backend == "spconv" else self._forward_native(x)
        if self.bias is not None:
            out = out.replace_features(out.features + self.bias)
        if self.record:
            self.counts.append((x.num_active, out.num_active))
        return out

    # -- native

    def _forward_native(self, x: SparseTensor) -> SparseTensor:
        maps = dict(x.maps)
        key = self.indice_key
        if self.inverse:
            kmap = self._map_for_inverse(x)
            feats = native_conv(x.features, self.weight, kmap, inverse=True)
            return SparseTensor(feats, kmap.in_indices, kmap.in_shape, x.batch_size, maps)
        kmap = maps.get(key) if key is not None else None
        if kmap is not None and not self._reusable(kmap, x):
            raise SparseInputError(
                f"indice_key {key!r} already holds a map this {type(self).__name__} cannot "
                f"reuse (only submanifold convs over the same sites share a key)"
            )
        if kmap is None:
            build = build_subm_map if self.subm else build_strided_map
            kmap = build(x.indices, x.spatial_shape, x.batch_size, self.geometry)
            if key is not None:
                maps[key] = kmap
        feats = native_conv(x.features, self.weight, kmap)
        return SparseTensor(feats, kmap.out_indices, kmap.out_shape, x.batch_size, maps)

    def _reusable(self, kmap: Any, x: SparseTensor) -> bool:
        return (
            isinstance(kmap, KernelMap)
            and self.subm
            and kmap.subm
            and kmap.geometry == self.geometry
            and kmap.in_shape == x.spatial_shape
            and kmap.num_in == x.num_active
        )

    def _map_for_inverse(self, x: SparseTensor) -> KernelMap:
        kmap = x.maps.get(self.indice_key)  # type: ignore[arg-type]
        if not isinstance(kmap, KernelMap) or kmap.subm:
            raise SparseInputError(
                f"{type(self).__name__}: indice_key {self.indice_key!r} names no strided conv "
                f"of the native backend upstream of this layer"
            )
        if kmap.geometry.kernel_size != self.kernel_size:
            raise SparseInputError(
                f"{type(self).__name__}: kernel_size {self.kernel_size} differs from the "
                f"strided conv's {kmap.geometry.kernel_size} (indice_key {self.indice_key!r})"
            )
        if kmap.num_out != x.num_active or kmap.out_shape != x.spatial_shape:
            raise SparseInputError(
                f"{type(self).__name__}: input has {x.num_active} sites on {x.spatial_shape}, "
                f"the strided conv {self.indice_key!r} produced {kmap.num_out} on "
                f"{kmap.out_shape}"
            )
        return kmap

    # -- spconv

    def _spconv_module(self) -> Any:
        if self._spconv is None:
            import spconv.pytorch as spc

            _patch_spconv_stream()
            cls = {
                (2, True, False): spc.SubMConv2d,
                (3, True, False): spc.SubMConv3d,
                (2, False, False): spc.SparseConv2d,
                (3, False, False): spc.SparseConv3d,
                (2, False, True): spc.SparseInverseConv2d,
                (3, False, True): spc.SparseInverseConv3d,
            }[(self.ndim, self.subm, self.inverse)]
            if self.inverse:
                m = cls(
                    self.in_channels,
                    self.out_channels,
                    self.kernel_size,
                    indice_key=self.indice_key,
                    bias=False,
                )
            else:
                m = cls(
                    self.in_channels,
                    self.out_channels,
                    self.kernel_size,
                    stride=self.stride,
                    padding=self.padding,
                    dilation=self.dilation,
                    indice_key=self.indice_key,
                    bias=False,
                )
            # Held outside the module tree so the state dict has our weight only.
            object.__setattr__(self, "_spconv", m)
        return self._spconv

    def _forward_spconv(self, x: SparseTensor) -> SparseTensor:
        m = self._spconv_module()
        m.weight = self.weight
        m.train(self.training)
        on_cpu = not x.features.is_cuda
        try:
            with _one_thread(on_cpu):
                out = m(x.to_spconv())
        except AssertionError as err:
            raise SparseInputError(
                f"{type(self).__name__} (spconv backend, indice_key {self.indice_key!r}): {err}"
            ) from err
        if on_cpu:
            _single_thread_backward(out.features)
        return SparseTensor.from_spconv(out)


class _ForwardConv(SparseConvNd):
    """A regular or submanifold conv of fixed dimension (the subclass's ``NDIM`` / ``SUBM``)."""

    NDIM = 0
    SUBM = False

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: Any,
        stride: Any = 1,
        padding: Any = 0,
        dilation: Any = 1,
        bias: bool = False,
        indice_key: str | None = None,
        backend: str | None = None,
    ) -> None:
        super().__init__(self.NDIM, in_channels, out_channels, kernel_size, stride, padding,
                         dilation, bias, indice_key, subm=self.SUBM, backend=backend)


class SparseConv2d(_ForwardConv):
    """Regular 2-D sparse conv: output active where any input in its receptive field is."""

    NDIM = 2


class SparseConv3d(_ForwardConv):
    """Regular 3-D sparse conv: output active where any input in its receptive field is."""

    NDIM = 3


class SubMConv2d(_ForwardConv):
    """Submanifold 2-D conv: output sites are the input sites; layers sharing a key share maps."""

    NDIM = 2
    SUBM = True


class SubMConv3d(_ForwardConv):
    """Submanifold 3-D conv: output sites are the input sites; layers sharing a key share maps."""

    NDIM = 3
    SUBM = True


class _InverseConv(SparseConvNd):
    """The inverse of a strided conv of fixed dimension (the subclass's ``NDIM``)."""

    NDIM = 0

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: Any,
        indice_key: str,
        bias: bool = False,
        backend: str | None = None,
    ) -> None:
        super().__init__(self.NDIM, in_channels, out_channels, kernel_size, bias=bias,
                         indice_key=indice_key, inverse=True, backend=backend)


class SparseInverseConv2d(_InverseConv):
    """Inverse of the 2-D strided conv keyed ``indice_key``: back to that conv's input sites.

    Equals a dense transposed conv with the same kernel, stride and padding, read at those
    sites. Its ``stride`` and ``padding`` attributes stay 1 and 0 (as in spconv): the
    geometry it undoes is the strided conv's, found through ``indice_key``.
    """

    NDIM = 2


class SparseInverseConv3d(_InverseConv):
    """Inverse of the 3-D strided conv keyed ``indice_key``; see :class:`SparseInverseConv2d`."""

    NDIM = 3


class SparseSequential(nn.Sequential, SparseModule):
    """Sequential over SparseTensor: sparse modules get the tensor, others its features."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        for m in self:
            x = m(x) if isinstance(m, SparseModule) else x.replace_features(m(x.features))
        return x


# --------------------------------------------------------------------------- model helpers


def sparse_convs(model: nn.Module) -> list[tuple[str, SparseConvNd]]:
    """The sparse conv layers of ``model`` in registration order, with their names."""
    return [(n, m) for n, m in model.named_modules() if isinstance(m, SparseConvNd)]


def set_backend(model: nn.Module, name: str) -> None:
    """Switch every sparse conv of ``model`` to backend ``name`` (weights stay)."""
    for _, m in sparse_convs(model):
        m.set_backend(name)


@contextlib.contextmanager
def recording(model: nn.Module) -> Iterator[dict[str, list[tuple[int, int]]]]:
    """Record (input active count, output active count) of every sparse conv while inside.

    Yields a dict from layer name to that layer's list of counts (one entry per forward),
    filled as forwards run; recording stops on exit.
    """
    layers = sparse_convs(model)
    for _, m in layers:
        m.counts = []
        m.record = True
    try:
        yield {n: m.counts for n, m in layers}
    finally:
        for _, m in layers:
            m.record = False
