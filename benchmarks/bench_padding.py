"""`u2rle predict` end to end with the Lite encoders' padded copies against without them.

    python benchmarks/bench_padding.py [--model efficientnet-lite0] [--panos N] [--rounds 3]
        [--precisions fp32,bf16] [--out FILE]

``predict_files`` over the first ``--panos`` panoramas of the ZInD sample (both stages on
every panorama, overlays off, random weights, 512x1024), in each precision as `u2rle predict`
runs it (bf16 channels-last under autocast only where the CPU runs bf16 in hardware). Each
round runs the folder twice: once with every "SAME" wrap convolution through a padded copy of
its input (``same_wrap_conv2d_padded``, the definition), once with the default (edge windows,
no copy), so both arms see the same load. Records
``predict_padding_end_to_end_speedup/{model}[/bf16]``: the median seconds a panorama with the
copy over the median without, and whether the two arms wrote the same floor areas.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path
from unittest import mock

from bench_predict import MODELS, _checkpoints
from common import emit, record, zind_sample


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="efficientnet-lite0", choices=[m for m in MODELS if "lite" in m])
    ap.add_argument("--panos", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--precisions", help="comma-separated, of fp32, bf16 (default: fp32, and bf16 where the CPU "
                    "runs it in hardware)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    import torch

    from u2rle.model import efficientnet as effnet
    from u2rle.predict import Predictor, collect_images, predict_files
    from u2rle.runtime import bf16_support

    precisions = (args.precisions.split(",") if args.precisions else
                  ["fp32", *(["bf16"] if bf16_support(torch.device("cpu")) else [])])
    panos = collect_images([zind_sample() / "000" / "panos"])[: args.panos]
    if not panos:
        ap.error(f"no panoramas under {zind_sample() / '000' / 'panos'} (set U2RLE_ZIND_SAMPLE)")

    def padded(conv, x):
        return effnet.same_wrap_conv2d_padded(x, conv.weight, conv.bias, conv.stride[0], conv.groups)

    def areas(folder: Path) -> list[float | None]:
        return [json.loads(p.read_text()).get("area_m2") for p in sorted(folder.glob("*.json"))]

    recs = []
    with tempfile.TemporaryDirectory(prefix="u2rle-padding-") as tmp_s:
        tmp = Path(tmp_s)
        ck = _checkpoints(tmp, args.width, args.model)
        for prec in precisions:
            pred = Predictor(ck["initial"], ck["refine"], precision=prec, channels_last=None, always_refine=True)
            predict_files(pred, panos, tmp / "warm", overlays=False, progress=False)
            times: dict[str, list[float]] = {"copy": [], "windows": []}
            for r in range(args.rounds):
                for arm in ("copy", "windows"):
                    out = tmp / f"{prec}-{arm}-{r}"
                    copying = mock.patch.object(effnet.SameWrapConv2d, "forward", padded)
                    with copying if arm == "copy" else nullcontext():
                        t0 = time.perf_counter()
                        predict_files(pred, panos, out, overlays=False, progress=False)
                        times[arm].append((time.perf_counter() - t0) / len(panos))
            copy_s, win_s = (statistics.median(times[a]) for a in ("copy", "windows"))
            same = areas(tmp / f"{prec}-copy-0") == areas(tmp / f"{prec}-windows-0")
            cfg = {**MODELS[args.model][1], "input": f"{args.width // 2}x{args.width}", "precision": prec,
                   "channels_last": pred.channels_last, "panoramas": len(panos), "rounds": args.rounds,
                   "always_refine": True}
            suffix = "" if prec == "fp32" else f"/{prec}"
            recs.append(record(f"predict_padding_end_to_end_speedup/{args.model}{suffix}", copy_s / win_s, "x", cfg,
                               copy_s_per_pano=copy_s, windows_s_per_pano=win_s, same_areas=same,
                               note="predict_files over ZInD panoramas, both stages, overlays off; the padded "
                                    "copy over the default, alternated in one run"))
    emit(recs, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
