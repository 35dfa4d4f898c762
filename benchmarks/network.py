"""Whole-network benchmark: full-size MinkUNeXt and MinkLoc3Dv2 on 16 clouds of 4096 points, in
fp32 and bf16 side by side (untrained weights: the time does not depend on them).

bf16 is the forward under ``minkunext.embedding.precision_context`` (torch.autocast to bf16), as
``embed_clouds(precision="bf16")`` runs it. Per model: MACs per cloud (from the kernel maps), the
kernel-map build time, and a table with one row per precision: inference clouds/s (batch 16) and
GMAC/s, batch-1 latency (one cloud through ``embed_clouds`` alone, median: what ``localize`` pays
per query), training forward+backward ms per cloud (forward under the precision, loss in fp32),
peak memory; the speeds each as a fraction of the dense GEMM rate of that precision's dtype (torch.mm
[16384, 256] @ [256, 256]) measured beside the model in the same run, the inference also against
the same per-offset GEMMs as dense torch.mm (roofline). Then the bf16-vs-fp32 descriptor cosine
(min and mean over the clouds) and the costliest layers, ms in each precision and the speed-up.
``--json``: every figure, per model under ``precision`` -> ``fp32`` / ``bf16``.
Run: python benchmarks/network.py [--device cuda] [--models minkunext minkloc3dv2]
     [--precision fp32 bf16] [--threads 2] [--repeat 3] [--json FILE]
--load N: N competing busy processes during the measurement; --backend torch|cpp|triton|auto.
Smoke run (small, not the figures): add --clouds 2 --points 1024 --repeat 1
"""
from __future__ import annotations

import argparse
import atexit
import copy
import json
import sys
import time
from collections import defaultdict

import torch

from minkunext.data.toy import street_batch
from minkunext.embedding import embed_clouds, precision_context
from minkunext.models import create_model
from minkunext.sparse import Conv3d, ConvTranspose3d, collate
from minkunext.sparse.backends.limits import _bucket

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import (DTYPES, add_load_args, add_precision_arg, apply_backend, busy,  # noqa: E402
                     gemm_rate, machine_line, timeit)

GEMM_SHAPE = (16384, 256, 256)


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


def per_layer(model, x, precision="fp32"):
    """Forward once in ``precision`` with hooks: time and MACs of every convolution (by module
    name), and the (M, Cin, Cout) of every per-offset GEMM it performs (from the kernel maps)."""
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
    with torch.no_grad(), precision_context(precision, x.feats.device):
        model(x)
    for h in handles:
        h.remove()
    return dict(stats), shapes


def dense_equivalent_s(shapes, device, dtype=torch.float32, rounds: int = 3) -> float:
    """Time of exactly these GEMMs as plain dense torch.mm in ``dtype`` on contiguous operands (no
    gather, scatter, norm or activation): the roofline of this forward on this machine (best
    round). CPU bf16 rows are padded to the sizes the convolution uses (see
    minkunext.sparse.functional: oneDNN compiles a kernel per shape)."""
    pad = str(device) == "cpu" and dtype != torch.float32
    bufs = {}
    best = float("inf")
    for _ in range(rounds):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for m, cin, cout in shapes:
            m = _bucket(m) if pad else m
            key = (cin, cout)
            if key not in bufs or bufs[key][0].shape[0] < m:
                bufs[key] = (torch.randn(max(m, 1), cin, device=device, dtype=dtype),
                             torch.randn(cin, cout, device=device, dtype=dtype))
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


