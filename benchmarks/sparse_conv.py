"""Per-layer-kind benchmark of the sparse convolutions on a realistic MinkUNeXt batch, in fp32
and bf16 side by side.

16 street-like clouds of 4096 points in [-1, 1], cell 0.01. For each layer kind of MinkUNeXt:
kernel-map build (the same in every precision), MACs (kernel-map pairs x Cin x Cout), then one row
per precision: forward and forward+backward times, achieved GMAC/s and the fraction of this
machine's dense GEMM rate of that precision's dtype measured in the same run (torch.mm [N_out, Cin]
@ [Cin, Cout]), and the speed-up over fp32. bf16 is the layer under
``minkunext.embedding.precision_context`` (torch.autocast to bf16, fp32 weights and input), as
``embed_clouds(precision="bf16")`` runs the network. Then the kernel-map share of the forward per
precision, the fp32 memory probe of the k3 256->1024 layer, and spconv side by side (fp32, when
importable). ``--json``: per layer, the figures of each precision under ``precision``.
Run: python benchmarks/sparse_conv.py [--device cuda] [--precision fp32 bf16] [--threads 2]
     [--repeat 5] [--json FILE]
--load N: N competing busy processes during the measurement; --backend torch|cpp|triton|auto.
Smoke run (small, not the figures): add --clouds 2 --points 1024 --repeat 1
"""
from __future__ import annotations

import argparse
import atexit
import json
import os
import subprocess
import sys

import torch

from minkunext.data.toy import street_batch
from minkunext.embedding import precision_context
from minkunext.sparse import Conv3d, ConvTranspose3d, collate
from minkunext.sparse.coords import CoordinateManager
from minkunext.sparse.kernel_map import build_kernel_map

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import (DTYPES, add_load_args, add_precision_arg, apply_backend, busy,  # noqa: E402
                     gemm_rate, machine_line, timeit)

# name, kind, kernel, stride, in tensor stride, Cin, Cout
LAYERS = [
    ("stem k5 1->32", "conv", 5, 1, 1, 1, 32),
    ("down k2 s2 32->64", "conv", 2, 2, 1, 32, 64),
    ("subm k3 32->128 (ts2)", "conv", 3, 1, 2, 32, 128),
    ("subm k3 128->32 (ts2)", "conv", 3, 1, 2, 128, 32),
    ("subm k3 64->256 (ts4)", "conv", 3, 1, 4, 64, 256),
    ("subm k3 256->1024 (ts16)", "conv", 3, 1, 16, 256, 1024),
    ("k1 128->512 (ts2)", "conv", 1, 1, 2, 128, 512),
    ("convtr k2 s2 256->192 (ts16->8)", "convtr", 2, 2, 16, 256, 192),
]


def input_at(x, ts: int):
    """The batch's cells at tensor stride ts (through strided convs, sharing the manager)."""
    cur = x
    while cur.stride < ts:
        cur = Conv3d(cur.num_channels, 1, 2, stride=2).to(x.feats.device)(cur)
    return cur


def fresh_map_time(x_in, layer, out_set, repeat=3):
    """Kernel-map build time with a cold cache."""
    def build():
        return build_kernel_map(x_in.cset, out_set, layer.kernel_size, layer.dilation,
                                layer.transposed)
    return timeit(build, repeat=repeat)


