import os

import numpy as np
import pytest
import torch

# Without a GPU the Triton kernels are tested in Triton's interpreter (tests/test_triton.py). It
# has to be chosen before triton is first imported: triton's own library functions (tl.max, ...)
# are decorated at that import, compiled or interpreted.
if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_cells(rng, sizes, extent=6, stride=1, dtype=torch.float64, channels=3):
    """A batch of random cells (batch sizes ``sizes``), coordinates possibly negative."""
    from minkunext.sparse import SparseTensor
    rows = []
    for b, n in enumerate(sizes):
        pool = np.stack(np.meshgrid(*[np.arange(-extent, extent)] * 3, indexing="ij"), -1).reshape(-1, 3)
        pick = rng.choice(len(pool), size=n, replace=False)
        cells = pool[pick] * stride
        rows.append(np.concatenate([np.full((n, 1), b), cells], 1))
    coords = torch.as_tensor(np.concatenate(rows) if rows else np.zeros((0, 4)), dtype=torch.long)
    feats = torch.as_tensor(rng.standard_normal((coords.shape[0], channels)), dtype=dtype)
    return SparseTensor(coords, feats, stride=stride, batch_size=len(sizes))


def network_pass(backend: str, clouds: int = 3, points: int = 1024, voxel: float = 0.02,
                 descriptor_dim: int = 32):
    """Descriptors and all parameter gradients (one flat vector) of a small MinkUNeXt on
    ``backend``, same seed, same clouds, same output weighting every call."""
    from minkunext.data.toy import street_batch
    from minkunext.models import create_model
    from minkunext.sparse import backends, collate
    torch.manual_seed(0)
    model = create_model("minkunext", planes=(8, 8, 16, 16, 16, 16, 8, 8), init_dim=8,
                         descriptor_dim=descriptor_dim).train()
    x = collate(street_batch(clouds, points, seed=5), voxel)
    with backends.use_backend(backend):
        y = model(x)
        (y * torch.randn(y.shape, generator=torch.Generator().manual_seed(1))).sum().backward()
        ran = backends.backend_for(x.feats.device, x.feats.dtype).name
    assert ran == backend, f"asked for {backend}, ran {ran}"
    grads = torch.cat([p.grad.reshape(-1) for p in model.parameters() if p.grad is not None])
    return y.detach(), grads


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="CUDA not available")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(params=["offsets", "dense", "dense-blocks", "summed", "cpp"])
def conv_path(request, monkeypatch):
    """Runs a test once per implementation of a convolution with K > 1: the torch backend's
    per-offset gathers, GEMMs and scatters; its dense GEMM (normally only for K x Cin <=
    _TABLE_WIDTH) on the whole matrix; the same in blocks of 16 output rows (pairs sorted by output
    row); its summed forward (normally CPU bf16 / fp16 only) in every dtype, in blocks of a few
    output rows; and the cpp backend (skipped where it cannot be built; other devices and float64
    run on torch)."""
    from minkunext.sparse import backends
    if request.param == "cpp":
        if not backends._CPP.available():
            pytest.skip(f"cpp backend unavailable: {backends.cpp.failure()}")
        monkeypatch.setattr("minkunext.sparse.backends.limits._TABLE_WIDTH", 0)  # every K > 1
        monkeypatch.setattr("minkunext.sparse.backends.cpp.FUSE_ALL", True)  # and every K
        with backends.use_backend("cpp"):
            yield request.param
        return
    f = "minkunext.sparse.backends.limits."
    monkeypatch.setattr(f + "_TABLE_WIDTH", 1 << 30 if request.param.startswith("dense") else 0)
    monkeypatch.setattr(f + "_BAG_ALWAYS", request.param == "summed")
    if request.param == "summed":
        monkeypatch.setattr(f + "_BAG_ELEMENTS", 1 << 9)
    if request.param == "dense-blocks":
        monkeypatch.setattr(f + "_TABLE_WHOLE", 0)
        monkeypatch.setattr(f + "_TABLE_ROWS", 16)
    with backends.use_backend("torch"):
        yield request.param
