"""MinkUNeXt side by side with MinkowskiEngine 0.5.4: same weights, same clouds, same threads.

Builds the released MinkUNeXt in MinkowskiEngine from the layer table (modules named as in the
authors' code, so their checkpoint layout is also ours), copies the weights of our model into it,
checks that both give the same descriptors, then times, interleaved in one process: MinkowskiEngine
fp32, ours fp32, ours bf16 (MinkowskiEngine's CPU kernels have no bf16), each from the same integer
cells (a new coordinate manager every pass, as for a new batch), beside the dense GEMM rate of
each dtype measured in the same run.

MinkowskiEngine is a measuring instrument here, never a dependency. Build 0.5.4 CPU-only from its
PyPI sdist (``python setup.py bdist_wheel --cpu_only --blas=openblas``, with libopenblas-dev; on
Python >= 3.10 its ``from collections import Sequence`` lines need ``collections.abc``) and run
this file with a python where both it and ``minkunext`` import.

Run: python benchmarks/vs_me.py [--clouds 16] [--points 4096] [--repeat 5] [--threads 2]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from torch import nn

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import gemm_rate, machine_line  # noqa: E402


def me_minkunext(ME):
    """The released MinkUNeXt in MinkowskiEngine (eval-mode equivalence and speed only)."""

    class LayerNorm(nn.Module):  # per-cell LayerNorm over channels, eps 1e-6
        def __init__(self, c):
            super().__init__()
            self.weight = nn.Parameter(torch.ones(c))
            self.bias = nn.Parameter(torch.zeros(c))

        def forward(self, x):
            f = nn.functional.layer_norm(x.F, (x.F.shape[1],), self.weight, self.bias, 1e-6)
            return ME.SparseTensor(f, coordinate_map_key=x.coordinate_map_key,
                                   coordinate_manager=x.coordinate_manager)

    def conv(i, o, k, s=1, bias=False):
        return ME.MinkowskiConvolution(i, o, kernel_size=k, stride=s, bias=bias, dimension=3)

    class Block(nn.Module):
        def __init__(self, i, o):
            super().__init__()
            self.conv, self.norm = conv(i, o, 1), LayerNorm(o)
            self.pwconv1, self.norm1 = conv(o, 4 * o, 3), LayerNorm(4 * o)
            self.pwconv2, self.norm2 = conv(4 * o, o, 3), LayerNorm(o)
            self.act = ME.MinkowskiGELU()
            self.downsample = (None if i == o else
                               nn.Sequential(conv(i, o, 1), ME.MinkowskiBatchNorm(o)))

        def forward(self, x):
            y = self.act(self.norm(self.conv(x)))
            y = self.act(self.norm1(self.pwconv1(y)))
            y = self.norm2(self.pwconv2(y))
            return self.act(y + (x if self.downsample is None else self.downsample(x)))

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            planes = (32, 64, 128, 256, 192, 192, 128, 128)
            self.conv0p1s1, self.bn0 = conv(1, 32, 5), ME.MinkowskiBatchNorm(32)
            c = 32
            for i in range(4):
                setattr(self, f"conv{i + 1}p{2 ** i}s2", conv(c, c, 2, 2))
                setattr(self, f"bn{i + 1}", ME.MinkowskiBatchNorm(c))
                setattr(self, f"block{i + 1}", nn.Sequential(Block(c, planes[i])))
                c = planes[i]
            skips = (128, 64, 32)
            for j in range(3):
                setattr(self, f"convtr{4 + j}p{16 // 2 ** j}s2", ME.MinkowskiConvolutionTranspose(
                    c, planes[4 + j], kernel_size=2, stride=2, dimension=3))
                setattr(self, f"bntr{4 + j}", ME.MinkowskiBatchNorm(planes[4 + j]))
                setattr(self, f"block{5 + j}",
                        nn.Sequential(Block(planes[4 + j] + skips[j], planes[4 + j])))
                c = planes[4 + j]
            self.relu = ME.MinkowskiReLU(inplace=True)
            self.final = conv(c, 512, 1, bias=True)
            self.GeM_pool = nn.Module()
            self.GeM_pool.p = nn.Parameter(torch.ones(1) * 3)
            self.pool = ME.MinkowskiGlobalAvgPooling()

        def forward(self, x):
            out = self.relu(self.bn0(self.conv0p1s1(x)))
            skips = [out]
            for i in range(4):
                out = self.relu(getattr(self, f"bn{i + 1}")(getattr(self, f"conv{i + 1}p{2 ** i}s2")(out)))
                out = getattr(self, f"block{i + 1}")(out)
                skips.append(out)
            for j in range(3):
                up = getattr(self, f"convtr{4 + j}p{16 // 2 ** j}s2")
                out = self.relu(getattr(self, f"bntr{4 + j}")(up(out)))
                out = getattr(self, f"block{5 + j}")(ME.cat(out, skips[3 - j]))
            out = self.final(out)
            p = self.GeM_pool.p
            powed = ME.SparseTensor(out.F.clamp(min=1e-6).pow(p),
                                    coordinate_map_key=out.coordinate_map_key,
                                    coordinate_manager=out.coordinate_manager)
            return self.pool(powed), powed, p

    return Net()


def copy_weights(me_net: nn.Module, ours: nn.Module) -> None:
    """Our state_dict onto the MinkowskiEngine network: ``weight`` -> ``kernel``, k=1 kernels 2-D."""
    sd = ours.state_dict()
    out = {}
    for key, target in me_net.state_dict().items():
        src = sd[key[: -len(".kernel")] + ".weight" if key.endswith(".kernel") else key]
        out[key] = src.reshape(target.shape).clone()
    me_net.load_state_dict(out, strict=True)


def me_descriptors(me_net, ME, coords: torch.Tensor) -> torch.Tensor:
    """Descriptors in batch order. MinkowskiEngine's own CPU global pooling (timed, as the
    authors' forward calls it) returns its rows permuted, and its coordinates do not say how when
    a batch holds several clouds, so the means are taken here from the per-cloud features."""
    x = ME.SparseTensor(torch.ones(coords.shape[0], 1), coordinates=coords.int())
    _, powed, p = me_net(x)
    return torch.stack([f.mean(0) for f in powed.decomposed_features]).pow(1.0 / p)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--clouds", type=int, default=16)
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    try:
        import MinkowskiEngine as ME
    except ImportError as e:
        raise SystemExit(f"MinkowskiEngine is not importable ({e}); build it with "
                         "tools/build-me.sh of the reference folder and run with that python")
    from minkunext.data.toy import street_batch
    from minkunext.embedding import precision_context
    from minkunext.models import create_model
    from minkunext.runtime import tune_cpu_allocator
    from minkunext.sparse import SparseTensor, collate

    torch.set_num_threads(args.threads)
    tune_cpu_allocator()
    torch.manual_seed(0)
    ours = create_model("minkunext").eval()
    with torch.no_grad():  # non-trivial norm statistics and affine parameters
        for name, t in ours.state_dict().items():
            if name.endswith(("running_mean", "bias")) and t.is_floating_point():
                t.normal_(0.0, 0.1)
            elif name.endswith(("running_var", "norm.weight", "norm1.weight", "norm2.weight")):
                t.uniform_(0.5, 1.5)
    me_net = me_minkunext(ME).eval()
    copy_weights(me_net, ours)
    coords = collate(street_batch(args.clouds, args.points), 0.01).coords
    n = args.clouds
    print(machine_line(), f"| MinkowskiEngine {ME.__version__}")
    print(f"full-size MinkUNeXt ({sum(p.numel() for p in ours.parameters()):,} parameters), "
          f"{n} clouds x {args.points} points -> {coords.shape[0]:,} cells")

    def run_ours(prec, c, b):
        x = SparseTensor(c, torch.ones(c.shape[0], 1), batch_size=b)
        with precision_context(prec, "cpu"):
            return ours(x).float()

    def run_me(c):
        return me_net(ME.SparseTensor(torch.ones(c.shape[0], 1), coordinates=c.int()))[0]

    one = coords[coords[:, 0] == 0]  # the first cloud alone: what a localisation query pays
    with torch.no_grad():
        d_me = me_descriptors(me_net, ME, coords)
        d32, d16 = run_ours("fp32", coords, n), run_ours("bf16", coords, n)
        rel = ((d32 - d_me).norm(dim=1) / d_me.norm(dim=1)).max().item()
        cos16 = torch.nn.functional.cosine_similarity(d16, d_me, dim=1).min().item()
        print(f"descriptors: ours fp32 vs MinkowskiEngine max relative difference {rel:.2e}; "
              f"ours bf16 vs MinkowskiEngine cosine min {cos16:.6f}")
        runs = {}
        for label, c, b in ((f"batch of {n}", coords, n), ("one cloud", one, 1)):
            runs[(label, "MinkowskiEngine fp32")] = lambda c=c: run_me(c)
            runs[(label, "ours fp32")] = lambda c=c, b=b: run_ours("fp32", c, b)
            runs[(label, "ours bf16")] = lambda c=c, b=b: run_ours("bf16", c, b)
        times = {k: [] for k in runs}
        for _ in range(args.repeat):  # interleaved: a noisy stretch of the host hits all of them
            for k, fn in runs.items():
                t0 = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t0)
    g32 = gemm_rate(16384, 256, 256, dtype=torch.float32)
    g16 = gemm_rate(16384, 256, 256, dtype=torch.bfloat16)
    print(f"dense GEMM [16384, 256] @ [256, 256] this run: fp32 {g32:.0f}, bf16 {g16:.0f} GMAC/s")
    print(f"{'':36s}{'median ms':>10s}{'best ms':>9s}{'clouds/s':>10s}{'vs ME':>8s}")
    for (label, name), ts in times.items():
        med = statistics.median(ts)
        me_t = statistics.median(times[(label, "MinkowskiEngine fp32")])
        clouds = n if label.startswith("batch") else 1
        print(f"{label + ': ' + name:36s}{med * 1e3:10.0f}{min(ts) * 1e3:9.0f}"
              f"{clouds / med:10.1f}{me_t / med:7.2f}x")
    if rel > 1e-3:
        raise SystemExit(f"descriptors differ (relative {rel:.2e}): the comparison is not like "
                         "with like")


if __name__ == "__main__":
    main()
