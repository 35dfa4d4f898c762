"""The sparse core under torch.autocast (CPU bf16; CUDA fp16 / bf16 where a GPU is present): every
conv kind forward and backward against fp32, norms and pooling in fp32, a whole narrow MinkUNeXt,
and unchanged behaviour outside autocast.

Tolerance: relative error ``||a - b|| / ||b||`` <= 2e-2 for outputs and gradients. bf16 rounding of
inputs, weights and accumulations measures 2e-3 to 6e-3 on these layers; a wrong implementation
(one kernel offset missing from the sum, or one offset's weight gradient landing on another)
measures 0.29 to 1 (``test_tolerance_rejects_a_missing_offset`` asserts > 0.1).
"""
import numpy as np
import pytest
import torch

from minkunext.data.toy import street_batch
from minkunext.models import create_model
from minkunext.models.gem import GeM
from minkunext.sparse import (BatchNorm, Conv3d, ConvTranspose3d, LayerNorm, SparseTensor, collate,
                              global_avg_pool, global_max_pool)
from minkunext.sparse.backends import limits
from minkunext.sparse.functional import autocast_dtype

from conftest import random_cells

pytestmark = pytest.mark.usefixtures("conv_path")  # both conv implementations


def _network_level(conv_path: str) -> None:
    """Whole-network tests run on the default path and the cpp backend; the dense layouts and the
    summed forward in tiny blocks are covered layer by layer above (at network size they cost
    minutes and test nothing more)."""
    if conv_path in ("dense", "dense-blocks", "summed"):
        pytest.skip(f"network-level test: the {conv_path} path is covered by the layer tests")

TOL = 2e-2
BF16 = torch.bfloat16
# name -> (module class, kernel, stride, input tensor stride, transposed target)
KINDS = {
    "submanifold_k1": (Conv3d, 1, 1, 1, None),
    "submanifold_k3": (Conv3d, 3, 1, 1, None),
    "submanifold_k5": (Conv3d, 5, 1, 1, None),
    "down_k2s2": (Conv3d, 2, 2, 1, None),
    "transposed_k2s2_target": (ConvTranspose3d, 2, 2, 2, "target"),
    "transposed_k2s2_generated": (ConvTranspose3d, 2, 2, 2, None),
}


def autocast(enabled: bool = True, device: str = "cpu", dtype: torch.dtype = BF16):
    return torch.autocast(device_type=device, dtype=dtype, enabled=enabled)


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).norm() / b.norm())


def _cells(rng, sizes, stride, device):
    x = random_cells(rng, sizes, extent=5, stride=stride, dtype=torch.float32, channels=8)
    if device == "cpu":
        return x
    return SparseTensor(x.coords.to(device), x.feats.to(device), stride=stride,
                        batch_size=x.batch_size)


def _layer_input(rng, kind, sizes=(150, 90), device="cpu"):
    """(layer, input tensor, optional target) for one conv kind: 2 clouds, 8 -> 12 channels."""
    cls, k, stride, in_stride, target = KINDS[kind]
    torch.manual_seed(0)
    layer = cls(8, 12, k, stride=stride).to(device)
    if target is None:
        return layer, _cells(rng, sizes, in_stride, device), None
    fine = _cells(rng, sizes, 1, device)
    coarse = Conv3d(8, 8, 2, stride=2).to(device)(fine)
    return layer, coarse.replace(coarse.feats.detach()), fine


def _run(layer, x, target, feats, grad):
    """Output features and (feature, weight) gradients of ``layer`` on ``x`` with ``feats``."""
    layer.zero_grad(set_to_none=True)
    feats = feats.detach().clone().requires_grad_(True)
    xs = x.replace(feats)
    y = layer(xs) if target is None else layer(xs, target)
    (y.feats.float() * grad).sum().backward()
    return y.feats.detach(), feats.grad, layer.weight.grad


@pytest.mark.parametrize("feats_dtype", [torch.float32, BF16])
@pytest.mark.parametrize("kind", list(KINDS))
def test_conv_under_autocast_matches_fp32(rng, kind, feats_dtype):
    _check_kind(rng, kind, feats_dtype, (150, 90))


@pytest.mark.parametrize("kind", list(KINDS))
def test_conv_under_autocast_in_chunks(rng, monkeypatch, kind):
    """Small chunks: offsets split into several GEMMs, the centre offset's product in full blocks
    plus a padded tail (CPU bf16 pads every GEMM's row count to one of a few sizes)."""
    monkeypatch.setattr(limits, "_CHUNK_ELEMENTS", 1 << 12)  # 256 rows a chunk
    monkeypatch.setattr(limits, "_BACKWARD_CHUNK_ELEMENTS", 1 << 13)  # 512 (its own plan)
    _check_kind(rng, kind, BF16, (700, 500))


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float16, BF16])
@pytest.mark.parametrize("kind", list(KINDS))
def test_conv_under_cuda_autocast_matches_fp32(rng, kind, dtype):
    _check_kind(rng, kind, torch.float32, (150, 90), "cuda", dtype)


