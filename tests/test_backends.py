"""The sparse-convolution backend dispatcher and the cpp backend against the torch reference.

The convolution tests parametrised with the ``conv_path`` fixture (tests/conftest.py) also run
with the cpp backend selected (those in float64 run on torch); tests/test_cpp_kernel.py checks the
kernel's every path in fp32 and bf16 against float64; here: selection, fall back, the build name
and a whole network's descriptors and gradients, cpp vs torch."""
from __future__ import annotations

import logging

import pytest
import torch

from minkunext.data.toy import street_batch
from minkunext.models import create_model
from minkunext.sparse import backends, collate
from minkunext.sparse.backends import cpp

from conftest import network_pass

CPU = torch.device("cpu")
needs_cpp = pytest.mark.skipif(not backends._CPP.available(),
                               reason=f"cpp backend unavailable: {cpp.failure()}")


@pytest.fixture(autouse=True)
def _fresh_choice():
    backends.set_backend(None)
    yield
    backends.set_backend(None)


def test_environment_names_the_backend(monkeypatch):
    monkeypatch.setenv("MINKUNEXT_SPARSE_BACKEND", "torch")
    assert backends.backend_for(CPU, torch.float32).name == "torch"
    monkeypatch.setenv("MINKUNEXT_SPARSE_BACKEND", "triton-ish")
    with pytest.raises(ValueError, match="MINKUNEXT_SPARSE_BACKEND: unknown sparse backend "
                                         "'triton-ish'; choose from auto, torch, cpp, triton"):
        backends.backend_for(CPU, torch.float32)


def test_set_backend_rejects_unknown_names():
    with pytest.raises(ValueError, match="set_backend: unknown sparse backend 'fast'"):
        backends.set_backend("fast")


def test_use_backend_restores_the_previous_choice(monkeypatch):
    monkeypatch.setenv("MINKUNEXT_SPARSE_BACKEND", "torch")
    backends.set_backend("torch")
    with backends.use_backend("auto"):
        assert backends.requested() == "auto"
    assert backends.requested() == "torch"


def test_auto_runs_torch_and_says_so(monkeypatch):
    monkeypatch.delenv("MINKUNEXT_SPARSE_BACKEND", raising=False)
    assert backends.backend_for(CPU, torch.float32).name == "torch"
    assert backends.describe(CPU, torch.float32) == "torch (cpu, float32)"
    assert backends.used()["cpu float32"] == "torch"


@needs_cpp
def test_named_cpp_runs_cpu_fp32_and_bf16_but_not_float64(monkeypatch):
    monkeypatch.setenv("MINKUNEXT_SPARSE_BACKEND", "cpp")
    assert backends.backend_for(CPU, torch.float32).name == "cpp"
    assert backends.backend_for(CPU, torch.bfloat16).name == "cpp"
    assert backends.backend_for(CPU, torch.float64).name == "torch"
    assert backends.used() == {"cpu float32": "cpp", "cpu bfloat16": "cpp",
                               "cpu float64": "torch"}


def test_named_backend_that_cannot_run_falls_back_to_torch_once(monkeypatch, caplog):
    backends.set_backend("cpp")
    with caplog.at_level(logging.WARNING, logger="minkunext.sparse"):
        assert backends.backend_for(CPU, torch.float64).name == "torch"
        assert backends.backend_for(CPU, torch.float64).name == "torch"
    said = [r.getMessage() for r in caplog.records if "cannot run" in r.getMessage()]
    assert said == ["minkunext: sparse backend cpp cannot run cpu float64; using torch"]


