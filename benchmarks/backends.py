"""Sparse backends side by side, idle and under load: each layer kind of MinkUNeXt and the whole
full-size network, per backend (torch, the reference, and cpp), beside the dense GEMMs of the
same MACs measured in the same conditions.

For a layer, ``roof %`` is the time of its per-offset GEMMs as plain dense torch.mm (contiguous
operands, no gather / scatter; best of ``--repeat`` rounds, network.dense_equivalent_s) over the
backend's forward time: 100 % means the convolution runs
as fast as its arithmetic alone would on this machine. Each configuration (threads x load) is
measured in turn; ``--load N`` adds N busy processes competing for the cores (as the other
programs of a robot do). The network rows: inference clouds/s (batch 16) and training
forward+backward ms per cloud, and the largest descriptor difference of cpp vs torch.
Run: python benchmarks/backends.py [--threads 1 2] [--load 0 2] [--repeat 5] [--precision fp32]
     [--fuse-all] [--cpp-brgemm-only] [--no-network]
Smoke run: add --clouds 2 --points 1024 --repeat 1
"""
from __future__ import annotations

import argparse
import copy
import sys

import torch

from minkunext.data.toy import street_batch
from minkunext.models import create_model
from minkunext.sparse import Conv3d, ConvTranspose3d, collate
from minkunext.sparse.backends import set_backend
from minkunext.sparse.kernel_map import build_kernel_map

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import busy, machine_line, timeit  # noqa: E402
from network import dense_equivalent_s  # noqa: E402
from sparse_conv import LAYERS, input_at  # noqa: E402

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def _layer_setup(x, spec):
    name, kind, k, stride, ts, cin, cout = spec
    xi = input_at(x, ts)
    if kind == "conv":
        layer = Conv3d(cin, cout, k, stride=stride)
        out_set = xi.cset if stride == 1 else xi.manager.downsample(xi.cset, stride)
    else:
        layer = ConvTranspose3d(cin, cout, k, stride=stride)
        out_set = layer._generate(xi, ts // stride)
    km = build_kernel_map(xi.cset, out_set, k, 1, kind == "convtr")
    feats = torch.randn(len(xi.cset), cin)
    w = layer.weight.detach().clone()
    shapes = [(n, cin, cout) for n in km.counts if n]
    return name, km, feats, w, shapes


def layer_rows(x, repeat, precision, backends_):
    from minkunext.sparse.functional import sparse_conv
    dtype = DTYPES[precision]
    rows = []
    for spec in LAYERS:
        name, km, feats, w, shapes = _layer_setup(x, spec)
        roof = dense_equivalent_s(shapes, "cpu", dtype, rounds=repeat)
        row = {"layer": name, "pairs": km.num_pairs, "roof_ms": roof * 1e3}
        for b in backends_:
            set_backend(b)
            f = feats.clone().requires_grad_(True)
            wp = w.clone().requires_grad_(True)

            def fwd():
                with torch.no_grad(), torch.autocast("cpu", dtype=dtype,
                                                     enabled=dtype != torch.float32):
                    sparse_conv(f, wp, km)

            def fwd_bwd():
                with torch.autocast("cpu", dtype=dtype, enabled=dtype != torch.float32):
                    y = sparse_conv(f, wp, km)
                y.float().sum().backward()
            row[b] = {"fwd_ms": timeit(fwd, repeat=repeat) * 1e3,
                      "fwd_bwd_ms": timeit(fwd_bwd, repeat=repeat) * 1e3}
        rows.append(row)
    set_backend(None)
    return rows


def network_rows(clouds, repeat, precision, backends_):
    from minkunext.embedding import precision_context
    dtype = DTYPES[precision]
    torch.manual_seed(0)
    base = create_model("minkunext")
    x_of = lambda: collate(clouds, 0.01)  # noqa: E731 - a fresh manager: maps built each pass
    out, desc = {}, {}
    for b in backends_:
        set_backend(b)
        model = copy.deepcopy(base).eval()  # the same weights and norm statistics per backend

        def infer():
            with torch.no_grad(), precision_context(precision, torch.device("cpu")):
                return model(x_of())
        desc[b] = infer().float()
        t_inf = timeit(infer, repeat=repeat)
        model.train()

        def train():
            with torch.autocast("cpu", dtype=dtype, enabled=dtype != torch.float32):
                y = model(x_of())
            y.float().pow(2).sum().backward()
        t_tr = timeit(train, repeat=max(1, repeat // 2))
        out[b] = {"clouds_per_s": len(clouds) / t_inf, "train_ms_per_cloud": t_tr / len(clouds) * 1e3}
    set_backend(None)
    if "torch" in desc and "cpp" in desc:
        out["max_descriptor_diff"] = float((desc["cpp"] - desc["torch"]).abs().max())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--load", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--precision", choices=list(DTYPES), default="fp32")
    ap.add_argument("--backends", nargs="+", default=["torch", "cpp"], choices=["torch", "cpp"])
    ap.add_argument("--clouds", type=int, default=16)
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--no-network", action="store_true")
    ap.add_argument("--fuse-all", action="store_true",
                    help="every layer the cpp kernel can take runs on it (not only those it is "
                         "routed: cpp._fused)")
    ap.add_argument("--cpp-brgemm-only", action="store_true",
                    help="the cpp kernel without the BLAS sgemm (ATen's brgemm throughout)")
    args = ap.parse_args()
    from minkunext.sparse.backends import cpp
    if args.fuse_all:
        cpp.FUSE_ALL = True
    if args.cpp_brgemm_only:
        cpp.BLAS_MIN_K, cpp.WEIGHT_GRAD_BLAS = 0, False
    from minkunext.runtime import tune_cpu_allocator
    print(machine_line() + f", glibc allocator tuned: {tune_cpu_allocator()}, {args.precision}")
    clouds = street_batch(args.clouds, args.points, seed=0)
    x = collate(clouds, 0.01)
    bs = args.backends
    for threads in args.threads:
        torch.set_num_threads(threads)
        for load in args.load:
            with busy(load):
                rows = layer_rows(x, args.repeat, args.precision, bs)
                net = None if args.no_network else network_rows(clouds, max(1, args.repeat // 2),
                                                                args.precision, bs)
            print(f"\n{threads} thread(s), {load} competing busy process(es):")
            print(f"{'layer':34s} {'pairs':>8s} {'dense ms':>8s} " + " ".join(
                f"{b + ' fwd':>9s} {'roof %':>6s} {b + ' f+b':>9s}" for b in bs)
                + ("  cpp/torch fwd, f+b" if len(bs) == 2 else ""))
            for r in rows:
                line = f"{r['layer']:34s} {r['pairs']:8d} {r['roof_ms']:8.1f} " + " ".join(
                    f"{r[b]['fwd_ms']:9.1f} {100 * r['roof_ms'] / r[b]['fwd_ms']:6.0f} "
                    f"{r[b]['fwd_bwd_ms']:9.1f}" for b in bs)
                if len(bs) == 2:
                    a, c = r[bs[0]], r[bs[1]]
                    line += (f"  {a['fwd_ms'] / c['fwd_ms']:5.2f}x {a['fwd_bwd_ms'] / c['fwd_bwd_ms']:5.2f}x")
                print(line)
            if net:
                print("network (full-size MinkUNeXt, batch %d): " % len(clouds) + "; ".join(
                    f"{b} {net[b]['clouds_per_s']:.1f} clouds/s, train {net[b]['train_ms_per_cloud']:.0f} "
                    f"ms/cloud" for b in bs)
                    + (f"; cpp vs torch descriptors max |diff| {net['max_descriptor_diff']:.1e}"
                       if "max_descriptor_diff" in net else ""))


if __name__ == "__main__":
    main()