def _check_kind(rng, kind, feats_dtype, sizes, device="cpu", dtype=BF16):
    layer, x, target = _layer_input(rng, kind, sizes, device)
    feats = x.feats.to(feats_dtype)  # bf16 input: the fp32 reference sees the same values
    with torch.no_grad():
        n_out = len(layer(x) if target is None else layer(x, target))
    grad = torch.randn(n_out, 12, device=device)
    y32, gx32, gw32 = _run(layer, x, target, feats.float(), grad)
    with autocast(device=device, dtype=dtype):
        y16, gx16, gw16 = _run(layer, x, target, feats, grad)
    assert y32.dtype == torch.float32 and y16.dtype == dtype
    assert gx16.dtype == feats_dtype and gw16.dtype == torch.float32
    errors = {"out": rel(y16, y32), "grad feats": rel(gx16, gx32), "grad weight": rel(gw16, gw32)}
    assert max(errors.values()) <= TOL, errors


@pytest.mark.parametrize("k,stride", [(1, 1), (3, 1), (2, 2)])
def test_conv_bias_under_autocast(rng, k, stride):
    """The bias is in every output row, from the centre offset (k1, k3) or alone (k2 s2)."""
    x = random_cells(rng, (60, 30), dtype=torch.float32, channels=4)
    conv = Conv3d(4, 6, k, stride=stride, bias=True)
    with torch.no_grad():
        conv.bias.normal_()
    ref = conv(x).feats
    with autocast():
        y = conv(x).feats
        y.float().sum().backward()
    assert y.dtype == BF16 and rel(y, ref) <= TOL
    assert conv.bias.grad.dtype == torch.float32
    assert torch.allclose(conv.bias.grad, torch.full((1, 6), float(len(y))), rtol=1e-2)


@pytest.mark.parametrize("kind", ["submanifold_k3", "down_k2s2"])
def test_tolerance_rejects_a_missing_offset(rng, kind):
    """The tolerance separates rounding from a wrong sum: drop one kernel offset's contribution,
    or give one offset's weight gradient to its neighbour, and the error is far above TOL."""
    layer, x, target = _layer_input(rng, kind)
    n_out = len(layer(x))
    grad = torch.randn(n_out, 12)
    y32, _, gw32 = _run(layer, x, target, x.feats, grad)
    busiest = int(gw32.flatten(1).norm(dim=1).argmax())
    with torch.no_grad():
        saved = layer.weight[busiest].clone()
        layer.weight[busiest] = 0
        y_missing = layer(x).feats
        layer.weight[busiest] = saved
    swapped = gw32.clone()
    other = (busiest + 1) % gw32.shape[0]
    swapped[[busiest, other]] = gw32[[other, busiest]]
    assert rel(y_missing, y32) > 5 * TOL
    assert rel(swapped, gw32) > 5 * TOL


@pytest.mark.parametrize("norm_cls", [BatchNorm, LayerNorm])
def test_norms_compute_in_fp32_under_autocast(rng, norm_cls, monkeypatch):
    """bf16 features in, bf16 out; statistics and parameter gradients as in fp32 on the same
    values (CPU's native bf16 LayerNorm backward is off by 10-16 % in the parameter gradients;
    LayerNorm sums its own in blocks of 7 rows here)."""
    monkeypatch.setattr("minkunext.sparse.nn._LN_BLOCK_ELEMENTS", 7 * 16)
    torch.manual_seed(0)
    x = random_cells(rng, (200, 150), dtype=torch.float32, channels=16)
    feats = (x.feats * 3 + 5).to(BF16)
    grad = torch.randn(len(x), 16).to(BF16).float()  # exact in bf16: both runs see the same
    norm = norm_cls(16)

    def run(f):
        norm.zero_grad(set_to_none=True)
        f = f.detach().clone().requires_grad_(True)
        y = norm(x.replace(f)).feats
        (y.float() * grad).sum().backward()
        params = [p.grad for p in norm.parameters()]
        return y.detach(), f.grad, params

    y32, gx32, gp32 = run(feats.float())
    with autocast():
        y16, gx16, gp16 = run(feats)
    assert y16.dtype == BF16 and gx16.dtype == BF16
    assert rel(y16, y32) <= 1e-2 and rel(gx16, gx32) <= 1e-2
    for a, b in zip(gp16, gp32):
        assert a.dtype == torch.float32 and rel(a, b) <= 1e-4


