"""`u2rle predict` over a folder of real panoramas, side by side with HorizonNet's own inference.

    python benchmarks/bench_predict.py --horizonnet /path/to/HorizonNet \\
        [--hn-python PYTHON] [--panos DIR] [--rounds 1] [--chunk 6] \\
        [--models resnet50,efficientnet-lite0] [--precisions fp32,bf16]

Everything runs in this one benchmark, on the same panoramas (default: the ZInD sample's 23
2048x1024 JPEGs), on the same machine and torch build, with random weights (the cost of a
forward pass does not depend on them):

- ``u2rle predict`` end to end, per model: background decode + resize, both stages at
  512x1024 on every panorama (``always_refine``: the worst case; by default a panorama none
  of whose columns qualifies skips the refinement, see ``refine_share.py``), the merge, the
  floor polygon and the JSON; overlays off; the default batch size. Models: ``resnet50``
  (ResNet-50 + CPHC, the paper's) and ``efficientnet-lite0`` (EfficientNet-Lite0 + CPHC, LSTM
  128, one layer: the real-rooms recipe's).
- HorizonNet (ResNet-50 + LSTM, as its inference.py runs) driven by ``horizonnet_worker.py``
  (this interpreter unless ``--hn-python``; a torchvision stand-in where torchvision does not
  import): with its post-processing and JSON (``post``), and the network pass alone (``raw``).

Precision like for like: each precision of ``--precisions`` runs both sides at it (``bf16``:
u2rle's bf16 + channels-last, HorizonNet's network under the same CPU autocast). bf16 runs
only where the device does it in hardware (``u2rle.runtime.bf16_support``); elsewhere its
records say "not measured" and why, and ``auto`` is fp32 on both sides. The unsuffixed
records are precision ``auto`` against the same resolved precision for HorizonNet.

The folder is cut into chunks; each round runs every chunk through every contestant in
turn, rotating their order, so a load change on a shared machine hits all alike. Rates are
panoramas / summed seconds over all chunks of a round; the median over rounds is recorded,
with each chunk's seconds in ``runs``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import emit, median, record, zind_sample


def _default_panos() -> Path:
    return zind_sample() / "000" / "panos"


# model name -> (what the records call it, ModelConfig fields)
MODELS = {
    "resnet50": ("ResNet-50 + CPHC", {"backbone": "resnet50", "compression": "cphc"}),
    "efficientnet-lite0": ("EfficientNet-Lite0 + CPHC, LSTM 128, one layer",
                           {"backbone": "efficientnet-lite0", "compression": "cphc", "rnn_hidden": 128,
                            "rnn_layers": 1}),
}


def _checkpoints(tmp: Path, width: int, model: str) -> dict[str, Path]:
    import torch

    from u2rle.model import ModelConfig, build_model
    from u2rle.train import TrainConfig, save_checkpoint

    out = {}
    for i, stage in enumerate(("initial", "refine")):
        torch.manual_seed(i)
        mcfg = ModelConfig(stage=stage, **MODELS[model][1])
        out[stage] = save_checkpoint(tmp / f"{model}-{stage}.pt", build_model(mcfg),
                                     TrainConfig(stage=stage, width=width, model=mcfg))
    return out


class HorizonNetWorker:
    """HorizonNet's inference in its own interpreter, one command at a time."""

    def __init__(self, python: str, horizonnet: Path, precision: str = "fp32") -> None:
        self.proc = subprocess.Popen([python, str(Path(__file__).with_name("horizonnet_worker.py")), "--horizonnet",
                                      str(horizonnet), "--precision", precision], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        hello = self._read()
        if not hello.get("ready"):
            raise RuntimeError(f"HorizonNet worker did not start: {hello}")
        self.info = hello

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the HorizonNet worker exited (code {self.proc.poll()})")
        return json.loads(line)

    def run(self, cmd: str, folder: Path) -> float:
        self.proc.stdin.write(f"{cmd} {folder}\n")
        self.proc.stdin.flush()
        ans = self._read()
        if "error" in ans:
            raise RuntimeError(ans["error"])
        return float(ans["s"])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
            self.proc.wait(timeout=60)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizonnet", type=Path, required=True, help="a checkout of sunset1995/HorizonNet")
    ap.add_argument("--hn-python", default=os.environ.get("HORIZONNET_PYTHON", sys.executable),
                    help="the Python that runs HorizonNet (default: $HORIZONNET_PYTHON, else this one, the same "
                         "torch build)")
    ap.add_argument("--panos", type=Path, default=_default_panos())
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--chunk", type=int, default=6, help="panoramas per alternation step")
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--models", default="resnet50,efficientnet-lite0", help=f"of {', '.join(MODELS)}")
    ap.add_argument("--precisions", default="fp32,bf16", help="each run on both sides (fp32, bf16)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    import torch

    from u2rle.model import ModelConfig, build_model, count_parameters
    from u2rle.model.fuse import FusedConv2d
    from u2rle.predict import Predictor, collect_images, predict_files
    from u2rle.runtime import bf16_support, resolve_device

    models = args.models.split(",")
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise SystemExit(f"unknown models {unknown}; choose from {', '.join(MODELS)}")
    panos = collect_images([args.panos])
    if not panos:
        raise SystemExit(f"{args.panos}: no panoramas")
    native_bf16 = bf16_support(resolve_device("cpu"))
    auto = "bf16" if native_bf16 else "fp32"
    precisions = [p for p in dict.fromkeys(args.precisions.split(",")) if p in ("fp32", "bf16")]
    skipped = {p: "no bf16 in hardware on this CPU (no amx_bf16 / avx512_bf16): emulated bf16 is far slower "
                  "than fp32 on both sides, so it is not a like-for-like measure"
               for p in precisions if p == "bf16" and not native_bf16}
    run_precisions = [p for p in precisions if p not in skipped]
    if auto not in run_precisions:
        run_precisions.append(auto)
    chunks = [panos[i : i + args.chunk] for i in range(0, len(panos), args.chunk)]
    n = len(panos)
    recs: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="u2rle-bench-predict-") as tmp_s:
        tmp = Path(tmp_s)
        chunk_dirs = []
        for j, c in enumerate(chunks):  # HorizonNet's worker reads a folder: one per chunk
            d = tmp / f"chunk{j}"
            d.mkdir()
            for p in c:
                (d / p.name).symlink_to(p.resolve())
            chunk_dirs.append(d)
        warm = tmp / "warm-hn"
        warm.mkdir()
        (warm / chunks[0][0].name).symlink_to(chunks[0][0].resolve())
        ckpts = {m: _checkpoints(tmp, args.width, m) for m in models}
        params_m = {m: round(count_parameters(build_model(ModelConfig(stage="initial", **MODELS[m][1]))) / 1e6, 2)
                    for m in models}
        for prec in run_precisions:
            predictors = {m: Predictor(ckpts[m]["initial"], ckpts[m]["refine"], precision=prec, channels_last=None,
                                       always_refine=True) for m in models}
            hn = HorizonNetWorker(args.hn_python, args.horizonnet, prec)
            try:
                for pred in predictors.values():  # warm-up: allocators, oneDNN kernels
                    predict_files(pred, chunks[0][:1], tmp / "warm", overlays=False, progress=False)
                hn.run("raw", warm)
                order = [*models, "post", "raw"]
                times: dict[str, list[list[float]]] = {k: [] for k in order}
                for r in range(args.rounds):
                    per: dict[str, list[float]] = {k: [] for k in order}
                    for j, c in enumerate(chunks):
                        k = (r * len(chunks) + j) % len(order)
                        for what in order[k:] + order[:k]:
                            if what in predictors:
                                t0 = time.perf_counter()
                                status = predict_files(predictors[what], c, tmp / "u2rle", overlays=False,
                                                       progress=False)
                                per[what].append(time.perf_counter() - t0)
                                if set(status.values()) != {"ok"}:
                                    raise RuntimeError(f"u2rle predict failed: {status}")
                            else:
                                per[what].append(hn.run(what, chunk_dirs[j]))
                        print(f"{prec} round {r} chunk {j}: " + ", ".join(f"{k} {v[-1]:.1f}s" for k, v in per.items()),
                              file=sys.stderr, flush=True)
                    for k in order:
                        times[k].append(per[k])
            finally:
                hn.close()
            rate = {k: median([n / sum(rnd) for rnd in v]) for k, v in times.items()}
            hn_cfg = {"model": "ResNet-50 + LSTM (use_rnn)", "input": "512x1024", "precision": prec,
                      "autocast": "CPU bf16 autocast around the network" if prec == "bf16" else None,
                      "code": str(args.horizonnet), "torch": hn.info.get("torch"), "threads": hn.info.get("threads"),
                      "torchvision": hn.info.get("torchvision"),
                      "post": "inference.py's loop: PIL decode + bicubic resize, network, post-processing, JSON",
                      "raw": "the same loop, network pass only"}
            common = {"panoramas": n, "source": str(args.panos), "image": "2048x1024 JPEG", "rounds": args.rounds,
                      "chunk": args.chunk, "weights": "random", "precision": prec, "bf16_support": native_bf16,
                      "horizonnet": hn_cfg}
            names = ([""] if prec == auto else []) + [f"/{prec}"]
            recs += [record(f"horizonnet_folder_panos_per_s{s_}", rate["post"], "panos/s", common,
                            runs=times["post"]) for s_ in names]
            recs += [record(f"horizonnet_folder_panos_per_s/network_only{s_}", rate["raw"], "panos/s", common,
                            runs=times["raw"]) for s_ in names]
            for m, pred in predictors.items():
                cfg = {**common, **MODELS[m][1],
                       "params_m": params_m[m],  # as built and trained (folding merges the batch norms)
                       "u2rle": {"model": f"{MODELS[m][0]}, both stages on every panorama (always_refine)",
                                 "input": f"{args.width // 2}x{args.width}", "precision": pred.precision,
                                 "channels_last": pred.channels_last,
                                 "fused_convolutions": sum(isinstance(x, FusedConv2d) for x in pred.initial.modules()),
                                 "batch_size": pred.default_batch_size, "decode": "2 background threads",
                                 "outputs": "JSON (overlays off)", "torch": torch.__version__}}
                tag = "" if m == "resnet50" else f"/{m}"
                for s_ in names:
                    recs.append(record(f"predict_folder_panos_per_s{tag}{s_}", rate[m], "panos/s", cfg,
                                       runs=times[m]))
                    recs.append(record(f"predict_vs_horizonnet_ratio{tag}{s_}", rate[m] / rate["post"], "x", cfg,
                                       note="u2rle predict (both stages) panos/s over HorizonNet inference.py (with "
                                            "post-processing), both at the same precision"))
                    recs.append(record(f"predict_vs_horizonnet_network_only_ratio{tag}{s_}", rate[m] / rate["raw"],
                                       "x", cfg))
        for prec, why in skipped.items():
            for m in models:
                tag = "" if m == "resnet50" else f"/{m}"
                recs.append(record(f"predict_vs_horizonnet_ratio{tag}/{prec}", None, "x",
                                   {"precision": prec, "backbone": MODELS[m][1]["backbone"], "compression": "cphc",
                                    "reason": why}))
    emit(recs, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