def bench_precision(model, clouds, device, repeat, precision):
    """The figures of one precision (the model's BatchNorm statistics restored after training)."""
    n = len(clouds)
    batch = lambda: collate(clouds, 0.01, device=device)  # noqa: E731
    model.eval()

    def infer():
        with torch.no_grad(), precision_context(precision, device):
            return model(batch())
    desc = infer().float()
    _reset_peak(device)
    t_inf = timeit(infer, repeat=repeat, warmup=0)
    t_inf_best = timeit(infer, repeat=repeat, warmup=0, best=True)
    peak_inf = _peak(device)
    t_one = timeit(lambda: embed_clouds(model, clouds[:1], batch_size=1, device=device,
                                        precision=precision), repeat=max(5, 3 * repeat))
    state = copy.deepcopy(model.state_dict())
    model.train()

    def train_step():
        model.zero_grad(set_to_none=True)
        with precision_context(precision, device):
            out = model(batch())
        out.float().pow(2).sum().backward()  # the loss in fp32
    train_step()
    _reset_peak(device)
    t_train = timeit(train_step, repeat=max(2, repeat // 2), warmup=0)
    peak_train = _peak(device)
    model.zero_grad(set_to_none=True)
    model.load_state_dict(state)
    model.eval()
    layers, shapes = per_layer(model, batch(), precision)
    gmacs = sum(s["gmacs"] for s in layers.values())
    one, _ = per_layer(model, collate(clouds[:1], 0.01, device=device), precision)
    gmacs_one = sum(s["gmacs"] for s in one.values())
    dtype = DTYPES[precision]
    t_dense = dense_equivalent_s(shapes, device, dtype)
    rate = gemm_rate(*GEMM_SHAPE, device=device, dtype=dtype, repeat=7)
    rate_best = gemm_rate(*GEMM_SHAPE, device=device, dtype=dtype, repeat=7, best=True)
    return desc, {
        "infer_s": t_inf, "clouds_per_s": n / t_inf, "infer_best_s": t_inf_best,
        "infer_gmac_s": gmacs / t_inf, "infer_best_gmac_s": gmacs / t_inf_best,
        "gemm_gmac_s": rate, "gemm_best_gmac_s": rate_best, "infer_frac": gmacs / t_inf / rate,
        "infer_best_frac": gmacs / t_inf_best / rate_best, "dense_equiv_s": t_dense,
        "roofline_frac": t_dense / t_inf_best, "latency_ms": t_one * 1e3,
        "latency_gmacs": gmacs_one, "latency_frac": gmacs_one / t_one / rate,
        "train_s": t_train, "train_ms_per_cloud": t_train / n * 1e3,
        "train_frac": 3 * gmacs / t_train / rate, "peak_infer_mb": peak_inf,
        "peak_train_mb": peak_train, "gmacs_per_cloud": gmacs / n, "layers": layers}


def bench_model(name, clouds, device, repeat, precisions):
    torch.manual_seed(0)
    model = create_model(name).to(device)
    by, desc = {}, {}
    for p in precisions:
        desc[p], by[p] = bench_precision(model, clouds, device, repeat, p)
    r = {"model": name, "params": sum(p.numel() for p in model.parameters()),
         "batch": len(clouds), "points": len(clouds[0]),
         "gmacs_per_cloud": by[precisions[0]]["gmacs_per_cloud"],
         "map_ms": map_build_ms(model, clouds, device), "precision": by}
    if "fp32" in desc and "bf16" in desc:
        cos = torch.nn.functional.cosine_similarity(desc["fp32"], desc["bf16"], dim=1)
        r["bf16_vs_fp32_cosine_min"] = float(cos.min())
        r["bf16_vs_fp32_cosine_mean"] = float(cos.mean())
    return model, r


def report(r, precisions) -> None:
    by = r["precision"]
    print(f"\n{r['model']}: {r['params']:,} parameters, batch {r['batch']} x {r['points']} points, "
          f"{r['gmacs_per_cloud']:.2f} GMAC/cloud; kernel maps + coordinate sets "
          f"{r['map_ms']:.1f} ms = " + ", ".join(
              f"{100 * r['map_ms'] / 1e3 / by[p]['infer_s']:.1f} % of the {p} forward"
              for p in precisions))
    print(f"  {'':5s} {'clouds/s':>8s} {'GMAC/s':>7s} {'infer%':>6s} {'best%':>6s} {'roofl%':>6s} "
          f"{'b1 ms':>7s} {'b1 %':>5s} {'train ms/cl':>11s} {'train%':>6s} {'GEMM med':>8s} "
          f"{'GEMM best':>9s} {'peak MB inf/train':>17s}")
    for p in precisions:
        b = by[p]
        print(f"  {p:5s} {b['clouds_per_s']:8.1f} {b['infer_gmac_s']:7.1f} "
              f"{100 * b['infer_frac']:6.1f} {100 * b['infer_best_frac']:6.1f} "
              f"{100 * b['roofline_frac']:6.1f} {b['latency_ms']:7.1f} "
              f"{100 * b['latency_frac']:5.1f} {b['train_ms_per_cloud']:11.1f} "
              f"{100 * b['train_frac']:6.1f} {b['gemm_gmac_s']:8.1f} {b['gemm_best_gmac_s']:9.1f} "
              f"{b['peak_infer_mb']:8.0f}/{b['peak_train_mb']:.0f}")
    if "bf16_vs_fp32_cosine_min" in r:
        print(f"  bf16 vs fp32 descriptors: cosine min {r['bf16_vs_fp32_cosine_min']:.6f}, mean "
              f"{r['bf16_vs_fp32_cosine_mean']:.6f} over {r['batch']} clouds")
    first = by[precisions[0]]["layers"]
    top = sorted(first, key=lambda k: -first[k]["ms"])[:10]
    both = "fp32" in by and "bf16" in by
    print("  convolutions: " + ", ".join(
        f"{sum(s['ms'] for s in by[p]['layers'].values()):.0f} ms of the {p} forward"
        for p in precisions) + f"; costliest layers (by {precisions[0]} time):")
    print(f"    {'layer':24s} {'kind':34s} {'GMAC':>6s} "
          + " ".join(f"{p + ' ms':>8s} {p + ' GMAC/s':>11s}" for p in precisions)
          + (f" {'bf16 speed-up':>13s}" if both else ""))
    for lname in top:
        s = first[lname]
        print(f"    {lname:24s} {s['kind']:34s} {s['gmacs']:6.2f} " + " ".join(
            f"{by[p]['layers'][lname]['ms']:8.1f} "
            f"{s['gmacs'] / max(by[p]['layers'][lname]['ms'], 1e-9) * 1e3:11.1f}"
            for p in precisions) + (
            f" {by['fp32']['layers'][lname]['ms'] / by['bf16']['layers'][lname]['ms']:12.2f}x"
            if both else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--models", nargs="+", default=["minkunext", "minkloc3dv2"])
    add_precision_arg(ap)
    ap.add_argument("--clouds", type=int, default=16, help="batch size (16: the figures)")
    ap.add_argument("--points", type=int, default=4096, help="points per cloud (4096: the figures)")
    ap.add_argument("--json", help="also write the figures here")
    add_load_args(ap)
    args = ap.parse_args()
    args.precision = list(dict.fromkeys(args.precision))
    torch.set_num_threads(args.threads)
    from minkunext.runtime import tune_cpu_allocator
    print(machine_line() + f", glibc allocator tuned: {tune_cpu_allocator()}, "
          f"{apply_backend(args)}, {args.load} competing busy processes")
    atexit.register(busy(args.load).__enter__().__exit__)  # the load ends with the process
    clouds = street_batch(args.clouds, args.points, seed=0)
    m, k, n = GEMM_SHAPE
    print(f"precisions: {' '.join(args.precision)}; dense GEMM reference of each one's dtype: "
          f"torch.mm [{m}, {k}] @ [{k}, {n}], measured beside each model\n"
          "columns: infer% = inference GMAC/s / median GEMM rate; best% = best inference / best "
          "GEMM; roofl% = the same per-offset GEMMs as dense torch.mm / best inference; b1 = one "
          "cloud through embed_clouds alone (median); train% = 3 x MACs per fwd+bwd / median GEMM")
    results = []
    for name in args.models:
        _, r = bench_model(name, clouds, args.device, args.repeat, args.precision)
        results.append(r)
        report(r, args.precision)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": machine_line(), "gemm_shape": GEMM_SHAPE, "results": results},
                      f, indent=1)


if __name__ == "__main__":
    main()
