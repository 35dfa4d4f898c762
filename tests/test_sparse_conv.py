"""Sparse convolutions against dense torch.nn.functional references, gradcheck, layout rules."""
import numpy as np
import pytest
import torch

from minkunext.sparse import Conv3d, ConvTranspose3d, SparseTensor, kernel_offsets
from minkunext.sparse.functional import sparse_conv

from conftest import random_cells
from dense_reference import dense_conv, dense_conv_transpose

pytestmark = pytest.mark.usefixtures("conv_path")  # both conv implementations

SIZES = [(7, 1, 30), (40, 13)]  # several clouds of different sizes, one with a single point


@pytest.mark.parametrize("k", [1, 2, 3, 5])
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("sizes", SIZES)
@pytest.mark.parametrize("in_stride", [1, 2])
def test_conv_matches_dense(rng, k, stride, sizes, in_stride):
    x = random_cells(rng, sizes, stride=in_stride, channels=3)
    conv = Conv3d(3, 5, k, stride=stride).double()
    y = conv(x)
    assert y.stride == in_stride * stride
    if stride == 1:
        assert torch.equal(y.coords, x.coords)
    else:
        expect = torch.div(x.coords[:, 1:], y.stride, rounding_mode="floor") * y.stride
        expect = torch.unique(torch.cat([x.coords[:, :1], expect], 1), dim=0)
        assert torch.equal(torch.unique(y.coords, dim=0), expect)
    ref = dense_conv(x, conv.weight, k, stride, 1, y.coords)
    assert (y.feats - ref).abs().max().item() <= 1e-10


@pytest.mark.parametrize("k,dilation", [(3, 2), (3, 3), (2, 2), (5, 2)])
def test_dilated_conv_matches_dense(rng, k, dilation):
    x = random_cells(rng, (25, 1, 9), channels=2)
    conv = Conv3d(2, 4, k, dilation=dilation).double()
    y = conv(x)
    ref = dense_conv(x, conv.weight, k, 1, dilation, y.coords)
    assert (y.feats - ref).abs().max().item() <= 1e-10


@pytest.mark.parametrize("k", [1, 2, 3, 5])
@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("sizes", SIZES)
def test_transposed_generated_matches_dense(rng, k, stride, sizes):
    x = random_cells(rng, sizes, stride=2, channels=3)
    up = ConvTranspose3d(3, 4, k, stride=stride).double()
    y = up(x)
    assert y.stride == 2 // stride
    ref = dense_conv_transpose(x, up.weight, k, stride, 1, y.coords)
    assert (y.feats - ref).abs().max().item() <= 1e-10
    if k == 2 and stride == 2:
        assert len(y) == 8 * len(x)  # all 2^3 children of every coarse cell


@pytest.mark.parametrize("k", [2, 3])
def test_transposed_onto_skip_coordinates(rng, k):
    fine = random_cells(rng, (50, 1, 20), channels=3)
    down = Conv3d(3, 6, 2, stride=2).double()
    coarse = down(fine)
    up = ConvTranspose3d(6, 3, k, stride=2).double()
    y = up(coarse, fine)
    assert torch.equal(y.coords, fine.coords)  # exactly the skip's cells, row for row
    ref = dense_conv_transpose(coarse, up.weight, k, 2, 1, y.coords)
    assert (y.feats - ref).abs().max().item() <= 1e-10


def test_transposed_dilated(rng):
    x = random_cells(rng, (20, 3), stride=1, channels=2)
    up = ConvTranspose3d(2, 3, 3, stride=1, dilation=2).double()
    y = up(x, x)
    ref = dense_conv_transpose(x, up.weight, 3, 1, 2, y.coords)
    assert (y.feats - ref).abs().max().item() <= 1e-10


@pytest.mark.parametrize("kind,k,stride", [("conv", 3, 1), ("conv", 2, 2), ("conv", 1, 1),
                                           ("conv", 3, 2), ("convtr", 2, 2), ("convtr", 3, 1)])
def test_gradcheck(rng, kind, k, stride):
    x = random_cells(rng, (12, 1, 6), stride=2 if kind == "convtr" else 1, channels=2, extent=3)
    layer = (Conv3d if kind == "conv" else ConvTranspose3d)(2, 3, k, stride=stride).double()
    y = layer(x)
    kmap = next(v for key, v in x.manager.cache.items() if key[0] == "kmap")
    feats = x.feats.clone().requires_grad_(True)
    weight = layer.weight.detach().clone().requires_grad_(True)
    bias = torch.randn(1, 3, dtype=torch.float64, requires_grad=True)
    assert kmap.num_out == len(y)
    assert torch.autograd.gradcheck(lambda f, w: sparse_conv(f, w, kmap), (feats, weight))
    # the bias starts every output row (from the centre offset's product where there is one);
    # the feature and weight gradients with a bias are those checked above (the sum below)
    assert torch.autograd.gradcheck(lambda b: sparse_conv(feats.detach(), weight.detach(), kmap, b),
                                    (bias,))
    with torch.no_grad():
        assert torch.allclose(sparse_conv(feats, weight, kmap, bias),
                              sparse_conv(feats, weight, kmap) + bias, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=r"bias: expected 3 elements .*got shape \(4,\)"):
        sparse_conv(feats, weight, kmap, torch.zeros(4, dtype=torch.float64))


