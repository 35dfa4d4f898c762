"""The layers of benchmarks/sparse_conv.py through spconv (run in a subprocess: spconv's CPU
backward has been seen to crash). Prints one JSON line {layer: {fwd_ms, fwd_bwd_ms}}."""
from __future__ import annotations

import json
import sys
import time

import torch

from minkunext.data.toy import street_batch
from minkunext.sparse import collate

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from sparse_conv import LAYERS, input_at  # noqa: E402


def _timeit(fn, repeat):
    fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return sorted(ts)[len(ts) // 2]


def main() -> None:
    import spconv.pytorch as sp
    mode, repeat, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    torch.set_num_threads(threads)
    x = collate(street_batch(16), 0.01)
    out = {}
    for name, kind, k, s, ts, cin, cout in LAYERS:
        base = input_at(x, ts)
        c = base.coords.clone()
        lo = c[:, 1:].min(0).values
        # spconv wants non-negative cells in units of the input's stride; keep the parity of the
        # coarser grid so that stride-2 groupings match ours
        lo = torch.div(lo, ts * 2, rounding_mode="floor") * ts * 2
        c[:, 1:] = (c[:, 1:] - lo) // ts
        shape = (c[:, 1:].max(0).values + 2).tolist()
        feats = torch.randn(len(base), cin)
        if kind == "conv" and s == 1:
            layer = sp.SubMConv3d(cin, cout, k, bias=False, indice_key="subm")
        elif kind == "conv":
            layer = sp.SparseConv3d(cin, cout, k, stride=s, bias=False)
        else:
            # transposed onto existing cells: spconv's inverse conv of a prior strided conv
            down = sp.SparseConv3d(cin, cin, 2, stride=2, bias=False, indice_key="down")
            layer = sp.SparseInverseConv3d(cin, cout, 2, indice_key="down", bias=False)
        grad = mode != "fwd"
        t = sp.SparseConvTensor(feats.clone().requires_grad_(grad), c.int(), shape, x.batch_size)
        if kind == "convtr":
            with torch.no_grad():
                t = down(t)
            t = t.replace_feature(torch.randn(t.features.shape[0], cin, requires_grad=grad))

        def run():
            y = layer(t)  # rulebooks are cached in t after the first (warm-up) call, as our maps
            if grad:
                y.features.sum().backward()
        if grad:
            out[name] = {"fwd_bwd_ms": _timeit(run, repeat) * 1e3}
        else:
            with torch.no_grad():
                out[name] = {"fwd_ms": _timeit(run, repeat) * 1e3}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
