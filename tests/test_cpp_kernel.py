"""The cpp kernel itself, layer by layer, against the torch backend in float64.

The ``conv_path`` tests run in float64, which the cpp backend leaves to torch; here every path
inside the kernel runs in fp32 and bf16: the multiply-add for inputs of at most four channels,
the gathered GEMM (whole blocks in place, partial blocks through the product buffer, identity
offsets), several column tiles, the long reductions (the BLAS sgemm where torch has one), strided
and transposed maps; forward, input gradient and weight gradient."""
from __future__ import annotations

import pytest
import torch

from minkunext.data.toy import street_batch
from minkunext.sparse import Conv3d, ConvTranspose3d, backends, collate
from minkunext.sparse.backends import cpp

pytestmark = pytest.mark.skipif(not backends._CPP.available(),
                                reason=f"cpp backend unavailable: {cpp.failure()}")

# (kernel, stride, transposed, cin, cout)
CASES = [
    (5, 1, False, 1, 32),     # the stem: multiply-add
    (3, 1, False, 3, 8),      # multiply-add, several channels
    (3, 1, False, 8, 24),     # gathered GEMM
    (3, 1, False, 32, 300),   # two column tiles
    (3, 1, False, 160, 40),   # long reduction in the forward
    (2, 2, False, 16, 136),   # strided; long reduction in the input gradient
    (2, 2, True, 160, 8),     # transposed
    (3, 2, True, 4, 130),     # transposed, multiply-add forward
]


def _run(case, backend: str, dtype: torch.dtype, block=None, monkeypatch=None):
    k, stride, transposed, cin, cout = case
    torch.manual_seed(0)
    x = collate(street_batch(2, 1500, seed=3), 0.04)
    if transposed:
        x = Conv3d(1, 1, 2, stride=2)(x)  # the coarse side
    feats = torch.randn(x.feats.shape[0], cin, dtype=torch.float64)
    layer = (ConvTranspose3d if transposed else Conv3d)(cin, cout, k, stride=stride, bias=True)
    with torch.no_grad():
        layer.bias.normal_()
    layer = layer.double() if dtype == torch.float64 else layer
    feats = feats.to(torch.float64 if dtype == torch.float64 else torch.float32).requires_grad_()
    xs = type(x).from_set(x.cset, feats)
    with backends.use_backend(backend), torch.autocast("cpu", dtype=torch.bfloat16,
                                                       enabled=dtype == torch.bfloat16):
        y = layer(xs).feats
    assert y.dtype == dtype
    g = torch.randn(y.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    y.backward(g.to(y.dtype))
    return [t.detach().double() for t in (y, feats.grad, layer.weight.grad, layer.bias.grad)]


@pytest.fixture
def fuse_all(monkeypatch):
    """Every layer on the kernel; yields the names of the kernel's functions that ran."""
    monkeypatch.setattr("minkunext.sparse.backends.limits._TABLE_WIDTH", 0)
    monkeypatch.setattr("minkunext.sparse.backends.cpp.FUSE_ALL", True)
    real, calls = cpp.load(), []

    class Spy:
        def __getattr__(self, name):
            def call(*args):
                calls.append(name)
                return getattr(real, name)(*args)
            return call
    monkeypatch.setattr(cpp, "_module", Spy())
    yield calls


def _check(case, dtype: torch.dtype, calls, tol: float) -> None:
    """The cpp kernel (all three functions) against the float64 torch path, within ``tol``."""
    ref = _run(case, "torch", torch.float64)
    got = _run(case, "cpp", dtype)
    assert calls == ["gather_gemm", "gather_gemm", "weight_grad"]  # forward, both gradients
    for r, c, what in zip(ref, got, ("output", "input grad", "weight grad", "bias grad")):
        assert r.abs().max() > 0, what
        err = float((c - r).abs().max() / r.abs().max())
        assert err <= tol, (what, err)


@pytest.mark.parametrize("block", [16, None])
@pytest.mark.parametrize("case", CASES, ids=lambda c: f"k{c[0]}s{c[1]}{'t' if c[2] else ''}-"
                         f"{c[3]}x{c[4]}")
def test_fp32_layer_equals_float64_reference(case, block, fuse_all, monkeypatch):
    if block is not None:  # small blocks: many of them whole for an offset, some partial
        monkeypatch.setattr(cpp, "_block", lambda cin: block)
    _check(case, torch.float32, fuse_all, 1e-5)


@pytest.mark.parametrize("case", [CASES[0], CASES[4], CASES[7]],
                         ids=["stem", "long-reduction", "transposed-multiply-add"])
def test_bf16_layer_is_one_rounding_from_float64(case, fuse_all):
    _check(case, torch.bfloat16, fuse_all, 2e-2)


@pytest.mark.parametrize("case", [CASES[3], CASES[4], CASES[5]],
                         ids=["two-tiles", "long-reduction", "strided"])
def test_fp32_layer_without_blas_equals_float64_reference(case, fuse_all, monkeypatch):
    """ATen's brgemm throughout (as where torch links no sgemm): the same results."""
    monkeypatch.setattr(cpp, "BLAS_MIN_K", 0)
    monkeypatch.setattr(cpp, "WEIGHT_GRAD_BLAS", False)
    _check(case, torch.float32, fuse_all, 1e-5)


_NEEDS_AMX = pytest.mark.skipif(not cpp.amx_bf16(), reason="no bf16 matrix units (AMX) on this CPU")


@_NEEDS_AMX
@pytest.mark.parametrize("case", CASES[2:7], ids=["gathered", "two-tiles", "long-reduction",
                                                  "strided", "transposed"])
def test_bf16_on_amx_is_one_rounding_from_float64(case, fuse_all, monkeypatch):
    """The AMX path (packed bf16 panels), whole and partial blocks: within bf16 of float64."""
    monkeypatch.setattr(cpp, "_block", lambda cin: 32)
    _check(case, torch.bfloat16, fuse_all, 2e-2)


@_NEEDS_AMX
@pytest.mark.parametrize("cin,cout", [(8, 24), (32, 300), (64, 64)])
def test_amx_path_rounds_the_weights_to_bf16(cin, cout):
    """Called directly with fp32 weights that bf16 cannot hold: the AMX path gives the
    fp32-conversion path's result for the bf16-rounded weights, not for the weights given (so
    the flag selects a different computation, and that computation is right)."""
    g = torch.Generator().manual_seed(0)
    rows, k = 700, 27
    table = torch.randint(-1, rows, (rows, k), generator=g, dtype=torch.int32)
    table[:, 13] = torch.arange(rows, dtype=torch.int32)
    ident = torch.zeros(k, dtype=torch.bool)
    ident[13] = True
    src = torch.randn(rows, cin, generator=g).bfloat16()
    w = torch.randn(k, cin, cout, generator=g)
    bias = torch.randn(cout, generator=g)
    mod = cpp.load()

    def run(weight, amx):
        return mod.gather_gemm(table, ident, src, weight, bias, 128, 256, cpp.BLAS_MIN_K,
                               amx).double()
    amx = run(w, True)
    rounded = run(w.bfloat16().float(), False)
    plain = run(w, False)
    assert float((amx - rounded).abs().max() / rounded.abs().max()) <= 8e-3
    assert float((amx - rounded).abs().mean()) < 0.2 * float((plain - rounded).abs().mean())