@pytest.mark.parametrize("norm_cls", [BatchNorm, LayerNorm])
def test_norms_in_low_precision_inference_match_the_fp32_path(rng, norm_cls, monkeypatch):
    """Eval mode without gradients: the norm takes bf16 features directly (no fp32 copy) and
    gives the fp32 computation within one bf16 step; in training mode, or with gradients on,
    BatchNorm keeps the fp32 path and LayerNorm the mixed-dtype one."""
    import minkunext.sparse.nn as snn
    torch.manual_seed(0)
    x = random_cells(rng, (200, 150), dtype=torch.float32, channels=16)
    feats = (x.feats * 3 + 5).to(BF16)
    norm = norm_cls(16)
    with torch.no_grad():  # non-trivial statistics and parameters
        norm(x.replace(feats.float() * rng.uniform(0.5, 2)))
        weight, bias = list(norm.parameters())
        weight.copy_(torch.rand(16) + 0.5)
        bias.copy_(torch.randn(16) * 0.5)
    norm.eval()
    with torch.no_grad():
        ref = norm(x.replace(feats.float())).feats
    copies = []
    real_fp32 = snn._fp32
    monkeypatch.setattr(snn, "_fp32", lambda f: copies.append(f.dtype) or real_fp32(f))
    with torch.no_grad(), autocast():
        got = norm(x.replace(feats)).feats
    assert got.dtype == BF16 and copies == []  # no copy to fp32 in inference
    one_step = torch.finfo(BF16).eps * ref.abs()  # >= the bf16 spacing at |ref|
    assert bool(((got.float() - ref.to(BF16).float()).abs() <= one_step).all())
    with autocast():
        norm(x.replace(feats.clone().requires_grad_(True)))  # gradients on
    norm.train()
    with torch.no_grad(), autocast():
        norm(x.replace(feats))  # training mode (e.g. stage 1 of a multistaged step)
    # BatchNorm: the fp32 path in both; LayerNorm (no running statistics) on the CPU: the
    # mixed-dtype kernels, its parameter gradients summed in fp32 (the test above)
    assert copies == ([] if norm_cls is LayerNorm else [BF16, BF16])


def test_pooling_and_gem_return_fp32_under_autocast(rng):
    x = random_cells(rng, (300, 200), dtype=torch.float32, channels=8)
    xb = x.replace(x.feats.abs().to(BF16))
    x32 = x.replace(xb.feats.float())
    gem = GeM()
    with autocast():
        out = {"avg": global_avg_pool(xb), "max": global_max_pool(xb), "gem": gem(xb)}
    ref = {"avg": global_avg_pool(x32), "max": global_max_pool(x32), "gem": gem(x32)}
    for key in out:
        assert out[key].dtype == torch.float32, key
        assert rel(out[key], ref[key]) <= 1e-5, key


def _narrow_model():
    torch.manual_seed(0)
    return create_model("minkunext", planes=(8, 8, 16, 16, 16, 16, 8, 8), init_dim=8,
                        descriptor_dim=32)


def _descriptors_and_grads(model, clouds, enabled):
    model.zero_grad(set_to_none=True)
    with autocast(enabled):
        d = model(collate(clouds, 0.01))
    d.pow(2).sum().backward()
    return d.detach(), {n: p.grad for n, p in model.named_parameters()}


def test_minkunext_forward_backward_under_autocast(conv_path):
    """Training mode: descriptors at cosine >= 0.99 to fp32, a finite fp32 gradient for every
    parameter. Eval mode (BN as a fixed affine map): all gradients together at cosine >= 0.95 to
    fp32 (measured 0.98-0.997 over seeds, as for the whole net cast to bf16; the lower layers'
    gradients of this narrow untrained net are that sensitive to any rounding, and in training
    mode with 3 clouds' batch statistics a 0.4 % perturbation of the fp32 weights moves them as
    much as bf16 does)."""
    _network_level(conv_path)
    model = _narrow_model().train()
    clouds = street_batch(3, 1024, seed=3)
    d32, _ = _descriptors_and_grads(model, clouds, False)
    d16, g16 = _descriptors_and_grads(model, clouds, True)
    assert d16.dtype == torch.float32 and d16.shape == d32.shape
    cos = torch.nn.functional.cosine_similarity(d16, d32)
    assert float(cos.min()) >= 0.99, cos
    for name, p in model.named_parameters():
        assert g16[name] is not None, name
        assert g16[name].dtype == p.dtype == torch.float32, name
        assert bool(torch.isfinite(g16[name]).all()), name
    model = _narrow_model().eval()
    _, g32 = _descriptors_and_grads(model, clouds, False)
    _, g16 = _descriptors_and_grads(model, clouds, True)
    flat = [torch.cat([g[n].flatten() for n in sorted(g)]) for g in (g16, g32)]
    assert float(torch.nn.functional.cosine_similarity(*flat, dim=0)) >= 0.95


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.float16, BF16])
def test_minkunext_under_cuda_autocast(dtype):
    model = _narrow_model().cuda().train()
    clouds = street_batch(3, 1024, seed=3)
    d32 = model(collate(clouds, 0.01, device="cuda")).detach()
    with autocast(device="cuda", dtype=dtype):
        d16 = model(collate(clouds, 0.01, device="cuda"))
    assert d16.dtype == torch.float32
    assert float(torch.nn.functional.cosine_similarity(d16.detach(), d32).min()) >= 0.99
    d16.pow(2).sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and bool(torch.isfinite(p.grad).all()), name


