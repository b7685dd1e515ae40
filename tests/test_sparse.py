"""Sparse convolution against dense torch convolution, on both backends, on 2 threads."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mural.ops import sparse as sp
from mural.ops.sparse import SparseInputError, SparseTensor

BACKENDS = ["native"] + (["spconv"] if sp._spconv_available() else [])
REPEATS = 20
# Big enough that spconv splits its scatter over threads (the race shows at these sizes).
SHAPES = {2: (40, 44), 3: (10, 20, 22)}
OCCUPANCY = {2: 0.3, 3: 0.15}
C_IN, C_OUT, BATCH = 8, 16, 2


@pytest.fixture(autouse=True)
def two_threads():
    prev = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(prev)


def random_sites(ndim: int, seed: int, occupancy: float | None = None) -> SparseTensor:
    g = torch.Generator().manual_seed(seed)
    shape = SHAPES[ndim]
    occ = torch.rand(BATCH, *shape, generator=g) < (occupancy or OCCUPANCY[ndim])
    idx = occ.nonzero().int()  # deliberately non-contiguous: create() must fix it
    feats = torch.randn(idx.shape[0], C_IN, generator=g)
    return SparseTensor.create(feats, idx, shape, BATCH)


def dense_conv(ndim: int):
    return F.conv2d if ndim == 2 else F.conv3d


def dense_conv_t(ndim: int):
    return F.conv_transpose2d if ndim == 2 else F.conv_transpose3d


def read_sites(dense: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """(M, C) values of dense (N, C, *spatial) at the given sites."""
    return dense.movedim(1, -1)[tuple(indices.long().unbind(1))]


def torch_weight(w: torch.Tensor) -> torch.Tensor:
    """(C_out, *k, C_in) -> torch's (C_out, C_in, *k)."""
    return w.movedim(-1, 1)


def run_sparse(conv, x: SparseTensor, seed: int):
    feats = x.features.detach().clone().requires_grad_(True)
    out = conv(x.replace_features(feats))
    g = torch.randn(out.features.shape, generator=torch.Generator().manual_seed(seed))
    gf, gw = torch.autograd.grad(out.features, (feats, conv.weight), g)
    return out, g, gf, gw


def run_dense(fn, x: SparseTensor, weight: torch.Tensor, out_indices, g):
    feats = x.features.detach().clone().requires_grad_(True)
    w = weight.detach().clone().requires_grad_(True)
    dense_in = x.replace_features(feats).to_dense()
    ref = read_sites(fn(dense_in, torch_weight(w)), out_indices)
    gf, gw = torch.autograd.grad(ref, (feats, w), g)
    return ref, gf, gw


