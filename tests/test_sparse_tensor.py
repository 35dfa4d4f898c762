"""SparseTensor validation, quantisation, collation, norms and pooling."""
import numpy as np
import pytest
import torch

from minkunext.sparse import (GELU, BatchNorm, Conv3d, LayerNorm, ReLU, SparseTensor, cat, collate,
                              global_avg_pool, global_max_pool, quantize)

from conftest import random_cells


@pytest.mark.parametrize("coords,feats,stride,match", [
    (torch.zeros(3, 4), torch.zeros(3, 1), 1, "integer"),
    (torch.zeros(3, 3, dtype=torch.long), torch.zeros(3, 1), 1, r"\[N, 4\]"),
    (torch.tensor([[-1, 0, 0, 0]]), torch.zeros(1, 1), 1, "negative batch"),
    (torch.tensor([[0, 1, 0, 0]]), torch.zeros(1, 1), 2, "multiples of the stride 2"),
    (torch.zeros(2, 4, dtype=torch.long), torch.zeros(3, 1), 1, "3 rows but coords has 2"),
    (torch.zeros(1, 4, dtype=torch.long), torch.zeros(1, dtype=torch.long), 1, "feats"),
    (torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]]), torch.zeros(2, 1), 1, "duplicate"),
    (torch.zeros(1, 4, dtype=torch.long), torch.zeros(1, 1), 0, "stride"),
])
def test_bad_input(coords, feats, stride, match):
    with pytest.raises(ValueError, match=match):
        SparseTensor(coords, feats, stride=stride)


def test_channel_mismatch(rng):
    x = random_cells(rng, (5,), channels=3, dtype=torch.float32)
    with pytest.raises(ValueError, match="expects 4 channels, got 3"):
        Conv3d(4, 2, 3)(x)


def test_quantize_rule_and_determinism(rng):
    pts = rng.uniform(-1, 1, (5000, 3))
    pts[100] = pts[7] + 1e-5  # likely same cell as point 7
    c1, i1 = quantize(pts, 0.01)
    c2, i2 = quantize(pts.copy(), 0.01)
    assert torch.equal(c1, c2) and torch.equal(i1, i2)
    expect = np.floor(pts.astype(np.float32) / np.float32(0.01)).astype(np.int64)
    assert np.array_equal(c1.numpy(), expect[i1.numpy()])
    # first point of each cell kept, cells in order of first occurrence
    seen, order = set(), []
    for j, cell in enumerate(map(tuple, expect)):
        if cell not in seen:
            seen.add(cell)
            order.append(j)
    assert i1.tolist() == order
    assert (c1.min() < 0).item()  # negative coordinates


def test_quantize_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        quantize(np.array([[0.0, np.nan, 0.0]]), 0.01)
    with pytest.raises(ValueError, match="cell_size"):
        quantize(np.zeros((2, 3)), 0.0)
    with pytest.raises(ValueError, match=r"clouds\[1\]"):
        collate([np.zeros((2, 3)), np.zeros((2, 2))])


def test_collate(rng):
    clouds = [rng.uniform(-1, 1, (300, 3)), np.zeros((0, 3)), rng.uniform(-1, 1, (1, 3))]
    x = collate(clouds, 0.01)
    assert x.batch_size == 3 and x.num_channels == 1
    assert torch.all(x.feats == 1)
    counts = torch.bincount(x.coords[:, 0], minlength=3).tolist()
    assert counts[1] == 0 and counts[2] == 1 and counts[0] == len(quantize(clouds[0], 0.01)[0])


def test_featurewise_modules_keep_cells(rng):
    x = random_cells(rng, (20, 5), channels=4, dtype=torch.float32)
    for m in [BatchNorm(4), LayerNorm(4), ReLU(), GELU()]:
        y = m(x)
        assert y.cset is x.cset and y.feats.shape == x.feats.shape
    ln = LayerNorm(4)(x).feats
    assert torch.allclose(ln.mean(1), torch.zeros(len(x)), atol=1e-5)
    assert torch.allclose(GELU()(x).feats, torch.nn.functional.gelu(x.feats))


@pytest.mark.parametrize("act,ref", [(ReLU, torch.relu), (GELU, torch.nn.functional.gelu)])
def test_inplace_activation_only_without_a_graph(rng, act, ref):
    """inplace=True overwrites the input under no_grad; with a graph it leaves the input and its
    gradient as the out-of-place activation's."""
    x = random_cells(rng, (20, 5), channels=4, dtype=torch.float32)
    want = ref(x.feats)
    feats = x.feats.clone()
    with torch.no_grad():
        y = act(inplace=True)(x.replace(feats))
    assert y.feats.data_ptr() == feats.data_ptr() and torch.equal(feats, want)
    feats = x.feats.clone().requires_grad_(True)
    y = act(inplace=True)(x.replace(feats))
    assert y.feats.data_ptr() != feats.data_ptr() and torch.equal(feats.detach(), x.feats)
    y.feats.sum().backward()
    f2 = x.feats.clone().requires_grad_(True)
    ref(f2).sum().backward()
    assert torch.allclose(feats.grad, f2.grad)
    assert act()(x).feats.data_ptr() != x.feats.data_ptr()  # the default never overwrites


def test_cat_and_pooling(rng):
    x = random_cells(rng, (20, 0, 5), channels=3)
    y = cat(x, x.replace(2 * x.feats))
    assert y.feats.shape == (25, 6)
    avg, mx = global_avg_pool(x), global_max_pool(x)
    for b in range(3):
        rows = x.feats[x.coords[:, 0] == b]
        if len(rows):
            assert torch.allclose(avg[b], rows.mean(0)) and torch.allclose(mx[b], rows.max(0).values)
        else:
            assert torch.all(avg[b] == 0) and torch.all(mx[b] == 0)
    other = random_cells(rng, (20, 0, 5), channels=3)
    with pytest.raises(ValueError, match="same cells"):
        cat(x, other)


def test_a_finished_forward_is_freed_without_the_cyclic_collector():
    """After release(), dropping the tensors frees the manager by reference counting alone."""
    import gc
    import weakref

    from minkunext.data.toy import street_batch
    from minkunext.models import create_model
    from minkunext.sparse import collate
    model = create_model("minkunext", planes=(4, 4, 8, 8, 8, 8, 4, 4), init_dim=4, descriptor_dim=8)
    gc.disable()
    try:
        for release in (False, True):
            x = collate(street_batch(2, 300, seed=0))
            with torch.no_grad():
                model(x)
            ref = weakref.ref(x.manager)
            if release:
                x.manager.release()
            del x
            assert (ref() is None) == release  # without release, a cycle keeps it alive
            gc.collect()
    finally:
        gc.enable()