def test_a_failed_build_is_said_once_and_torch_runs(monkeypatch, caplog, tmp_path):
    import torch.utils.cpp_extension as ext

    def no_compiler(**_kw):
        raise RuntimeError("Error building extension: c++: not found")
    monkeypatch.setattr(cpp, "_module", None)
    monkeypatch.setattr(cpp, "_failed", None)
    monkeypatch.setattr(ext, "load", no_compiler)
    monkeypatch.setenv("MINKUNEXT_CACHE", str(tmp_path))
    monkeypatch.setenv("MINKUNEXT_SPARSE_BACKEND", "cpp")
    with caplog.at_level(logging.WARNING, logger="minkunext.sparse"):
        assert backends.backend_for(CPU, torch.float32).name == "torch"
        backends.set_backend(None)
        assert backends.backend_for(CPU, torch.float32).name == "torch"
    said = [r.getMessage() for r in caplog.records if "unavailable" in r.getMessage()]
    assert len(said) == 1 and "c++: not found" in said[0], said
    assert cpp.failure() == "RuntimeError: Error building extension: c++: not found"
    x = collate(street_batch(2, 256, seed=3), 0.05)
    model = create_model("minkunext", planes=(4, 4, 8, 8, 8, 8, 4, 4), init_dim=4,
                         descriptor_dim=16).eval()
    with torch.no_grad():
        assert torch.isfinite(model(x)).all()


def test_build_name_follows_torch_version_and_cpu(monkeypatch):
    a = cpp.build_name()
    assert a.startswith("minkunext_sparse_t" + torch.__version__.split("+")[0].replace(".", "_"))
    monkeypatch.setattr(cpp, "_cpu_flags", lambda: "some other cpu")
    assert cpp.build_name() != a
    monkeypatch.setenv("MINKUNEXT_CACHE", "/somewhere")
    assert str(cpp.cache_dir()) == "/somewhere/cpp"


@needs_cpp
def test_network_descriptors_and_gradients_equal_torch_fp32():
    y_t, g_t = network_pass("torch")
    y_c, g_c = network_pass("cpp")
    assert float((y_c - y_t).abs().max()) <= 1e-5
    assert float((g_c - g_t).abs().max() / g_t.abs().max()) <= 1e-4


def _layer_pass(backend: str, dtype=None, cin: int = 32, cout: int = 48):
    from minkunext.sparse import Conv3d
    torch.manual_seed(0)
    x = collate(street_batch(3, 1024, seed=5), 0.02)
    feats = torch.randn(x.feats.shape[0], cin)
    feats = (feats.double() if dtype is None else feats).requires_grad_(True)
    conv = Conv3d(cin, cout, 3)
    if dtype is None:
        conv = conv.double()
    xs = type(x).from_set(x.cset, feats)
    with backends.use_backend(backend), torch.autocast("cpu", dtype=dtype or torch.bfloat16,
                                                       enabled=dtype is not None):
        y = conv(xs).feats.float()
    g = torch.randn(y.shape, generator=torch.Generator().manual_seed(1))
    y.backward(g.to(y.dtype))
    return y.detach().double(), feats.grad.double(), conv.weight.grad.double()


@needs_cpp
def test_layer_bf16_cpp_is_as_near_float64_as_torch_bf16():
    ref = _layer_pass("torch")
    cpp_bf16 = _layer_pass("cpp", torch.bfloat16)
    torch_bf16 = _layer_pass("torch", torch.bfloat16)
    for r, c, t, what in zip(ref, cpp_bf16, torch_bf16, ("output", "input grad", "weight grad")):
        err_c = float((c - r).abs().max() / r.abs().max())
        err_t = float((t - r).abs().max() / r.abs().max())
        # inputs and weight rounded to bf16 (2^-8 relative each), products summed in fp32 and
        # the result rounded once
        assert err_c <= 2e-2, (what, err_c)
        assert err_c <= 1.5 * err_t + 1e-3, (what, err_c, err_t)


