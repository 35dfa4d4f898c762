"""benchmarks/gemm_rates.py times the same product through every library it names."""
import torch

from scripts import load_script


def test_every_way_computes_the_same_product():
    mod = load_script("benchmarks/gemm_rates.py")
    g = torch.Generator().manual_seed(0)
    a, w = torch.randn(37, 24, generator=g), torch.randn(19, 24, generator=g)
    want = a.double() @ w.double().t()
    got = mod.ways(a, w)
    assert "fp32 BLAS" in got and "bf16" in got
    for name, fn in got.items():
        out = fn().double()
        tol = 5e-2 if name == "bf16" else 1e-5
        assert out.shape == want.shape, name
        assert torch.allclose(out, want, rtol=tol, atol=tol * want.abs().max()), name


def test_rates_name_each_way_and_are_positive():
    mod = load_script("benchmarks/gemm_rates.py")
    r = mod.rates(64, 32, 16, repeat=1)
    assert set(r) == set(mod.ways(torch.zeros(1, 1), torch.zeros(1, 1)))
    assert all(v > 0 and v != float("inf") for v in r.values())
