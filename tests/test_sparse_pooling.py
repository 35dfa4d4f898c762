"""Global pooling and GeM: one deterministic reduction per batch item, GeM's powers in fp32."""
import numpy as np
import pytest
import torch

from minkunext.models import GeM
from minkunext.sparse import SparseTensor, global_avg_pool, global_max_pool

from conftest import random_cells


def _interleaved(x: SparseTensor, seed: int = 0) -> SparseTensor:
    """The same cells and features with the rows of different items interleaved at random (each
    item's rows keep their order)."""
    b = x.coords[:, 0]
    keys = torch.rand(len(b), generator=torch.Generator().manual_seed(seed))
    order = torch.argsort(keys)
    # restore each item's own row order: its rows take its positions in ascending order
    perm = torch.empty_like(order)
    for i in range(x.batch_size):
        rows = (b == i).nonzero().flatten()
        slots = torch.sort((b[order] == i).nonzero().flatten()).values
        perm[slots] = rows
    return SparseTensor(x.coords[perm], x.feats[perm].clone(), batch_size=x.batch_size)


def _per_item_mean(x: SparseTensor) -> torch.Tensor:
    out = []
    for i in range(x.batch_size):
        rows = x.feats[x.coords[:, 0] == i]
        out.append(rows.sum(0) / max(len(rows), 1))
    return torch.stack(out)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_avg_pool_is_bitwise_a_per_item_sum(rng, dtype):
    """Equal to the bit to a plain sum over each item's rows (a scatter-add over all cells is
    not: its order of accumulation differs, and on CUDA it changes from run to run)."""
    x = random_cells(rng, (1500, 0, 900, 1700), extent=9, dtype=dtype, channels=6)
    x = x.replace(x.feats * 100 + 3)
    avg = global_avg_pool(x)
    assert torch.equal(avg, _per_item_mean(x))
    assert torch.all(avg[1] == 0)


def test_pooling_ignores_how_items_are_interleaved(rng):
    """Rows of different items interleaved (each item's rows in their order): bit-identical
    pooled values and GeM gradients, run after run."""
    x = random_cells(rng, (1200, 700, 0, 1500), extent=9, dtype=torch.float32, channels=5)
    x = x.replace(x.feats * 50 + 1)
    y = _interleaved(x)
    assert not torch.equal(y.coords[:, 0], x.coords[:, 0])  # really interleaved
    for pool in (global_avg_pool, global_max_pool):
        a = pool(x)
        assert torch.equal(a, pool(y)) and torch.equal(a, pool(x))
    full = random_cells(rng, (900, 400, 1100), extent=9, dtype=torch.float32, channels=5)
    shuffled = _interleaved(full, seed=1)
    gem = GeM()
    grads = []
    for t in (full, shuffled, full):
        feats = t.feats.abs().requires_grad_(True)
        out = gem(t.replace(feats))
        out.sum().backward()
        rows = torch.argsort(t.manager.keys(t.coords))  # the same cell order for each
        grads.append((out.detach(), feats.grad[rows], gem.p.grad.clone()))
        gem.p.grad = None
    for other in grads[1:]:
        assert all(torch.equal(u, v) for u, v in zip(grads[0], other))


def test_max_pool_equals_per_item_max(rng):
    x = random_cells(rng, (30, 0, 12), channels=4, dtype=torch.float32)
    y = _interleaved(x, seed=3)
    mx = global_max_pool(y)
    for i in range(3):
        rows = x.feats[x.coords[:, 0] == i]
        want = rows.max(0).values if len(rows) else torch.zeros(4)
        assert torch.equal(mx[i], want)


def _gem_reference(x: SparseTensor, p: torch.Tensor, eps: float) -> torch.Tensor:
    """GeM written out per item with autograd's pow (no fused function, no fast path)."""
    out = []
    for i in range(x.batch_size):
        rows = x.feats[x.coords[:, 0] == i]
        out.append(rows.clamp(min=eps).pow(p).mean(0).pow(1.0 / p))
    return torch.stack(out)


