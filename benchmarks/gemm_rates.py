"""Dense GEMM rates of this CPU through each library torch can reach: fp32 on torch's BLAS
(``torch.mm``: MKL on x86), fp32 on oneDNN (``mkldnn_linear``) and bf16 (``torch.mm``, oneDNN).

The network's convolutions are gathered GEMMs at these shapes: where oneDNN's fp32 is well above
the BLAS's, the BLAS is not using all of the CPU's vector width. Rounds interleave the three.
Run: python benchmarks/gemm_rates.py [--threads 1] [--repeat 5]
"""
from __future__ import annotations

import argparse
import sys

import torch

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import machine_line, timeit  # noqa: E402

# (rows, reduction, columns): the reference shape of benchmarks/network.py, MinkUNeXt's widest
# expanding k3 GEMM, a large square-ish product
SHAPES = [(16384, 256, 256), (16384, 192, 768), (4096, 1024, 1024)]


def ways(a: torch.Tensor, w: torch.Tensor) -> dict:
    """Each way of computing ``a @ w.t()``, a callable returning a dense tensor, by name."""
    out = {"fp32 BLAS": lambda: a @ w.t()}
    if torch.backends.mkldnn.is_available():
        am, wm = a.to_mkldnn(), w.to_mkldnn()
        out["fp32 oneDNN"] = lambda: torch._C._nn.mkldnn_linear(am, wm).to_dense()
    ab, wb = a.bfloat16(), w.bfloat16()
    out["bf16"] = lambda: ab @ wb.t()
    return out


def rates(m: int, k: int, n: int, repeat: int) -> dict:
    """Best GMAC/s of each way of computing an [m, k] @ [k, n] product."""
    ways_ = ways(torch.randn(m, k), torch.randn(n, k))
    best = {name: float("inf") for name in ways_}
    for r in range(repeat + 1):  # the first round warms up
        for name, fn in ways_.items():
            t = timeit(fn, repeat=1, warmup=0)
            if r:
                best[name] = min(best[name], t)
    return {name: m * k * n / t / 1e9 for name, t in best.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(machine_line())
    print(f"{args.threads} thread(s), best of {args.repeat} interleaved rounds, GMAC/s")
    for m, k, n in SHAPES:
        got = rates(m, k, n, args.repeat)
        cells = "  ".join(f"{name} {v:6.1f}" for name, v in got.items())
        print(f"[{m} x {k}] @ [{k} x {n}]  {cells}", flush=True)


if __name__ == "__main__":
    main()
