"""Run every benchmark case, one process per case, and write ``benchmarks/results.json``.

    python benchmarks/run_all.py                 # everything (about 15-20 minutes on 2 cores)
    python benchmarks/run_all.py --quick         # fewer repeats, 256x512 model cases only
    python benchmarks/run_all.py --only two_stage,render
    python benchmarks/run_all.py --only predict_folder --horizonnet /path/to/HorizonNet
                                                 # u2rle predict vs HorizonNet's inference, same torch
                                                 # build, fp32 with fp32 (and bf16 with bf16 on CPUs
                                                 # with bf16 in hardware)

``results.json`` is a list of records ``{"name", "value", "unit", "config", "env", ...}``;
run it on a quiet machine (these are wall-clock medians). Cases that start Ray run in a
private loopback-only network namespace when this runs as root with iproute2.
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from common import zind_sample  # noqa: E402


def _netns_prefix() -> list[str]:
    if os.geteuid() != 0:
        return []
    name = f"u2rle-bench-{os.getpid()}"
    try:
        subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True)
        subprocess.run(["ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"], check=True,
                       capture_output=True)
    except (OSError, subprocess.CalledProcessError):
        return []
    atexit.register(lambda: subprocess.run(["ip", "netns", "del", name], capture_output=True))
    return ["ip", "netns", "exec", name]


def cases(quick: bool, horizonnet: str | None = None, hn_python: str | None = None
          ) -> list[tuple[str, list[str], bool]]:
    """(label, argv, needs_ray); the HorizonNet comparison only with a HorizonNet checkout."""
    r = ["--repeats", "2" if quick else "3"]
    out = []
    widths = (512,) if quick else (512, 1024)
    for width in widths:
        for backbone in ("resnet18", "resnet50"):
            for comp in ("hcm", "cphc"):
                out.append((f"speed-{backbone}-{comp}-{width}",
                            ["bench_models.py", "speed", "--backbone", backbone, "--compression", comp,
                             "--width", str(width), *r], False))
    out += [
        ("two_stage", ["bench_models.py", "two_stage", "--repeats", "3" if quick else "5"], False),
        ("train_memory", ["bench_models.py", "train_memory", "--compression", "cphc", "--repeats", "2"], False),
        ("train_memory_hcm", ["bench_models.py", "train_memory", "--compression", "hcm", "--repeats", "2"], False),
        ("loader", ["bench_models.py", "loader", "--workers", "1"], False),
        ("model_cost", ["bench_models.py", "model_cost"], False),
        # data-parallel training: 2 gloo replicas (one thread each) against one, same global batch
        ("train_replicas", ["bench_models.py", "replicas", "--replicas", "2"], False),
        # model MAC/s against the machine's measured fp32 / bf16 matmul peak, same run and threads
        ("efficiency", ["bench_models.py", "efficiency", "--width", "1024", *r], False),
        # training in fp32 against bf16 autocast (the real-room recipes' encoders), alternated
        ("train_precision", ["bench_models.py", "train_precision", "--width", "512", *r], False),
        ("render", ["bench_render.py", "--width", "1024", "--n", "20" if quick else "40"], False),
        ("render_real", ["bench_render.py", "--width", "1024", "--n", "20" if quick else "40", "--appearance",
                         f"zind:{zind_sample()}"],
         False),
        ("merge", ["bench_merge.py", "--repeats", "3" if quick else "5"], False),
        ("sweep_overhead", ["bench_sweep.py", "overhead", "--trials", "4", "--marginal", "12"], True),
        ("cache_saving", ["bench_sweep.py", "cache_saving", "--seeds", "0,1"], True),
        # registering a model against a real MLflow HTTP server (the cluster setup)
        ("registration", ["bench_sweep.py", "registration", "--repeats", "3"], True),
        # the served model under load: 8 concurrent clients x 50 real panoramas (a real server)
        ("serve", ["bench_serve.py", "--clients", "8", "--requests", "20" if quick else "50"], True),
        # where predict's time goes, per layer group and stage (the tables of docs/speed.md), and
        # what folding + fusion buys in fp32
        ("profile", ["profile_predict.py", "--repeats", "3" if quick else "5",
                     "--doc", str(ROOT / "docs" / "speed.md")], False),
        # `u2rle predict` end to end with the Lite convolutions' padded copies against without
        ("predict_padding", ["bench_padding.py", "--rounds", "2" if quick else "3"], False),
        # the GPU recipe: measured on CUDA, "not measured" records elsewhere
        ("gpu_check", ["gpu_check.py"], False),
    ]
    if horizonnet:
        out.append(("predict_folder", ["bench_predict.py", "--horizonnet", horizonnet,
                                       *(["--hn-python", hn_python] if hn_python else []),
                                       "--rounds", "1" if quick else "2"], False))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", help="comma-separated case labels (prefix match)")
    ap.add_argument("--out", type=Path, default=HERE / "results.json")
    ap.add_argument("--merge-into", action="store_true", help="update the records of --out instead of replacing it")
    ap.add_argument("--horizonnet", default=os.environ.get("HORIZONNET_PATH"),
                    help="a checkout of sunset1995/HorizonNet (adds the predict_folder case)")
    ap.add_argument("--hn-python", default=os.environ.get("HORIZONNET_PYTHON"),
                    help="the Python that runs HorizonNet (default: this one, the same torch build)")
    args = ap.parse_args(argv)
    selected = cases(args.quick, args.horizonnet, args.hn_python)
    if args.only:
        wanted = args.only.split(",")
        selected = [c for c in selected if any(c[0].startswith(w) for w in wanted)]
    netns = _netns_prefix() if any(c[2] for c in selected) else []
    records: list[dict] = []
    failures = []
    env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0", MLFLOW_DISABLE_TELEMETRY="true",
               TQDM_DISABLE="1")
    if zind_sample().is_dir():
        env["U2RLE_ZIND_SAMPLE"] = str(zind_sample())
    for label, argv_, needs_ray in selected:
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as tmp:
            out_path = Path(tmp.name)
        cmd = [*(netns if needs_ray else []), sys.executable, str(HERE / argv_[0]), *argv_[1:], "--out", str(out_path)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=HERE, env=env, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        if proc.returncode != 0:
            failures.append(label)
            print(f"[{label}] FAILED in {dt:.0f}s:\n{proc.stderr[-3000:]}", file=sys.stderr)
            continue
        data = json.loads(out_path.read_text())
        out_path.unlink(missing_ok=True)
        recs = data if isinstance(data, list) else [data]
        for rec in recs:
            rec.setdefault("case", label)
        records += recs
        print(f"[{label}] {dt:.0f}s: " + ", ".join(
            f"{r['name']}={'not measured' if r['value'] is None else format(r['value'], '.4g')} {r['unit']}"
            for r in recs))
    if args.merge_into and args.out.is_file():
        old = [r for r in json.loads(args.out.read_text()) if r["name"] not in {x["name"] for x in records}]
        records = old + records
    args.out.write_text(json.dumps(records, indent=1, default=float) + "\n")
    print(f"wrote {len(records)} records to {args.out}" + (f"; failed: {failures}" if failures else ""))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
