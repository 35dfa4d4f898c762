"""Whole-network benchmark: full-size MinkUNeXt and MinkLoc3Dv2 on 16 clouds of 4096 points.

Prints inference clouds/s, training forward+backward time per cloud, peak memory, MACs per cloud
(from the kernel maps), the fraction of this machine's dense GEMM rate measured in the same run,
kernel-map build share of the forward, and a per-layer breakdown.
Run: python benchmarks/network.py [--device cuda] [--models minkunext minkloc3dv2]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict

import torch

from minkunext.data.toy import street_batch
from minkunext.models import create_model
from minkunext.sparse import Conv3d, ConvTranspose3d, collate

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import gemm_rate, machine_line, timeit  # noqa: E402


def _rss_peak_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _reset_peak(device) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    else:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")


def _peak(device) -> float:
    if str(device).startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**20
    return _rss_peak_mb()


def per_layer(model, x):
    """Forward once with hooks: time and MACs of every convolution (by module name), and the
    (M, Cin, Cout) of every per-offset GEMM it performs (from the kernel maps)."""
    stats = defaultdict(lambda: {"ms": 0.0, "gmacs": 0.0, "kind": ""})
    shapes = []
    handles = []
    for name, m in model.named_modules():
        if isinstance(m, (Conv3d, ConvTranspose3d)):
            def pre(mod, inp, name=name):
                if torch.cuda.is_available():
                    torch.cuda.synchronize()
                mod._t0 = time.perf_counter()

            def post(mod, inp, out, name=name):
                if torch.cuda.is_available():
                    torch.cuda.synchronize()
                x_in = inp[0]
                key = ("kmap", x_in.cset.id, out.cset.id, mod.kernel_size, mod.dilation,
                       mod.transposed)
                kmap = x_in.manager.cache[key]
                s = stats[name]
                s["ms"] += (time.perf_counter() - mod._t0) * 1e3
                s["gmacs"] += kmap.num_pairs * mod.in_channels * mod.out_channels / 1e9
                shapes.extend((n, mod.in_channels, mod.out_channels) for n in kmap.counts if n)
                s["kind"] = (f"{'convtr' if mod.transposed else 'conv'} k{mod.kernel_size} "
                             f"s{mod.stride} {mod.in_channels}->{mod.out_channels} ts{x_in.stride}")
            handles += [m.register_forward_pre_hook(pre), m.register_forward_hook(post)]
    with torch.no_grad():
        model(x)
    for h in handles:
        h.remove()
    return dict(stats), shapes


def dense_equivalent_s(shapes, device, rounds: int = 3) -> float:
    """Time of exactly these GEMMs as plain dense torch.mm on contiguous operands (no gather,
    scatter, norm or activation): the roofline of this forward on this machine (best round)."""
    bufs = {}
    best = float("inf")
    for _ in range(rounds):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for m, cin, cout in shapes:
            key = (cin, cout)
            if key not in bufs or bufs[key][0].shape[0] < m:
                bufs[key] = (torch.randn(max(m, 1), cin, device=device),
                             torch.randn(cin, cout, device=device))
            a, w = bufs[key]
            torch.mm(a[:m], w)
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return best


def map_build_ms(model, clouds, device) -> float:
    """Kernel-map and coordinate-set build time of one forward (all maps built cold)."""
    from minkunext.sparse import kernel_map as km
    from minkunext.sparse import coords as co
    spent = [0.0]
    orig_build, orig_down = km.build_kernel_map, co.CoordinateManager.downsample

    def timed(fn):
        def wrapper(*a, **k):
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            r = fn(*a, **k)
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            spent[0] += time.perf_counter() - t0
            return r
        return wrapper
    import minkunext.sparse.conv as conv_mod
    conv_mod.build_kernel_map = timed(orig_build)
    co.CoordinateManager.downsample = timed(orig_down)
    try:
        with torch.no_grad():
            model(collate(clouds, 0.01, device=device))
    finally:
        conv_mod.build_kernel_map = orig_build
        co.CoordinateManager.downsample = orig_down
    return spent[0] * 1e3


def bench_model(name, clouds, device, repeat):
    torch.manual_seed(0)
    model = create_model(name).to(device)
    n = len(clouds)
    nparams = sum(p.numel() for p in model.parameters())
    model.eval()

    def infer():
        with torch.no_grad():
            return model(collate(clouds, 0.01, device=device))
    infer()
    _reset_peak(device)
    t_inf = timeit(infer, repeat=repeat, warmup=0)
    t_inf_best = timeit(infer, repeat=repeat, warmup=0, best=True)
    peak_inf = _peak(device)
    model.train()

    def train_step():
        model.zero_grad(set_to_none=True)
        out = model(collate(clouds, 0.01, device=device))
        out.pow(2).sum().backward()
    train_step()
    _reset_peak(device)
    t_train = timeit(train_step, repeat=max(2, repeat // 2), warmup=0)
    peak_train = _peak(device)
    model.eval()
    layers, shapes = per_layer(model, collate(clouds, 0.01, device=device))
    gmacs = sum(s["gmacs"] for s in layers.values())
    t_maps = map_build_ms(model, clouds, device)
    t_dense = dense_equivalent_s(shapes, device)
    return model, {
        "model": name, "params": nparams, "batch": n, "infer_s": t_inf, "clouds_per_s": n / t_inf,
        "train_s": t_train, "train_ms_per_cloud": t_train / n * 1e3, "peak_infer_mb": peak_inf,
        "peak_train_mb": peak_train, "gmacs_per_cloud": gmacs / n,
        "infer_gmac_s": gmacs / t_inf, "infer_best_s": t_inf_best,
        "infer_best_gmac_s": gmacs / t_inf_best, "map_ms": t_maps, "dense_equiv_s": t_dense,
        "layers": layers}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--models", nargs="+", default=["minkunext", "minkloc3dv2"])
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from minkunext.runtime import tune_cpu_allocator
    print(machine_line() + f", glibc allocator tuned: {tune_cpu_allocator()}")
    clouds = street_batch(16, 4096, seed=0)
    shape = (16384, 256, 256)
    print("dense GEMM reference: torch.mm [16384, 256] @ [256, 256], measured beside each model")
    results = []
    for name in args.models:
        _, r = bench_model(name, clouds, args.device, args.repeat)
        rate = gemm_rate(*shape, device=args.device, repeat=7)
        rate_best = gemm_rate(*shape, device=args.device, repeat=7, best=True)
        r["gemm_gmac_s"], r["gemm_best_gmac_s"] = rate, rate_best
        results.append(r)
        print(f"\n{name}: {r['params']:,} parameters, batch {r['batch']} x 4096 points "
              f"(GEMM reference: median {rate:.1f}, best {rate_best:.1f} GMAC/s)")
        print(f"  inference: {r['infer_s']:.3f} s/batch = {r['clouds_per_s']:.1f} clouds/s, peak "
              f"memory {r['peak_infer_mb']:.0f} MB")
        print(f"  training fwd+bwd: {r['train_s']:.3f} s/batch = {r['train_ms_per_cloud']:.1f} "
              f"ms/cloud, peak memory {r['peak_train_mb']:.0f} MB")
        print(f"  MACs: {r['gmacs_per_cloud']:.2f} GMAC/cloud; inference median "
              f"{r['infer_gmac_s']:.1f} GMAC/s = {100 * r['infer_gmac_s'] / rate:.1f} % of the "
              f"median GEMM rate; best {r['infer_best_gmac_s']:.1f} GMAC/s = "
              f"{100 * r['infer_best_gmac_s'] / rate_best:.1f} % of the best GEMM rate")
        print(f"  the same per-offset GEMMs as dense torch.mm take {r['dense_equiv_s']:.3f} s: "
              f"the forward runs at {100 * r['dense_equiv_s'] / r['infer_best_s']:.1f} % of that "
              f"roofline (best forward)")
        print(f"  kernel maps + coordinate sets: {r['map_ms']:.1f} ms = "
              f"{100 * r['map_ms'] / 1e3 / r['infer_s']:.1f} % of the forward")
        top = sorted(r["layers"].items(), key=lambda kv: -kv[1]["ms"])[:10]
        total_ms = sum(s["ms"] for s in r["layers"].values())
        print(f"  convolutions: {total_ms:.0f} ms of the forward; costliest layers:")
        for lname, s in top:
            print(f"    {lname:24s} {s['kind']:34s} {s['ms']:7.1f} ms {s['gmacs']:7.2f} GMAC "
                  f"{s['gmacs'] / max(s['ms'], 1e-9) * 1e3:6.1f} GMAC/s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine_line(), "results": results}, f,
                      indent=1)


if __name__ == "__main__":
    main()
