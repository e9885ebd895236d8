"""How much of the second network `u2rle predict` runs on real panoramas: the share of
columns, and of panoramas, that a merge policy can hand to the refinement stage.

    python benchmarks/refine_share.py --initial INITIAL.pt [--policy policy.json] [--panos DIR] \\
        [--width 512] [--out records.json]

The merge decision depends on the initial stage alone (its floor boundary's distance and
uncertainty, :meth:`u2rle.merge.MergePolicy.merge_mask`), so ``u2rle predict`` skips the
refinement stage's forward pass on every panorama none of whose columns qualifies: the
result is identical. This counts, on a folder of real panoramas (default: the ZInD sample's
panoramas), the columns that qualify and the panoramas that need the refinement stage under
the policy (default: the paper's 0.2 m / 5 m), and records them as ``refine_share/columns``
and ``refine_share/panoramas``, with the checkpoint and the policy in the record's config.
Only the initial stage runs (fp32, one thread by default).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
from common import emit, record, zind_sample

from u2rle.data.sample import read_panorama, resize_panorama
from u2rle.inference import forward_images
from u2rle.merge import MergePolicy
from u2rle.predict import DEFAULT_CAMERA_HEIGHT_M, load_policy
from u2rle.train import model_from_checkpoint

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def shares(initial: torch.nn.Module, width: int, policy: MergePolicy, paths: list[Path],
           camera_height_m: float) -> dict[str, float]:
    """The initial stage's merge masks of ``paths`` under ``policy`` (fp32, as ``predict``
    decides): the share of columns that qualify and of panoramas with any such column."""
    masks = []
    for path in paths:
        x = torch.from_numpy(np.ascontiguousarray(resize_panorama(read_panorama(path), width).transpose(2, 0, 1)))
        out = forward_images(initial, x[None], torch.device("cpu"), "fp32", False)
        masks.append(policy.merge_mask(out["floor"][0], out["sigma"][0], camera_height_m))
    m = np.stack(masks)
    return {"columns": float(m.mean()), "panoramas": float(m.any(axis=1).mean()), "n_panoramas": len(paths),
            "width": int(m.shape[1])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--initial", type=Path, required=True, help="initial-stage checkpoint")
    ap.add_argument("--policy", type=Path, help="a policy JSON (default: the paper's 0.2 m / 5 m)")
    ap.add_argument("--panos", type=Path, help="folder of panoramas (default: the ZInD sample's)")
    ap.add_argument("--width", type=int, help="model width (default: the checkpoint's)")
    ap.add_argument("--camera-height", type=float, default=DEFAULT_CAMERA_HEIGHT_M)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    panos = args.panos or zind_sample() / "000" / "panos"
    paths = sorted(p for p in panos.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise SystemExit(f"{panos}: no panoramas ({', '.join(IMAGE_SUFFIXES)})")
    initial, ckpt = model_from_checkpoint(args.initial, torch.device("cpu"))
    if "sigma" not in initial.outputs:
        raise SystemExit(f"{args.initial}: not an initial-stage checkpoint (no sigma head)")
    width = int(args.width or ckpt["config"].get("width", 1024))
    policy = load_policy(args.policy)
    got = shares(initial.eval(), width, policy, paths, args.camera_height)
    model = ckpt["config"].get("model", {})
    cfg = {"initial": args.initial.name, "backbone": model.get("backbone"), "pretrained": model.get("pretrained"),
           "policy": policy.to_dict(), "panos": panos.name,
           "n_panoramas": got["n_panoramas"], "width": got["width"], "camera_height_m": args.camera_height}
    records = [record("refine_share/columns", got["columns"], "fraction", cfg),
               record("refine_share/panoramas", got["panoramas"], "fraction", cfg)]
    print(f"{got['n_panoramas']} panoramas at width {got['width']}, policy {policy.to_dict()}: "
          f"{100 * got['columns']:.1f} % of columns qualify, {100 * got['panoramas']:.1f} % of panoramas "
          "need the refinement stage")
    emit(records, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