def test_backward_matches_dense_autograd(rng):
    x = random_cells(rng, (30, 9), channels=3)
    conv = Conv3d(3, 4, 3).double()
    feats = x.feats.clone().requires_grad_(True)
    xs = x.replace(feats)
    y = conv(xs)
    g = torch.randn_like(y.feats)
    (y.feats * g).sum().backward()
    f2 = x.feats.clone().requires_grad_(True)
    w2 = conv.weight.detach().clone().requires_grad_(True)
    ref = dense_conv(x.replace(f2), w2, 3, 1, 1, y.coords)
    (ref * g).sum().backward()
    assert torch.allclose(feats.grad, f2.grad, atol=1e-10)
    assert torch.allclose(conv.weight.grad, w2.grad, atol=1e-10)


def test_kernel_offset_order():
    offs = kernel_offsets(3)
    assert offs[13].tolist() == [0, 0, 0]
    assert offs[0].tolist() == [-1, -1, -1]
    assert offs[1].tolist() == [0, -1, -1]  # x varies fastest
    assert offs[3].tolist() == [-1, 0, -1]
    assert offs[9].tolist() == [-1, -1, 0]
    o2 = kernel_offsets(2)
    for i in range(8):
        assert o2[i].tolist() == [i % 2, (i // 2) % 2, i // 4]


def test_one_hot_probe_matches_minkowski_rule():
    # a single input cell with value 1 and a one-hot kernel at index i lands on the output cell o
    # with in = o + offset_i (cross-correlation, no flip)
    for i in [0, 5, 13, 26]:
        coords = torch.tensor([[0, 0, 0, 0]] + [[0, *(o.tolist())] for o in -kernel_offsets(3)
                                                if o.abs().sum() > 0])
        x = SparseTensor(coords, torch.zeros(len(coords), 1, dtype=torch.float64))
        x.feats[0] = 1.0
        conv = Conv3d(1, 1, 3).double()
        with torch.no_grad():
            conv.weight.zero_()
            conv.weight[i] = 1.0
        y = conv(x)
        hit = y.coords[y.feats[:, 0] != 0][:, 1:]
        assert hit.tolist() == [(-kernel_offsets(3)[i]).tolist()]


def test_strided_output_floor_negative():
    coords = torch.tensor([[0, -1, -3, 2], [0, -2, 0, 1], [0, 1, 1, 1]])
    x = SparseTensor(coords, torch.ones(3, 1))
    y = Conv3d(1, 1, 2, stride=2)(x)
    assert sorted(y.coords.tolist()) == [[0, -2, -4, 2], [0, -2, 0, 0], [0, 0, 0, 0]]


def test_empty_batch_item_and_empty_tensor(rng):
    x = random_cells(rng, (5, 0, 4), channels=2)
    y = Conv3d(2, 3, 3, stride=2).double()(x)
    assert (y.coords[:, 0] != 1).all() and y.batch_size == 3
    empty = SparseTensor(torch.zeros(0, 4, dtype=torch.long), torch.zeros(0, 2), batch_size=2)
    out = Conv3d(2, 3, 3)(empty)
    assert out.feats.shape == (0, 3)
    out2 = ConvTranspose3d(2, 3, 2, stride=2)(Conv3d(2, 2, 2, stride=2)(empty))
    assert out2.feats.shape == (0, 3)


def test_kernel_maps_are_shared(rng):
    x = random_cells(rng, (30, 10), channels=2, dtype=torch.float32)
    a, b = Conv3d(2, 4, 3), Conv3d(4, 4, 3)
    b(a(x))
    kmaps = [k for k in x.manager.cache if k[0] == "kmap"]
    assert len(kmaps) == 1
    d1, d2 = Conv3d(2, 2, 2, stride=2), Conv3d(2, 2, 2, stride=2)
    assert d1(x).cset is d2(x).cset


@pytest.mark.cuda
def test_cuda_matches_cpu(rng):
    x = random_cells(rng, (60, 1, 30), channels=3)
    conv = Conv3d(3, 5, 3, stride=2).double()
    up = ConvTranspose3d(5, 2, 2, stride=2).double()
    y = up(conv(x), x)
    xg = SparseTensor(x.coords.cuda(), x.feats.cuda().requires_grad_(True), batch_size=3)
    conv_g, up_g = conv.cuda(), up.cuda()
    yg = up_g(conv_g(xg), xg)
    assert torch.allclose(yg.feats.cpu(), y.feats, atol=1e-10)
    yg.feats.sum().backward()
    assert torch.isfinite(xg.feats.grad).all()


@pytest.mark.parametrize("k,transposed", [(3, False), (5, False), (2, False), (2, True), (3, True)])
def test_kernel_map_paths_agree(rng, k, transposed):
    from minkunext.sparse.kernel_map import (_pairs_checked, _pairs_columns, _pairs_linear,
                                             kernel_offsets)
    x = random_cells(rng, (80, 1, 30), stride=2, channels=1)
    out_set = x.cset
    unit = 2
    offs = kernel_offsets(k) * unit * (-1 if transposed else 1)
    results = []
    for fn in (_pairs_checked, _pairs_linear):
        results.append(fn(x.cset, out_set, offs))
    results.append(_pairs_columns(x.cset, out_set, offs, k, unit))
    canon = []
    for kidx, i, o in results:
        order = torch.argsort((kidx * 10**6 + o) * 10**6 + i)
        canon.append(torch.stack([kidx[order], i[order], o[order]]))
    assert canon[0].shape[1] > len(x)
    assert torch.equal(canon[0], canon[1]) and torch.equal(canon[0], canon[2])


@pytest.mark.parametrize("k", [3, 5])
def test_mirrored_submanifold_map_equals_direct_lookup(rng, k):
    from minkunext.sparse.kernel_map import _pairs_checked, build_kernel_map
    x = random_cells(rng, (90, 1, 40), stride=2, channels=1)
    kmap = build_kernel_map(x.cset, x.cset, k, 1, False)
    kidx = torch.repeat_interleave(torch.arange(k ** 3), torch.tensor(kmap.counts))
    ref = _pairs_checked(x.cset, x.cset, kernel_offsets(k) * 2)

    def canon(kk, i, o):
        return torch.sort((kk * 10**6 + o) * 10**6 + i).values
    assert torch.equal(canon(kidx, kmap.in_idx, kmap.out_idx), canon(*ref))


@pytest.mark.parametrize("k", [2, 3, 5])
def test_kernel_map_grouping(rng, k):
    """Pairs come grouped by offset and by output row within one; the dense layout is the same
    whether it is built from the ungrouped pairs or after grouping."""
    from minkunext.sparse.kernel_map import build_kernel_map
    x = random_cells(rng, (70, 1, 35), channels=1)
    out_set = x.manager.downsample(x.cset, 2) if k == 2 else x.cset
    fresh = build_kernel_map(x.cset, out_set, k, 1, False)
    pos0, rows0, _ = fresh.dense_pairs(0)  # before grouping
    grouped = build_kernel_map(x.cset, out_set, k, 1, False)
    kidx = torch.repeat_interleave(torch.arange(k ** 3), torch.tensor(grouped.counts))
    key = kidx * len(out_set) + grouped.out_idx
    assert bool((key[1:] > key[:-1]).all())
    pos1, rows1, _ = grouped.dense_pairs(0)
    assert torch.equal(pos1, grouped.out_idx * k ** 3 + kidx)

    def canon(pos, rows):
        return torch.sort(pos * 10**6 + rows).values
    assert torch.equal(canon(pos0, rows0), canon(pos1, rows1))
    # the first map groups on demand and then agrees with the second
    assert torch.equal(fresh.in_idx, grouped.in_idx) and torch.equal(fresh.out_idx, grouped.out_idx)


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("transposed", [False, True])
def test_parent_map_equals_direct_lookup(rng, stride, transposed):
    """k=2 between strides u and 2u: the parent look-up finds exactly the pairs of a look-up of
    every offset, also where some coarse cells are missing."""
    from minkunext.sparse.kernel_map import _pairs_checked, build_kernel_map
    x = random_cells(rng, (60, 1, 45), stride=stride, channels=1)
    coarse = x.manager.downsample(x.cset, 2)
    keep = torch.arange(len(coarse)) % 3 != 0  # drop a third: their fine cells find no parent
    coarse = x.manager.new_set(coarse.coords[keep], coarse.stride)
    in_set, out_set = (coarse, x.cset) if transposed else (x.cset, coarse)
    kmap = build_kernel_map(in_set, out_set, 2, 1, transposed)
    offs = kernel_offsets(2) * stride * (-1 if transposed else 1)
    ref = _pairs_checked(in_set, out_set, offs)
    kidx = torch.repeat_interleave(torch.arange(8), torch.tensor(kmap.counts))

    def canon(kk, i, o):
        return torch.sort((kk * 10**6 + o) * 10**6 + i).values
    assert 0 < kmap.num_pairs < len(x)
    assert torch.equal(canon(kidx, kmap.in_idx, kmap.out_idx), canon(*ref))
