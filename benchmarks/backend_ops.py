"""Each op of a sparse convolution on each backend: forward, input gradient and weight gradient of
the k3 layer shapes of full-size MinkUNeXt, torch against the cpp kernel (every op on the
kernel, whatever its routing), interleaved round by round, fastest of ``--repeat`` rounds.

What ``cpp._fused`` routes is read off this table: an op runs on the kernel where it is faster.
Run: python benchmarks/backend_ops.py [--precision bf16] [--threads 2] [--repeat 5]
Smoke run: add --clouds 2 --points 1024 --repeat 1
"""
from __future__ import annotations

import argparse
import sys

import torch

from minkunext.data.toy import street_batch
from minkunext.sparse import backends, collate
from minkunext.sparse.backends import cpp

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import DTYPES, machine_line, timeit  # noqa: E402
from backends import _layer_setup  # noqa: E402

# (name, kind, kernel, stride, tensor stride, cin, cout): MinkUNeXt's k3 shapes, both ways
SHAPES = [(f"k3 {a}->{b} (ts{ts})", "conv", 3, 1, ts, a, b)
          for ts, a, b in [(2, 32, 128), (2, 128, 32), (4, 64, 256), (4, 256, 64),
                           (2, 128, 512), (2, 512, 128), (4, 192, 768), (4, 768, 192),
                           (8, 192, 768), (8, 768, 192), (16, 256, 1024), (16, 1024, 256)]]


def op_times(x, spec, dtype: torch.dtype, repeat: int) -> dict:
    """Fastest ms of fwd / dx / dw per backend, the backends interleaved in each round."""
    _, km, feats, w, _ = _layer_setup(x, spec)
    f, wt = feats.to(dtype), w.to(dtype)
    kernel = backends._CPP
    ref = kernel.fallback
    g = torch.randn(ref.forward(f, wt, km, None).shape).to(dtype)
    ops = {
        "fwd": lambda b: b.forward(f, wt, km, None),
        "dx": lambda b: b.backward(g, f, wt, km, True, False, dtype),
        "dw": lambda b: b.backward(g, f, wt, km, False, True, dtype),
    }
    best = {(b, op): float("inf") for b in ("torch", "cpp") for op in ops}
    for r in range(repeat + 1):  # the first round warms up
        for name, b in (("torch", ref), ("cpp", kernel)):
            for op, fn in ops.items():
                t = timeit(lambda: fn(b), repeat=1, warmup=0)
                if r:
                    best[name, op] = min(best[name, op], t)
    return {k: v * 1e3 for k, v in best.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--precision", choices=list(DTYPES), default="bf16")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--clouds", type=int, default=16)
    ap.add_argument("--points", type=int, default=4096)
    args = ap.parse_args()
    if not backends._CPP.available():
        sys.exit(f"the cpp backend is unavailable: {cpp.failure()}")
    torch.set_num_threads(args.threads)
    cpp.FUSE_ALL = True
    print(machine_line())
    print(f"{args.precision}, {args.threads} thread(s), cpp kernel on AMX: {cpp.amx_bf16()}")
    x = collate(street_batch(args.clouds, args.points, seed=0), 0.01)
    print(f"{'layer':24s} {'fwd torch':>9s} {'cpp':>7s} {'dx torch':>9s} {'cpp':>7s} "
          f"{'dw torch':>9s} {'cpp':>7s}   (ms; cpp speed-up fwd / dx / dw)")
    for spec in SHAPES:
        t = op_times(x, spec, DTYPES[args.precision], args.repeat)
        cells = " ".join(f"{t['torch', op]:9.1f} {t['cpp', op]:7.1f}" for op in ("fwd", "dx", "dw"))
        ups = " / ".join(f"{t['torch', op] / t['cpp', op]:.2f}x" for op in ("fwd", "dx", "dw"))
        print(f"{spec[0]:24s} {cells}   {ups}", flush=True)


if __name__ == "__main__":
    main()