def assert_matches(sparse_res, dense_res) -> None:
    out, _, gf, gw = sparse_res
    ref, rgf, rgw = dense_res
    torch.testing.assert_close(out.features, ref, atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(gf, rgf, atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(gw, rgw, atol=2e-3, rtol=1e-4)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("ndim", [2, 3])
def test_subm_matches_dense(backend: str, ndim: int) -> None:
    cls = sp.SubMConv2d if ndim == 2 else sp.SubMConv3d
    torch.manual_seed(1)
    conv = cls(C_IN, C_OUT, 3, padding=1, backend=backend)
    x = random_sites(ndim, seed=ndim)
    res = run_sparse(conv, x, seed=0)
    assert torch.equal(res[0].indices, x.indices)  # submanifold: sites unchanged
    dense = run_dense(
        lambda d, w: dense_conv(ndim)(d, w, padding=1), x, conv.weight, x.indices, res[1]
    )
    for _ in range(REPEATS):
        assert_matches(run_sparse(conv, x, seed=0), dense)
    assert torch.get_num_threads() == 2  # spconv's one-thread sections restore the count


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("ndim", [2, 3])
def test_strided_matches_dense(backend: str, ndim: int) -> None:
    cls = sp.SparseConv2d if ndim == 2 else sp.SparseConv3d
    torch.manual_seed(2)
    conv = cls(C_IN, C_OUT, 3, stride=2, padding=1, backend=backend)
    x = random_sites(ndim, seed=10 + ndim)
    res = run_sparse(conv, x, seed=1)
    out = res[0]
    fn = dense_conv(ndim)
    with torch.no_grad():
        dense_out = fn(x.to_dense(), torch_weight(conv.weight), stride=2, padding=1)
    assert out.spatial_shape == tuple(dense_out.shape[2:])
    dense = run_dense(
        lambda d, w: fn(d, w, stride=2, padding=1), x, conv.weight, out.indices, res[1]
    )
    for _ in range(REPEATS):
        again = run_sparse(conv, x, seed=1)
        assert torch.equal(again[0].indices, out.indices)
        assert_matches(again, dense)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("ndim", [2, 3])
def test_inverse_matches_dense_transposed_conv(backend: str, ndim: int) -> None:
    strided_cls = sp.SparseConv2d if ndim == 2 else sp.SparseConv3d
    inverse_cls = sp.SparseInverseConv2d if ndim == 2 else sp.SparseInverseConv3d
    torch.manual_seed(3)
    down = strided_cls(C_IN, C_OUT, 3, stride=2, padding=1, indice_key="d1", backend=backend)
    up = inverse_cls(C_OUT, C_IN, 3, indice_key="d1", backend=backend)
    x = random_sites(ndim, seed=20 + ndim)
    with torch.no_grad():
        mid = down(x)
    mid = mid.replace_features(torch.randn_like(mid.features))
    res = run_sparse(up, mid, seed=2)
    assert torch.equal(res[0].indices, x.indices)
    assert res[0].spatial_shape == x.spatial_shape
    # Transposed conv onto the original grid: output_padding makes up the floor division.
    full = tuple((o - 1) * 2 - 2 + 3 for o in mid.spatial_shape)
    pad_out = tuple(s - f for s, f in zip(x.spatial_shape, full, strict=True))

    def ref_fn(d, w):
        # Our inverse weight is (C_in_of_down, *k, C_out_of_down); torch's transposed conv
        # wants (in, out, *k) for the same mapping in -> out at offset k.
        return dense_conv_t(ndim)(d, w.transpose(0, 1), stride=2, padding=1, output_padding=pad_out)

    dense = run_dense(ref_fn, mid, up.weight, x.indices, res[1])
    for _ in range(REPEATS):
        assert_matches(run_sparse(up, mid, seed=2), dense)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    "ndim,k,s,p,d",
    [
        (2, 3, 2, 1, 1),
        (2, 2, 2, 0, 1),
        (2, 3, 1, 0, 1),
        (2, 3, 2, 1, 2),
        (3, 3, 2, 1, 1),
        (3, (3, 1, 1), (2, 1, 1), 0, 1),
    ],
)
def test_active_set_is_dense_max_pool(backend: str, ndim: int, k, s, p, d) -> None:
    cls = sp.SparseConv2d if ndim == 2 else sp.SparseConv3d
    conv = cls(C_IN, 4, k, stride=s, padding=p, dilation=d, backend=backend)
    x = random_sites(ndim, seed=30, occupancy=0.05)
    with torch.no_grad():
        out = conv(x)
    occ = torch.zeros(BATCH, 1, *x.spatial_shape)
    occ[(x.indices[:, 0].long(), 0, *x.indices[:, 1:].long().unbind(1))] = 1.0
    pool = F.max_pool2d if ndim == 2 else F.max_pool3d
    pooled = pool(occ, conv.kernel_size, conv.stride, conv.padding, conv.dilation)[:, 0] > 0
    assert out.spatial_shape == tuple(pooled.shape[1:])
    expect = pooled.nonzero().int()
    got = out.indices[sort_order(out.indices, out.spatial_shape)]
    assert torch.equal(got, expect)


def sort_order(indices: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    key = indices[:, 0].long()
    for n, col in zip(shape, indices[:, 1:].long().unbind(1), strict=True):
        key = key * n + col
    return key.argsort()


def small_net(backend: str) -> sp.SparseSequential:
    torch.manual_seed(4)
    return sp.SparseSequential(
        sp.SubMConv3d(C_IN, 16, 3, padding=1, indice_key="s0", backend=backend),
        torch.nn.BatchNorm1d(16),
        torch.nn.ReLU(),
        sp.SubMConv3d(16, 16, 3, padding=1, indice_key="s0", backend=backend),
        sp.SparseConv3d(16, 24, 3, stride=2, padding=1, indice_key="d1", backend=backend),
        torch.nn.ReLU(),
        sp.SubMConv3d(24, 24, 3, indice_key="s1", bias=True, backend=backend),
        sp.SparseInverseConv3d(24, 8, 3, indice_key="d1", bias=True, backend=backend),
    )


@pytest.mark.skipif("spconv" not in BACKENDS, reason="spconv not installed")
@pytest.mark.parametrize("train", [True, False])
def test_backends_agree_on_a_network(train: bool) -> None:
    nets = {b: small_net(b) for b in BACKENDS}
    nets["spconv"].load_state_dict(nets["native"].state_dict())  # one weight layout
    x = random_sites(3, seed=40)
    outs = {}
    for b, net in nets.items():
        net.train(train)
        out = net(x)
        out.features.square().sum().backward()
        order = sort_order(out.indices, out.spatial_shape)
        outs[b] = (out.indices[order], out.features[order], net[0].weight.grad)
    torch.testing.assert_close(outs["spconv"][0], outs["native"][0], atol=0, rtol=0)
    torch.testing.assert_close(outs["spconv"][1], outs["native"][1], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(outs["spconv"][2], outs["native"][2], atol=1e-3, rtol=1e-4)


def test_shared_subm_key_reuses_the_map() -> None:
    x = random_sites(2, seed=50)
    a = sp.SubMConv2d(C_IN, C_IN, 3, indice_key="k", backend="native")
    b = sp.SubMConv2d(C_IN, C_IN, 3, indice_key="k", backend="native")
    b2 = sp.SubMConv2d(C_IN, C_IN, 3, backend="native")
    b2.load_state_dict(b.state_dict())
    mid = a(x)
    assert mid.maps["k"] is b(mid).maps["k"]
    torch.testing.assert_close(b(mid).features, b2(mid).features)


@pytest.mark.parametrize("backend", BACKENDS)
def test_recording_counts_active_sites(backend: str) -> None:
    net = small_net(backend).eval()
    x = random_sites(3, seed=60)
    with torch.no_grad(), sp.recording(net) as counts:
        out = net(x)
        net(x)
    convs = [m for _, m in sp.sparse_convs(net)]
    assert len(counts) == len(convs) == 5
    first = counts["0"]
    assert first == [(x.num_active, x.num_active)] * 2
    down_in, down_out = counts["4"][0]
    assert down_in == x.num_active and 0 < down_out < x.num_active
    assert counts["7"][0] == (down_out, out.num_active) and out.num_active == x.num_active
    net(x)  # recording is off again
    assert len(counts["0"]) == 2
    assert convs[2].stride == (2, 2, 2) and not convs[2].subm and convs[0].subm
    assert convs[-1].inverse and convs[-1].indice_key == "d1"


def test_to_dense_round_trip() -> None:
    x = random_sites(3, seed=70)
    back = SparseTensor.from_dense(x.to_dense())
    order = sort_order(x.indices, x.spatial_shape)
    assert torch.equal(back.indices, x.indices[order])
    assert torch.equal(back.features, x.features[order])


@pytest.mark.parametrize(
    "feats,idx,shape,match",
    [
        (torch.zeros(2, 3), torch.zeros(2, 2, dtype=torch.int32), (4, 4), "expected \\(M, 3\\)"),
        (torch.zeros(2, 3), torch.tensor([[0, 0, 0], [0, 4, 0]]), (4, 4), "coordinate 0"),
        (torch.zeros(2, 3), torch.tensor([[0, 0, 0], [1, 1, 0]]), (4, 4), "batch index"),
        (torch.zeros(2, 3), torch.tensor([[0, 1, 1], [0, 1, 1]]), (4, 4), "more than once"),
        (torch.zeros(3, 3), torch.tensor([[0, 1, 1], [0, 2, 1]]), (4, 4), "3 feature rows"),
        (torch.zeros(2, 3), torch.tensor([[0.0, 1, 1], [0, 2, 1]]), (4, 4), "integer"),
    ],
)
def test_bad_input_is_named(feats, idx, shape, match) -> None:
    with pytest.raises(SparseInputError, match=match):
        SparseTensor.create(feats, idx, shape, batch_size=1)


@pytest.mark.parametrize("backend", BACKENDS)
def test_inverse_without_its_strided_conv_is_an_error(backend: str) -> None:
    up = sp.SparseInverseConv2d(C_IN, 4, 3, indice_key="missing", backend=backend)
    with pytest.raises(SparseInputError, match="missing"):
        up(random_sites(2, seed=80))


def test_bad_geometry_and_backend_names() -> None:
    with pytest.raises(ValueError, match="odd kernel"):
        sp.SubMConv2d(4, 4, 2)
    with pytest.raises(ValueError, match="centred"):
        sp.SubMConv2d(4, 4, 3, padding=2)
    with pytest.raises(ValueError, match="unknown sparse conv backend"):
        sp.SubMConv2d(4, 4, 3, backend="cuda")
    with pytest.raises(SparseInputError, match="8 channels"):
        sp.SubMConv2d(4, 4, 3, backend="native")(random_sites(2, seed=90))


def test_default_backend_applies_at_construction() -> None:
    prev = sp.get_default_backend()
    assert prev in sp.BACKENDS
    try:
        sp.set_default_backend("native")
        conv = sp.SubMConv2d(4, 4, 3)
        assert conv.backend == "native"
        if "spconv" in BACKENDS:
            sp.set_backend(conv, "spconv")
            assert conv.backend == "spconv"
    finally:
        sp.set_default_backend(prev)