def run_layer(x, spec, device, repeat, precisions):
    name, kind, k, s, ts, cin, cout = spec
    base = input_at(x, ts)
    gen = torch.Generator().manual_seed(0)
    feats = torch.randn(len(base), cin, generator=gen).to(device)
    xin = base.replace(feats)
    if kind == "conv":
        layer = Conv3d(cin, cout, k, stride=s).to(device)
        out_set = xin.cset if s == 1 else xin.manager.downsample(xin.cset, s)
        fwd = lambda inp: layer(inp)  # noqa: E731
    else:
        layer = ConvTranspose3d(cin, cout, k, stride=s).to(device)
        fine = input_at(x, ts // s)
        out_set = fine.cset
        fwd = lambda inp: layer(inp, out_set)  # noqa: E731
    t_map = fresh_map_time(xin, layer, out_set)
    y = fwd(xin)  # builds and caches the map
    kmap = next(v for key, v in xin.manager.cache.items()
                if key[0] == "kmap" and key[1] == xin.cset.id and key[2] == out_set.id)
    macs = kmap.num_pairs * cin * cout
    xg = xin.replace(feats.clone().requires_grad_(True))
    row = {"layer": name, "cells_in": len(xin), "cells_out": len(y), "pairs": kmap.num_pairs,
           "gmacs": macs / 1e9, "map_ms": t_map * 1e3, "precision": {}}
    for p in precisions:
        grad = torch.ones(len(y), cout, device=device, dtype=DTYPES[p])

        def fwd_only():
            with torch.no_grad(), precision_context(p, device):
                fwd(xin)

        def fwd_bwd():
            layer.zero_grad(set_to_none=True)
            with precision_context(p, device):
                out = fwd(xg)
            out.feats.backward(grad)
        t_fwd = timeit(fwd_only, repeat=repeat)
        t_fb = timeit(fwd_bwd, repeat=repeat)
        rate = gemm_rate(max(len(y), 256), cin, cout, device=device, dtype=DTYPES[p])
        row["precision"][p] = {
            "fwd_ms": t_fwd * 1e3, "fwd_bwd_ms": t_fb * 1e3, "fwd_gmac_s": macs / t_fwd / 1e9,
            "fwd_bwd_gmac_s": 3 * macs / t_fb / 1e9, "gemm_gmac_s": rate,
            "fwd_frac": macs / t_fwd / 1e9 / rate, "fwd_bwd_frac": 3 * macs / t_fb / 1e9 / rate}
    return row


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def memory_probe(clouds: int = 16, points: int = 4096) -> dict:
    """Peak memory of fwd+bwd of the k3 256->1024 layer (fp32) vs input + output + weight grad
    (CPU: peak-RSS increase in a fresh process, Linux only)."""
    x = collate(street_batch(clouds, points), 0.01)
    base = input_at(x, 16)
    cin, cout = 256, 1024
    layer = Conv3d(cin, cout, 3)
    xin = base.replace(torch.randn(len(base), cin, requires_grad=True))
    out_set = xin.cset
    xin.manager.cached(("kmap", xin.cset.id, out_set.id, 3, 1, False),
                       lambda: build_kernel_map(xin.cset, out_set, 3, 1, False))
    grad = torch.ones(len(base), cout)
    layer(xin).feats.backward(grad)  # warm-up: first-call allocations are not the layer's
    layer.weight.grad = xin.feats.grad = None
    with open("/proc/self/clear_refs", "w") as f:  # reset the peak-RSS mark (VmHWM)
        f.write("5")
    before = _status_kb("VmRSS") * 1024
    y = layer(xin)
    y.feats.backward(grad)
    after = _status_kb("VmHWM") * 1024
    useful = (xin.feats.numel() + y.feats.numel() + layer.weight.numel()) * 4
    return {"peak_increase_mb": (after - before) / 2**20, "in_out_wgrad_mb": useful / 2**20,
            "ratio": (after - before) / useful}


def memory_probe_cuda(clouds: int = 16, points: int = 4096) -> dict:
    x = collate(street_batch(clouds, points), 0.01, device="cuda")
    base = input_at(x, 16)
    layer = Conv3d(256, 1024, 3).cuda()
    xin = base.replace(torch.randn(len(base), 256, device="cuda", requires_grad=True))
    y = layer(xin)  # build the map
    del y
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    start = torch.cuda.memory_allocated()
    y = layer(xin)
    y.feats.backward(torch.ones_like(y.feats))
    peak = torch.cuda.max_memory_allocated() - start
    useful = (xin.feats.numel() + y.feats.numel() + layer.weight.numel()) * 4
    return {"peak_increase_mb": peak / 2**20, "in_out_wgrad_mb": useful / 2**20,
            "ratio": peak / useful}


def spconv_side_by_side(python: str, repeat: int, threads: int):
    """spconv timings of the same layers from a subprocess, or None when spconv is absent."""
    probe = subprocess.run([python, "-c", "import spconv.pytorch"], capture_output=True)
    if probe.returncode != 0:
        return None
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_spconv_side.py")
    result = {}
    for mode in ("fwd", "fb"):
        run = subprocess.run([python, script, mode, str(repeat), str(threads)],
                             capture_output=True, text=True)
        if run.returncode != 0:
            lines = (run.stderr or run.stdout).strip().splitlines()
            result[f"_{mode}_error"] = f"exit {run.returncode}: " + (lines[-1] if lines else "")
            continue
        for name, v in json.loads(run.stdout.strip().splitlines()[-1]).items():
            result.setdefault(name, {}).update(v)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    add_precision_arg(ap)
    ap.add_argument("--clouds", type=int, default=16, help="batch size (16: the figures)")
    ap.add_argument("--points", type=int, default=4096, help="points per cloud (4096: the figures)")
    ap.add_argument("--json", help="also write the figures here")
    add_load_args(ap)
    ap.add_argument("--spconv-python", default=sys.executable,
                    help="interpreter with spconv installed, for the side-by-side run")
    ap.add_argument("--memory-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    precisions = list(dict.fromkeys(args.precision))
    torch.set_num_threads(args.threads)
    if args.memory_only:
        print(json.dumps(memory_probe(args.clouds, args.points)))
        return
    from minkunext.runtime import tune_cpu_allocator
    print(machine_line() + f", glibc allocator tuned: {tune_cpu_allocator()}, "
          f"{apply_backend(args)}, {args.load} competing busy processes")
    atexit.register(busy(args.load).__enter__().__exit__)  # the load ends with the process
    x = collate(street_batch(args.clouds, args.points), 0.01, device=args.device)
    print(f"batch: {args.clouds} clouds x {args.points} points -> {len(x)} cells at cell 0.01; "
          f"precisions {' '.join(precisions)}, each beside the GEMM rate of its dtype")
    rows = [run_layer(x, spec, args.device, args.repeat, precisions) for spec in LAYERS]
    print(f"{'layer':34s} {'cells':>7s} {'pairs':>8s} {'GMAC':>6s} {'map ms':>7s} {'prec':>5s} "
          f"{'fwd ms':>7s} {'f+b ms':>7s} {'fwd GMAC/s':>10s} {'f+b GMAC/s':>10s} {'GEMM':>6s} "
          f"{'fwd %':>6s} {'f+b %':>6s} {'vs fp32 fwd/f+b':>15s}")
    for r in rows:
        lead = (f"{r['layer']:34s} {r['cells_out']:7d} {r['pairs']:8d} {r['gmacs']:6.2f} "
                f"{r['map_ms']:7.1f}")
        for p, b in r["precision"].items():
            ref = r["precision"].get("fp32")
            vs = (f"{ref['fwd_ms'] / b['fwd_ms']:6.2f}x/{ref['fwd_bwd_ms'] / b['fwd_bwd_ms']:.2f}x"
                  if ref and p != "fp32" else "")
            print(f"{lead} {p:>5s} {b['fwd_ms']:7.1f} {b['fwd_bwd_ms']:7.1f} "
                  f"{b['fwd_gmac_s']:10.1f} {b['fwd_bwd_gmac_s']:10.1f} {b['gemm_gmac_s']:6.1f} "
                  f"{100 * b['fwd_frac']:6.1f} {100 * b['fwd_bwd_frac']:6.1f} {vs:>15s}")
            lead = " " * len(lead)
    total_map = sum(r["map_ms"] for r in rows)
    for p in precisions:
        total_fwd = sum(r["precision"][p]["fwd_ms"] for r in rows)
        print(f"kernel-map build / {p} forward conv time over these layers: {total_map:.1f} / "
              f"{total_fwd:.1f} ms = {100 * total_map / total_fwd:.1f} %")
    if args.device == "cpu":
        # fixed mmap threshold: large blocks are unmapped on free, so RSS follows live memory
        env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536")
        out = subprocess.run([sys.executable, __file__, "--memory-only", "--threads",
                              str(args.threads), "--clouds", str(args.clouds), "--points",
                              str(args.points)], capture_output=True, text=True, check=True,
                             env=env)
        mem = json.loads(out.stdout.strip().splitlines()[-1])
    else:
        mem = memory_probe_cuda(args.clouds, args.points)
    print(f"memory (fp32), fwd+bwd subm k3 256->1024: peak increase {mem['peak_increase_mb']:.1f} MB vs "
          f"input+output+weight grad {mem['in_out_wgrad_mb']:.1f} MB = {mem['ratio']:.2f}x")
    side = spconv_side_by_side(args.spconv_python, args.repeat, args.threads)
    if side is not None and "fp32" not in precisions:
        print("spconv: side-by-side is against our fp32 figures, not measured here (--precision)")
    elif side is None:
        print(f"spconv: not importable by {args.spconv_python}, side-by-side skipped "
              "(pip install spconv, or --spconv-python PATH of an environment that has it)")
    else:
        print("spconv 2.x side by side (same cells, rulebooks cached as our kernel maps):")
        for r in rows:
            r = dict(r, **r["precision"]["fp32"])
            sp = side.get(r["layer"], {})
            fwd = sp.get("fwd_ms")
            fb = sp.get("fwd_bwd_ms")
            print(f"  {r['layer']:34s} spconv fwd {fwd:7.1f} ms = {fwd / r['fwd_ms']:.2f}x ours"
                  + (f"; fwd+bwd {fb:7.1f} ms = {fb / r['fwd_bwd_ms']:.2f}x ours" if fb else ""))
        if side.get("_fb_error"):
            print(f"  spconv fwd+bwd failed: {side['_fb_error']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"layers": rows, "memory": mem, "machine": machine_line()}, f, indent=1)


if __name__ == "__main__":
    main()
