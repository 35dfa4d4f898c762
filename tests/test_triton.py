"""The triton backend against the torch reference: on CPU through Triton's interpreter
(``TRITON_INTERPRET=1``, fp32 and fp16, tiny maps: it runs the kernels in numpy), on CUDA
compiled (marked ``cuda``). Every layer kind of MinkUNeXt: k3, the strided k2 downsampling, the
k2 transposed upsampling, the k5 stem, with and without bias; channel counts that need several
column tiles and channel blocks; the weight gradient split over its pairs."""
from __future__ import annotations

import pytest
import torch

from minkunext.data.toy import street_batch
from minkunext.models import create_model
from minkunext.sparse import Conv3d, ConvTranspose3d, SparseTensor, backends, collate
from minkunext.sparse.backends import triton_backend

from conftest import network_pass

pytestmark = pytest.mark.skipif(not triton_backend._triton_importable(),
                                reason=f"triton not importable: {triton_backend.failure()}")
CPU = torch.device("cpu")


@pytest.fixture
def interpreter(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    backends.set_backend(None)
    yield
    backends.set_backend(None)


def _layer(backend: str, conv, cloud, cin: int, dtype=torch.float32, seed: int = 0):
    torch.manual_seed(seed)
    feats = torch.randn(cloud.feats.shape[0], cin).to(dtype).requires_grad_(True)
    conv = conv.to(dtype)
    conv.zero_grad()
    x = type(cloud).from_set(cloud.cset, feats)
    with backends.use_backend(backend):
        y = conv(x)
        g = torch.randn(y.feats.shape, generator=torch.Generator().manual_seed(seed + 1))
        y.feats.backward(g.to(dtype))
    return [t.detach().double() for t in (y.feats, feats.grad, conv.weight.grad)]


def _cloud(points: int = 192, seed: int = 3):
    return collate(street_batch(2, points, seed=seed), 0.05)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def _down(cloud):
    torch.manual_seed(1)
    conv = Conv3d(24, 20, 2, stride=2, bias=True)
    return conv, cloud, 24


def _up(cloud):
    torch.manual_seed(2)
    down = cloud.manager.downsample(cloud.cset, 2)
    coarse = type(cloud).from_set(down, torch.zeros(len(down), 36))
    return ConvTranspose3d(36, 12, 2, stride=2), coarse, 36


LAYERS = {
    "k3 40->140 bias": lambda c: (Conv3d(40, 140, 3, bias=True), c, 40),  # 2 channel blocks, 2 tiles
    "k3 8->16": lambda c: (Conv3d(8, 16, 3), c, 8),
    "k2 stride 2": _down,
    "transposed k2 stride 2": _up,
    "k5 stem": lambda c: (Conv3d(1, 8, 5), c, 1),
}


@pytest.mark.parametrize("layer", LAYERS)
def test_interpreted_layer_equals_torch_fp32(interpreter, layer):
    conv, cloud, cin = LAYERS[layer](_cloud())
    ref = _layer("torch", conv, cloud, cin)
    got = _layer("triton", conv, cloud, cin)
    for what, a, b in zip(("output", "input grad", "weight grad"), got, ref):
        assert a.shape == b.shape, what
        assert _rel(a, b) <= 2e-6, (layer, what, _rel(a, b))


def test_interpreted_fp16_is_as_near_float64_as_torch_fp32_rounded_once(interpreter):
    conv, cloud, cin = LAYERS["k3 8->16"](_cloud())
    ref = _layer("torch", conv.double(), cloud, cin, torch.float64)
    got = _layer("triton", conv, cloud, cin, torch.float16)
    for what, a, b in zip(("output", "input grad", "weight grad"), got, ref):
        # fp16 inputs and weight (2^-11 relative each), fp32 sums, one rounding of the result
        assert _rel(a, b) <= 4e-3, (what, _rel(a, b))


def test_weight_gradient_split_over_pairs_sums_to_the_same(interpreter, monkeypatch):
    conv, cloud, cin = LAYERS["k3 8->16"](_cloud())
    whole = _layer("triton", conv, cloud, cin)[2]
    monkeypatch.setattr(triton_backend, "PAIRS_PER_SPLIT", 128)  # several splits per offset
    split = _layer("triton", conv, cloud, cin)[2]
    assert _rel(split, whole) <= 1e-6
    assert _rel(split, _layer("torch", conv, cloud, cin)[2]) <= 2e-6


def test_rows_beyond_one_program_and_empty_offsets(interpreter, monkeypatch):
    monkeypatch.setattr(triton_backend, "INTERPRETED_ROWS", 64)  # many row tiles, many skipped
    conv, cloud, cin = LAYERS["k3 8->16"](_cloud())
    for a, b in zip(_layer("triton", conv, cloud, cin), _layer("torch", conv, cloud, cin)):
        assert _rel(a, b) <= 2e-6


def test_network_descriptors_and_gradients_equal_torch(interpreter):
    y_t, g_t = network_pass("torch", 1, 96, 0.05, 16)
    y_r, g_r = network_pass("triton", 1, 96, 0.05, 16)
    assert float((y_r - y_t).abs().max()) <= 1e-5
    assert _rel(g_r, g_t) <= 1e-4


def test_triton_names_itself_and_falls_back_where_it_cannot_run(interpreter, monkeypatch):
    backends.set_backend("triton")
    assert backends.backend_for(CPU, torch.float32).name == "triton"
    assert backends.backend_for(CPU, torch.bfloat16).name == "torch"  # interpreter: no bf16 dot
    monkeypatch.delenv("TRITON_INTERPRET")
    backends.set_backend("triton")
    assert backends.backend_for(CPU, torch.float32).name == "torch"  # compiled: CUDA only


def test_one_by_one_layers_run_on_torch():
    cloud = _cloud()
    from minkunext.sparse.kernel_map import build_kernel_map
    k1 = build_kernel_map(cloud.cset, cloud.cset, 1, 1, False)
    k3 = build_kernel_map(cloud.cset, cloud.cset, 3, 1, False)
    assert not triton_backend.TritonBackend._fused(Conv3d(8, 8, 1).weight, k1)
    assert triton_backend.TritonBackend._fused(Conv3d(8, 8, 3).weight, k3)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_cuda_network_equals_torch(monkeypatch, dtype):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    dev = torch.device("cuda")

    def run(backend):
        torch.manual_seed(0)
        model = create_model("minkunext").to(dev).train()
        c = collate(street_batch(4, 4096, seed=5), 0.01)
        x = SparseTensor(c.coords.to(dev), c.feats.to(dev), batch_size=4)
        with backends.use_backend(backend), torch.autocast(
                "cuda", dtype=dtype, enabled=dtype != torch.float32):
            y = model(x)
        (y.float() * torch.randn(y.shape, device=dev,
                                 generator=torch.Generator(dev).manual_seed(1))).sum().backward()
        return y.detach().float(), torch.cat([p.grad.reshape(-1) for p in model.parameters()
                                              if p.grad is not None])
    y_t, g_t = run("torch")
    y_r, g_r = run("triton")
    tol = 1e-5 if dtype == torch.float32 else 3e-2
    assert float((y_r - y_t).abs().max()) <= tol
    assert _rel(g_r, g_t) <= (1e-4 if dtype == torch.float32 else 5e-2)
