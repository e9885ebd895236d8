"""`u2rle predict` over a folder of real panoramas, side by side with HorizonNet's own inference.

    python benchmarks/bench_predict.py --horizonnet /path/to/HorizonNet \\
        [--hn-python /path/to/hn-venv/bin/python] [--panos DIR] [--rounds 1] [--chunk 6]

Both run in this one benchmark, on the same panoramas (default: the ZInD sample's 23
2048x1024 JPEGs), on the same machine, with random weights:

- ``u2rle predict`` end to end: background decode + resize, ResNet-50 + CPHC at 512x1024,
  both stages on every panorama (``always_refine``: the worst case; by default a panorama
  none of whose columns qualifies skips the refinement), the merge, the floor polygon
  and the JSON; overlays off; precision ``auto`` (bf16 + channels-last where the CPU
  runs bf16 in hardware, see ``u2rle.runtime.bf16_support``), the default batch size.
- HorizonNet (ResNet-50 + LSTM, fp32, as its inference.py runs) in its own environment
  (torch + torchvision), driven by ``horizonnet_worker.py``: with its post-processing and
  JSON (``post``), and the network pass alone (``raw``).

The folder is cut into chunks; each round runs every chunk through the three in turn,
rotating their order, so a load change on a shared machine hits all three alike. Rates
are panoramas / summed seconds over all chunks of a round; the median over rounds is
recorded, with each chunk's seconds in ``runs``.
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


def _checkpoints(tmp: Path, width: int) -> dict[str, Path]:
    import torch

    from u2rle.model import ModelConfig, build_model
    from u2rle.train import TrainConfig, save_checkpoint

    out = {}
    for i, stage in enumerate(("initial", "refine")):
        torch.manual_seed(i)
        mcfg = ModelConfig(stage=stage, backbone="resnet50", compression="cphc")
        out[stage] = save_checkpoint(tmp / f"{stage}.pt", build_model(mcfg), TrainConfig(stage=stage, width=width,
                                                                                          model=mcfg))
    return out


class HorizonNetWorker:
    """HorizonNet's inference in its own interpreter, one command at a time."""

    def __init__(self, python: str, horizonnet: Path) -> None:
        self.proc = subprocess.Popen([python, str(Path(__file__).with_name("horizonnet_worker.py")), "--horizonnet",
                                      str(horizonnet)], stdin=subprocess.PIPE,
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
                    help="a Python with torch + torchvision for HorizonNet (default: $HORIZONNET_PYTHON, else "
                         "this one)")
    ap.add_argument("--panos", type=Path, default=_default_panos())
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--chunk", type=int, default=6, help="panoramas per alternation step")
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--precision", default="auto")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    import torch

    from u2rle.model.fuse import FusedConv2d
    from u2rle.predict import Predictor, collect_images, predict_files
    from u2rle.runtime import bf16_support

    panos = collect_images([args.panos])
    if not panos:
        raise SystemExit(f"{args.panos}: no panoramas")
    chunks = [panos[i : i + args.chunk] for i in range(0, len(panos), args.chunk)]
    with tempfile.TemporaryDirectory(prefix="u2rle-bench-predict-") as tmp_s:
        tmp = Path(tmp_s)
        ck = _checkpoints(tmp, args.width)
        predictor = Predictor(ck["initial"], ck["refine"], precision=args.precision, channels_last=None,
                              always_refine=True)
        chunk_dirs = []
        for j, c in enumerate(chunks):  # HorizonNet's worker reads a folder: one per chunk
            d = tmp / f"chunk{j}"
            d.mkdir()
            for p in c:
                (d / p.name).symlink_to(p.resolve())
            chunk_dirs.append(d)
        hn = HorizonNetWorker(args.hn_python, args.horizonnet)
        try:
            # warm-up: one panorama through each (allocators, oneDNN kernels)
            predict_files(predictor, chunks[0][:1], tmp / "warm", overlays=False, progress=False)
            warm = tmp / "warm-hn"
            warm.mkdir()
            (warm / chunks[0][0].name).symlink_to(chunks[0][0].resolve())
            hn.run("raw", warm)
            times: dict[str, list[list[float]]] = {"u2rle": [], "post": [], "raw": []}
            for r in range(args.rounds):
                per = {k: [] for k in times}
                for j, c in enumerate(chunks):
                    order = ["u2rle", "post", "raw"]
                    k = (r * len(chunks) + j) % 3
                    for what in order[k:] + order[:k]:
                        if what == "u2rle":
                            t0 = time.perf_counter()
                            status = predict_files(predictor, c, tmp / "u2rle", overlays=False, progress=False)
                            per[what].append(time.perf_counter() - t0)
                            if set(status.values()) != {"ok"}:
                                raise RuntimeError(f"u2rle predict failed: {status}")
                        else:
                            per[what].append(hn.run(what, chunk_dirs[j]))
                    print(f"round {r} chunk {j}: " + ", ".join(f"{k} {v[-1]:.1f}s" for k, v in per.items()),
                          file=sys.stderr, flush=True)
                for k in times:
                    times[k].append(per[k])
        finally:
            hn.close()
        hn_info = hn.info
    n = len(panos)
    rate = {k: median([n / sum(rnd) for rnd in v]) for k, v in times.items()}
    device = predictor.device
    cfg = {"panoramas": n, "source": str(args.panos), "image": "2048x1024 JPEG", "rounds": args.rounds,
           "chunk": args.chunk, "weights": "random",
           "u2rle": {"model": "ResNet-50 + CPHC, both stages on every panorama (always_refine)",
                     "input": f"{args.width // 2}x{args.width}", "precision": predictor.precision,
                     "channels_last": predictor.channels_last, "bf16_support": bf16_support(device),
                     "fused_convolutions": sum(isinstance(m, FusedConv2d) for m in predictor.initial.modules()),
                     "batch_size": predictor.default_batch_size, "decode": "2 background threads",
                     "outputs": "JSON (overlays off)", "torch": torch.__version__},
           "horizonnet": {"model": "ResNet-50 + LSTM (use_rnn)", "input": "512x1024", "precision": "fp32",
                          "code": str(args.horizonnet), "torch": hn_info.get("torch"),
                          "threads": hn_info.get("threads"),
                          "post": "inference.py's loop: PIL decode + bicubic resize, network, post-processing, JSON",
                          "raw": "the same loop, network pass only"}}
    recs = [
        record("predict_folder_panos_per_s", rate["u2rle"], "panos/s", cfg, runs=times["u2rle"]),
        record("horizonnet_folder_panos_per_s", rate["post"], "panos/s", cfg, runs=times["post"]),
        record("horizonnet_folder_panos_per_s/network_only", rate["raw"], "panos/s", cfg, runs=times["raw"]),
        record("predict_vs_horizonnet_ratio", rate["u2rle"] / rate["post"], "x", cfg,
               note="u2rle predict (both stages) panos/s over HorizonNet inference.py (with post-processing); "
                    "target >= 2"),
        record("predict_vs_horizonnet_network_only_ratio", rate["u2rle"] / rate["raw"], "x", cfg),
    ]
    emit(recs, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