def test_cpp_fuses_the_stem_and_narrow_k3_and_leaves_the_rest_to_torch():
    from minkunext.sparse import Conv3d, ConvTranspose3d
    from minkunext.sparse.kernel_map import build_kernel_map
    x = collate(street_batch(2, 512, seed=2), 0.02)
    down = x.manager.downsample(x.cset, 2)
    maps = {
        "k3": (build_kernel_map(x.cset, x.cset, 3, 1, False), Conv3d(8, 8, 3).weight),
        "k3 64->256": (build_kernel_map(x.cset, x.cset, 3, 1, False), Conv3d(64, 256, 3).weight),
        "k3 128->256": (build_kernel_map(x.cset, x.cset, 3, 1, False),
                        Conv3d(128, 256, 3).weight),
        "k1": (build_kernel_map(x.cset, x.cset, 1, 1, False), Conv3d(8, 8, 1).weight),
        "down": (build_kernel_map(x.cset, down, 2, 1, False), Conv3d(8, 8, 2, stride=2).weight),
        "up": (build_kernel_map(down, x.cset, 2, 1, True),
               ConvTranspose3d(32, 8, 2, stride=2).weight),  # K x Cin > 128: no table
        "stem": (build_kernel_map(x.cset, x.cset, 5, 1, False), Conv3d(1, 8, 5).weight),
    }
    fused = {name: cpp._fused(w, km) for name, (km, w) in maps.items()}
    assert fused == {"k3": True, "k3 64->256": True, "k3 128->256": False, "k1": False,
                     "down": False, "up": False, "stem": True}


def test_cpp_routes_bf16_on_amx_by_op_and_gemm_shape(monkeypatch):
    """bf16 on AMX: forward and input gradient of k3 layers whose gathered GEMM is at most
    192 x 768 weights with at most 512 inputs; weight gradients, the stem, k1, strided and
    transposed layers on torch. fp32 keeps its routing."""
    from minkunext.sparse import Conv3d
    from minkunext.sparse.kernel_map import build_kernel_map
    monkeypatch.setattr(cpp, "amx_bf16", lambda: True)
    x = collate(street_batch(2, 512, seed=2), 0.02)
    k3 = build_kernel_map(x.cset, x.cset, 3, 1, False)
    k5 = build_kernel_map(x.cset, x.cset, 5, 1, False)

    def ops(cin, cout, km=k3, k=3, dtype=torch.bfloat16):
        w = Conv3d(cin, cout, k).weight
        return tuple(cpp._fused(w, km, op, dtype) for op in ("fwd", "dx", "dw"))
    assert ops(64, 256) == (True, True, False)
    assert ops(192, 768) == (True, False, False)  # its input gradient reduces over 768
    assert ops(768, 192) == (False, True, False)
    assert ops(256, 1024) == (False, False, False)
    assert ops(1, 32, k5, 5) == (False, False, False)  # the stem
    assert ops(1, 32, k5, 5, torch.float32) == (True, True, True)
    assert ops(192, 768, dtype=torch.float32) == (False, False, False)
    monkeypatch.setattr(cpp, "AMX", False)
    assert ops(64, 256) == (True, True, True)


@needs_cpp
@pytest.mark.parametrize("cin,cout", [(192, 768), (768, 192)])
def test_bf16_routed_by_op_is_as_near_float64_as_torch_bf16(cin, cout, monkeypatch):
    """The AMX routing (forward on the kernel, a gradient on torch, or the reverse) gives each
    gradient from the op that ran it: as near float64 as torch's bf16 (any CPU: without AMX the
    kernel computes bf16 in fp32)."""
    monkeypatch.setattr(cpp, "amx_bf16", lambda: True)
    ref = _layer_pass("torch", None, cin, cout)
    cpp_bf16 = _layer_pass("cpp", torch.bfloat16, cin, cout)
    torch_bf16 = _layer_pass("torch", torch.bfloat16, cin, cout)
    for r, c, t, what in zip(ref, cpp_bf16, torch_bf16, ("output", "input grad", "weight grad")):
        err_c = float((c - r).abs().max() / r.abs().max())
        err_t = float((t - r).abs().max() / r.abs().max())
        assert err_c <= 2e-2, (what, err_c)
        assert err_c <= 1.5 * err_t + 1e-3, (what, err_c, err_t)