@pytest.mark.parametrize("p0", [3.0, 2.4])
@pytest.mark.parametrize("block_rows", [None, 7])
def test_gem_fast_paths_equal_the_reference(rng, p0, block_rows, monkeypatch):
    """Values of the inference path (x*x*x / in-place pow, in blocks of rows: one block per item,
    or blocks of 7 rows that split every item) and of the training path (fused clamp-pow) equal
    the plain per-item formula; so do the gradients of x and p."""
    if block_rows:
        monkeypatch.setattr("minkunext.models.gem._BLOCK_ELEMENTS", block_rows * 4)
    x = random_cells(rng, (300, 500, 80), dtype=torch.float64, channels=4)
    x = x.replace(x.feats * 2)  # about half the values fall below eps and are clamped
    gem = GeM(p=p0).double()
    ref_p = gem.p.detach().clone().requires_grad_(True)  # p0 as stored (fp32-rounded)
    feats_ref = x.feats.clone().requires_grad_(True)
    ref = _gem_reference(x.replace(feats_ref), ref_p, gem.eps)
    with torch.no_grad():
        fast = gem(x)
    assert torch.allclose(fast, ref, rtol=1e-12, atol=0)
    feats = x.feats.clone().requires_grad_(True)
    train = gem(x.replace(feats))
    assert torch.allclose(train, ref, rtol=1e-12, atol=0)
    w = torch.randn(ref.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    (ref * w).sum().backward()
    (train * w).sum().backward()
    assert torch.allclose(feats.grad, feats_ref.grad, rtol=1e-10, atol=1e-14)
    assert torch.allclose(gem.p.grad, ref_p.grad, rtol=1e-10, atol=0)
    assert float(gem.p.grad.abs()) > 0 and float(feats.grad.abs().max()) > 0


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("grad", [False, True])
def test_gem_raises_to_p_in_fp32(rng, dtype, grad):
    """fp16 / bf16 features (no autocast) are raised to p in fp32: 60^3 overflows fp16."""
    x = random_cells(rng, (40, 25), dtype=torch.float32, channels=3)
    big = x.replace(x.feats.abs() * 20 + 40)  # 40..~100: x^3 up to 1e6 (fp16 max 65504)
    gem = GeM()
    want = _gem_reference(big, torch.tensor([3.0]), gem.eps)
    low = big.replace(big.feats.to(dtype).requires_grad_(grad))
    with torch.set_grad_enabled(grad):
        out = gem(low)
    assert out.dtype == torch.float32
    exact = _gem_reference(low.replace(low.feats.detach().float()), torch.tensor([3.0]), gem.eps)
    assert torch.allclose(out.detach(), exact, rtol=1e-5)
    assert torch.allclose(out.detach(), want, rtol=2e-2)  # only the inputs' rounding differs
    if grad:
        out.sum().backward()
        assert low.feats.grad.dtype == dtype and torch.isfinite(low.feats.grad.float()).all()


@pytest.mark.cuda
def test_pooling_is_bitwise_repeatable_on_cuda(rng):
    x = random_cells(rng, (3000, 2000, 2500), extent=12, dtype=torch.float32, channels=64)
    x = SparseTensor(x.coords.cuda(), x.feats.cuda() * 10, batch_size=3)
    y = _interleaved(SparseTensor(x.coords.cpu(), x.feats.cpu(), batch_size=3))
    y = SparseTensor(y.coords.cuda(), y.feats.cuda(), batch_size=3)
    gem = GeM().cuda()
    first = (global_avg_pool(x), gem(x.replace(x.feats.abs())))
    for _ in range(5):
        assert torch.equal(global_avg_pool(x), first[0]) and torch.equal(global_avg_pool(y), first[0])
        assert torch.equal(gem(x.replace(x.feats.abs())), first[1])
    assert torch.allclose(first[0].cpu(), _per_item_mean(SparseTensor(x.coords.cpu(), x.feats.cpu())),
                          rtol=1e-5, atol=1e-4)


def test_broadcast_to_cells_and_eca_gradients(rng):
    """Per-item rows broadcast back to the cells (ECA's scale): values equal a gather, gradients
    equal the per-item sums bit for bit, interleaved or not."""
    from minkunext.models import ECALayer
    from minkunext.sparse.nn import broadcast_to_cells
    x = random_cells(rng, (700, 0, 900), extent=9, dtype=torch.float32, channels=4)
    for t in (x, _interleaved(x, seed=2)):
        w = torch.randn(3, 4, generator=torch.Generator().manual_seed(0), requires_grad=True)
        out = broadcast_to_cells(t, w)
        assert torch.equal(out, w[t.coords[:, 0]])
        g = t.feats * 10
        out.backward(g)
        want = torch.stack([g[t.coords[:, 0] == i].sum(0) for i in range(3)])
        assert torch.equal(w.grad, want)
    eca = ECALayer(4)
    y = eca(x)
    pooled = global_avg_pool(x)
    scale = torch.sigmoid(eca.conv(pooled.unsqueeze(1)).squeeze(1))
    assert torch.allclose(y.feats, x.feats * scale[x.coords[:, 0]], rtol=1e-6, atol=1e-7)


def test_batch_layout_is_read_to_the_host_once_per_coordinate_set(rng, monkeypatch):
    """Pooling and broadcasting (ECA blocks, GeM) reuse the set's batch counts and order: after
    the first call on a set, no further ``tolist`` / ``bool`` host synchronisation."""
    from minkunext.sparse.nn import batch_segments, broadcast_to_cells
    x = random_cells(rng, (30, 20, 25), channels=4, dtype=torch.float32)
    x = SparseTensor(x.coords.flip(0), x.feats.flip(0))  # not grouped by batch item: reordered
    first = global_avg_pool(x)
    calls = []
    for name in ("tolist", "__bool__", "item"):
        orig = getattr(torch.Tensor, name)
        monkeypatch.setattr(torch.Tensor, name,
                            lambda self, *a, _o=orig, _n=name, **k: calls.append(_n) or _o(self, *a, **k))
    again = global_avg_pool(x.replace(x.feats * 2))
    back = broadcast_to_cells(x, again)
    segs = batch_segments(x, x.feats)
    monkeypatch.undo()
    assert calls == []
    assert torch.allclose(again, first * 2)
    assert [len(s) for s in segs] == [30, 20, 25]
    rows = x.coords[:, 0]
    assert torch.equal(back, again[rows])
