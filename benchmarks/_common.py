"""Shared helpers of the benchmarks: timing, the machine's dense GEMM rate, the precisions."""
from __future__ import annotations

import ctypes
import os
import platform
import time

import torch


# the precisions a benchmark compares (``--precision``) and the dtype of each one's dense GEMMs;
# a forward in one runs under minkunext.embedding.precision_context, as embed_clouds does
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def add_precision_arg(ap) -> None:
    ap.add_argument("--precision", nargs="+", choices=list(DTYPES), default=list(DTYPES),
                    help="precision(s) to measure, each beside the dense GEMM rate of its dtype "
                         "(default: fp32 bf16)")


def timeit(fn, repeat: int = 5, warmup: int = 1, best: bool = False) -> float:
    """Median (or with ``best``, the fastest) wall time of ``fn()`` in seconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[0] if best else times[len(times) // 2]


def gemm_rate(m: int, k: int, n: int, device="cpu", dtype=torch.float32, repeat: int = 5,
              best: bool = False) -> float:
    """Dense torch.mm rate [m, k] @ [k, n] in GMAC/s on this machine: of the median run, or with
    ``best`` of the fastest (compare like with like: median with median, best with best)."""
    a = torch.randn(m, k, device=device, dtype=dtype)
    b = torch.randn(k, n, device=device, dtype=dtype)
    return m * k * n / timeit(lambda: torch.mm(a, b), repeat=repeat, best=best) / 1e9


def cpu_name() -> str:
    """The CPU's model name and its matrix / vector extensions (AMX, AVX-512, AVX2) and load."""
    from minkunext.sparse.backends.cpp import _cpu_flags  # the flags the kernel build names
    name, flags = platform.processor() or platform.machine(), set(_cpu_flags().split())
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    ext = [x for x, f in (("AMX", "amx_tile"), ("AVX-512", "avx512f"), ("AVX2", "avx2"))
           if f in flags]
    if flags and "amx_tile" not in flags:
        ext.append("no AMX")
    load = ""
    try:
        load = f", load average {os.getloadavg()[0]:.2f}"
    except OSError:
        pass
    return f"{name} ({', '.join(ext)}){load}" if ext else name + load


class MallInfo2(ctypes.Structure):
    """glibc's ``struct mallinfo2`` (bytes)."""
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                                               "usmblks", "fsmblks", "uordblks", "fordblks",
                                               "keepcost")]


def mallinfo2():
    """glibc's ``mallinfo2`` function (returns a MallInfo2), or None where it is missing."""
    try:
        f = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    f.restype = MallInfo2
    return f


def machine_line() -> str:
    dev = torch.cuda.get_device_name(0) if torch.cuda.is_available() else cpu_name()
    return (f"torch {torch.__version__}, threads {torch.get_num_threads()}, device: {dev}, "
            f"{platform.machine()}")


class busy:
    """``with busy(n):`` runs ``n`` competing busy processes (one core each) during the block,
    as other programs on a robot's computer would."""

    def __init__(self, n: int) -> None:
        self.n, self.procs = n, []

    def __enter__(self) -> "busy":
        import subprocess
        import sys
        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                      for _ in range(self.n)]
        if self.n:
            time.sleep(0.5)  # let them get their cores
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()


def add_load_args(ap) -> None:
    """``--load N`` (competing busy processes) and ``--backend`` (the sparse backend)."""
    ap.add_argument("--load", type=int, default=0,
                    help="competing busy processes during the measurement (default 0: idle)")
    ap.add_argument("--backend", choices=["auto", "torch", "cpp", "triton"], default=None,
                    help="sparse backend (default: MINKUNEXT_SPARSE_BACKEND or auto)")


def apply_backend(args) -> str:
    """Select ``args.backend``; the line that says which backend runs fp32 on the device."""
    from minkunext.sparse.backends import describe, set_backend
    if getattr(args, "backend", None):
        set_backend(args.backend)
    return f"sparse backend {describe(torch.device(getattr(args, 'device', 'cpu')), torch.float32)}"


