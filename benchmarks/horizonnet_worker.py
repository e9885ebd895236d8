"""Timing worker for HorizonNet's own inference, run in HorizonNet's environment.

    HN_PYTHON benchmarks/horizonnet_worker.py --horizonnet /path/to/HorizonNet

It imports HorizonNet's ``model.HorizonNet`` and ``inference.inference`` from the checkout
given (nothing of it is copied here), builds ResNet-50 + LSTM with random weights, and
then answers commands on stdin, one JSON line each on stdout. Where ``torchvision`` does not
import beside this torch build, ``horizonnet_shim/`` stands in for it (torchvision's
ResNet-50 architecture in plain torch), so HorizonNet runs on the same build as u2rle; the
ready line says which (``torchvision``). ``--precision bf16`` runs HorizonNet's network
under the same CPU autocast as u2rle's bf16 (outputs cast back to fp32 for its numpy
post-processing).

    post DIR   a folder pass as HorizonNet's inference.py does it: PIL decode, bicubic resize to
           1024x512, the network, its post-processing (peak finding, wall generation,
           corner coordinates), one JSON file per panorama
    raw DIR    the same loop with the network pass only (no post-processing, no JSON)
    quit

Each answer: ``{"cmd", "s", "n"}`` (wall seconds over the folder's images, their number).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizonnet", type=Path, required=True, help="a checkout of sunset1995/HorizonNet")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    args = ap.parse_args()
    sys.path.insert(0, str(args.horizonnet.resolve()))

    import numpy as np
    import torch
    from PIL import Image

    try:
        import torchvision.models as tvm
        vision = f"torchvision {__import__('torchvision').__version__}"
    except (ImportError, OSError, RuntimeError):
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        sys.path.insert(0, str(Path(__file__).resolve().with_name("horizonnet_shim")))
        import torchvision.models as tvm
        vision = "shim (torchvision's ResNet-50 layout in plain torch)"

    if args.threads:
        torch.set_num_threads(args.threads)
    # random weights: HorizonNet asks torchvision for ImageNet weights, which would download
    resnet50 = tvm.resnet50
    tvm.resnet50 = lambda *a, **k: resnet50(weights=None)
    from inference import inference  # HorizonNet's
    from model import HorizonNet  # HorizonNet's

    torch.manual_seed(0)
    net = HorizonNet("resnet50", use_rnn=True).eval()
    if args.precision == "bf16":
        forward = net.forward

        def autocast_forward(x):
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return tuple(t.float() for t in forward(x))

        net.forward = autocast_forward
    device = torch.device("cpu")
    out_dir = Path(tempfile.mkdtemp(prefix="hn-out-"))

    def load(path: Path):
        img = Image.open(path)
        if img.size != (1024, 512):
            img = img.resize((1024, 512), Image.BICUBIC)
        arr = np.array(img)[..., :3].transpose([2, 0, 1]).copy()
        return torch.FloatTensor(np.array([arr / 255]))

    def folder(post: bool, paths: list[Path]) -> float:
        t0 = time.perf_counter()
        with torch.no_grad():
            for p in paths:
                x = load(p)
                if post:
                    cor_id, z0, z1, _ = inference(net=net, x=x, device=device)
                    (out_dir / f"{p.stem}.json").write_text(json.dumps(
                        {"z0": float(z0), "z1": float(z1), "uv": [[float(u), float(v)] for u, v in cor_id]}))
                else:
                    net(x.to(device))
        return time.perf_counter() - t0

    print(json.dumps({"ready": True, "torch": torch.__version__, "threads": torch.get_num_threads(),
                      "torchvision": vision, "precision": args.precision}), flush=True)
    for line in sys.stdin:
        cmd, _, where = line.strip().partition(" ")
        if cmd == "quit":
            break
        if cmd not in ("post", "raw") or not Path(where).is_dir():
            print(json.dumps({"error": f"bad command {line.strip()!r}"}), flush=True)
            continue
        paths = sorted(p for p in Path(where).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        print(json.dumps({"cmd": cmd, "s": folder(cmd == "post", paths), "n": len(paths)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
