"""Synthetic renderer throughput on ONE core.

    python benchmarks/bench_render.py [--width 1024] [--n 40] [--profile default] [--out bench_render.json]
    python benchmarks/bench_render.py --appearance zind:../shared/data/zind_sample   # real textures

Renders ``--n`` different synthetic rooms (``open_synthetic(seed=0)``, furniture and the
full camera model on) after a warm-up, one thread everywhere (OpenCV, BLAS/OpenMP,
torch), and reports the median time per panorama as panoramas per second. Prints a JSON
record ``{"name": "synthetic_render_panos_per_s", "value": ..., "unit": "panos/s",
"config": {...}}`` and writes it to ``--out`` when given. With ``--appearance SOURCE``
every room wears real textures from an appearance bank cut from SOURCE (built once, not
timed) and has home clutter; the record is ``synthetic_render_real_appearance_panos_per_s``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from common import environment, portable  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description="synthetic panorama render rate on one core")
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--n", type=int, default=40, help="timed renders (distinct rooms), at least 20")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--profile", default="default", choices=["default", "far"])
    ap.add_argument("--no-degrade", action="store_true", help="skip noise, blur and JPEG")
    ap.add_argument("--appearance", default=None, help="appearance source, e.g. zind:PATH (bank built untimed)")
    ap.add_argument("--appearance-cache", default=None, help="bank cache folder (default: a temporary one)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.n < 20:
        ap.error("--n must be at least 20")

    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency, but the bench does not need it
        pass
    from u2rle.data.render import RENDER_VERSION, render_room
    from u2rle.data.synthetic import GENERATOR_VERSION, open_synthetic

    extra = {}
    if args.appearance:
        import tempfile

        cache = args.appearance_cache or tempfile.mkdtemp(prefix="u2rle-bank-")
        extra = dict(appearance=args.appearance, appearance_ratio=1.0, appearance_split="all",
                     appearance_cache=cache, clutter="home")
    ds = open_synthetic(n=args.warmup + args.n, seed=0, profile=args.profile, **extra)
    rooms = [ds.room(i)[0] for i in range(len(ds))]  # generation is not timed
    degrade = not args.no_degrade
    for room in rooms[: args.warmup]:
        render_room(room, args.width, degrade=degrade)
    times, cpu = [], []
    for room in rooms[args.warmup :]:
        t0, c0 = time.perf_counter(), time.process_time()
        render_room(room, args.width, degrade=degrade)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t = np.array(times)
    c = np.array(cpu)
    record = {
        "name": "synthetic_render_real_appearance_panos_per_s" if args.appearance else "synthetic_render_panos_per_s",
        "value": round(1.0 / float(np.median(t)), 2),
        "unit": "panos/s",
        "config": portable({
            "width": args.width,
            "height": args.width // 2,
            "renders": args.n,
            "warmup": args.warmup,
            "profile": args.profile,
            "degrade": degrade,
            "appearance": args.appearance,
            "appearance_ratio": 1.0 if args.appearance else 0.0,
            "clutter": "home" if args.appearance else "basic",
            "threads": 1,
            "median_ms": round(float(np.median(t)) * 1e3, 2),
            "p10_ms": round(float(np.percentile(t, 10)) * 1e3, 2),
            "p90_ms": round(float(np.percentile(t, 90)) * 1e3, 2),
            "mean_ms": round(float(t.mean()) * 1e3, 2),
            # CPU time of this process: less sensitive to other load on a shared machine
            "median_cpu_ms": round(float(np.median(c)) * 1e3, 2),
            "cpu_panos_per_s": round(1.0 / float(np.median(c)), 2),
            "renderer": RENDER_VERSION,
            "generator": GENERATOR_VERSION,
            "opencv": cv2.__version__,
            "numpy": np.__version__,
            "machine": platform.machine(),
            "processor": platform.processor() or platform.platform(),
        }),  # no machine's paths (the appearance source)
    }
    record["env"] = environment()  # commit, CPU and flags, torch, threads, load
    text = json.dumps(record)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