def open_town(town, preset: str, seed: int):
    """Tune the allocator, print the machine and its GEMM rate, and return (town folder, area):
    the town's own area, or a town of ``preset`` / ``seed`` generated there when missing."""
    from pathlib import Path

    from minkunext.data.pnv.areas import find_area
    from minkunext.demo import town_or_reuse
    from minkunext.runtime import tune_cpu_allocator
    tune_cpu_allocator()
    print(machine_line())
    print(f"dense GEMM 20000x256x256 fp32: {gemm_rate(20000, 256, 256):.0f} GMAC/s")
    town = Path(town)
    area = find_area(town) if (town / "synth" / "area.json").is_file() else None
    return town, area or town_or_reuse(town, preset, seed, workers=None)


def open_protocol(town, preset: str, seed: int, protocol=None, holdout=None,
                  holdout_database: str = "near"):
    """``open_town``, then (town, training set, evaluation area, validation areas) of a sensor
    ``protocol`` (None: the town's own training set and test runs); with a ``holdout`` fraction
    the training set leaves out a validation split of its own runs (the one validation area)."""
    from minkunext.data.pnv.holdout import holdout_split
    from minkunext.data.pnv.sensors import protocol_sensors
    from minkunext.data.pnv.tuples import area_training_tuples, sensor_protocol
    town, area = open_town(town, preset, seed)
    base = area
    if protocol:
        ts, area = sensor_protocol(town, area, protocol)
    else:
        ts = area_training_tuples(town, area)
    if not holdout:
        return town, ts, area, []
    sensor = protocol_sensors(protocol)[0] if protocol else None
    whole = len(ts)
    ts, val = holdout_split(town, base, holdout, sensor=sensor, database=holdout_database)
    print(f"validation ({val.name}): {len(val.test_centres)} rectangle(s) holding "
          f"{whole - len(ts)} of the {whole} training submaps, left out of training")
    return town, ts, area, [(town, val)]


def train_and_evaluate(cfg, ts, town, area, run_dir, val_areas=()):
    """Train (or continue) ``cfg`` in ``run_dir`` validating on ``val_areas`` and evaluate it
    on ``area``: (training summary, evaluation) or (summary, None) when training stopped before
    it completed (said in one line: run again to continue)."""
    from minkunext.evaluation.benchmark import evaluate_area
    from minkunext.models import load_pretrained
    from minkunext.training.trainer import Trainer
    resume = (run_dir / "last.pth").is_file()
    summary = Trainer(cfg, ts, town, run_dir, val_areas=list(val_areas)).fit(resume=resume)
    if summary["status"] != "completed":
        print(f"{run_dir.name}: training {summary['status']} at epoch {summary['epochs']}; run "
              "again to continue")
        return summary, None
    model = load_pretrained(run_dir / "model.pth")
    return summary, evaluate_area(model, town, area, batch_size=16, progress=False)


def town_parser(doc: str):
    """An argument parser with --town, --preset, --seed and --protocol (the runners on a town)."""
    import argparse
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--town", required=True, help="town folder (generated with --preset if missing)")
    ap.add_argument("--preset", default="bench")
    ap.add_argument("--seed", type=int, default=0, help="town seed (when generated)")
    ap.add_argument("--protocol", help="sensor protocol (same-sensor, cross-sensor, ...)")
    ap.add_argument("--holdout", type=float, metavar="FRACTION",
                    help="hold this fraction of the training submaps out as a validation split "
                    "(validation every val_every epochs; the plateau_* keys read it)")
    from minkunext.choices import HOLDOUT_DATABASES
    ap.add_argument("--holdout-database", choices=HOLDOUT_DATABASES, default="near",
                    help="the validation database: the training submaps near the held-out "
                    "rectangles, or all of them (harder, slower)")
    return ap