def test_minkunext_inference_under_autocast(conv_path):
    _network_level(conv_path)
    model = _narrow_model().eval()
    clouds = street_batch(2, 1024, seed=4)
    with torch.inference_mode():
        d32 = model(collate(clouds, 0.01))
        with autocast():
            d16 = model(collate(clouds, 0.01))
    assert d16.dtype == torch.float32
    assert float(torch.nn.functional.cosine_similarity(d16, d32).min()) >= 0.99


@pytest.mark.parametrize("kind", ["submanifold_k3", "down_k2s2", "transposed_k2s2_target"])
def test_outside_autocast_unchanged(rng, kind):
    """No autocast (or autocast disabled): fp32 stays fp32, bit for bit the same result; float64
    stays float64 even inside an enabled autocast region; mismatched dtypes still raise."""
    layer, x, target = _layer_input(rng, kind)
    grad = torch.randn(len(layer(x) if target is None else layer(x, target)), 12)
    y, gx, gw = _run(layer, x, target, x.feats, grad)
    with autocast(enabled=False):
        y2, gx2, gw2 = _run(layer, x, target, x.feats, grad)
    assert y.dtype == gx.dtype == gw.dtype == torch.float32
    assert torch.equal(y, y2) and torch.equal(gx, gx2) and torch.equal(gw, gw2)
    assert autocast_dtype(x.feats) is None
    layer64 = layer.double()
    x64 = x.replace(x.feats.double())
    t64 = None if target is None else target.replace(target.feats.double())
    y64, gx64, gw64 = _run(layer64, x64, t64, x64.feats, grad.double())
    with autocast():
        assert autocast_dtype(x64.feats) is None
        y64a, gx64a, gw64a = _run(layer64, x64, t64, x64.feats, grad.double())
    assert y64a.dtype == gx64a.dtype == gw64a.dtype == torch.float64
    assert torch.equal(y64, y64a) and torch.equal(gx64, gx64a) and torch.equal(gw64, gw64a)
    assert rel(y64, y) <= 1e-6
    with pytest.raises(ValueError, match="features are torch.float32 but the weight is"):
        layer64(x)
    with autocast(), pytest.raises(ValueError, match="features are torch.float32 but the weight"):
        layer64(x)  # float64 is never cast, so the mismatch stands under autocast too


def test_fp32_model_outside_autocast_is_fp32():
    model = _narrow_model().eval()
    with torch.inference_mode():
        d = model(collate(street_batch(2, 512, seed=5), 0.01))
    assert d.dtype == torch.float32
    d64 = model.double()(collate(street_batch(2, 512, seed=5), 0.01, dtype=torch.float64))
    assert d64.dtype == torch.float64
    assert np.allclose(d64.detach().numpy(), d.numpy(), rtol=1e-4, atol=1e-6)


def test_embed_clouds_precision_bf16_tracks_fp32(monkeypatch, conv_path):
    _network_level(conv_path)
    import minkunext.embedding as emb
    from minkunext.data.toy import street_batch
    from minkunext.models import create_model
    torch.manual_seed(0)
    model = create_model("minkunext", planes=(8, 8, 16, 16, 16, 16, 8, 8), init_dim=8,
                         descriptor_dim=32)
    clouds = street_batch(4, 1500, seed=3)
    a = emb.embed_clouds(model, clouds, device="cpu", precision="fp32")
    b = emb.embed_clouds(model, clouds, device="cpu", precision="bf16")
    assert a.dtype == b.dtype == np.float32
    assert not np.array_equal(a, b)  # bf16 really ran
    cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert cos.min() > 0.999
    monkeypatch.setattr(emb, "_bf16_fast", lambda device: False)
    assert emb.resolve_precision("auto", "cpu") == "fp32"
    np.testing.assert_array_equal(emb.embed_clouds(model, clouds, device="cpu", precision="auto"), a)
    monkeypatch.setattr(emb, "_bf16_fast", lambda device: True)
    assert emb.resolve_precision("auto", "cpu") == "bf16"
    with pytest.raises(ValueError, match="precision"):
        emb.embed_clouds(model, clouds, device="cpu", precision="fp8")
