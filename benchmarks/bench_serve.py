"""The served model under load: concurrent clients against a real ``mlflow models serve``.

    python benchmarks/bench_serve.py [--clients 8] [--requests 50] [--out results.json]

Packages a two-stage model (ResNet-18 + CPHC at 256x512, random weights: the numbers are
the serving stack's, not a trained model's; the policy merges every column, so both
stages run on every request), starts ``mlflow models serve -m FOLDER --env-manager local``
on 127.0.0.1, and sends ``--clients`` concurrent clients x ``--requests`` requests of real
ZInD panoramas (base64 JPEG). Every answer is checked against the same model run in
process on the same image (floor polygon to 1e-6 m): a wrong, failed or dropped request
is counted, never hidden. Records ``serve_p50_latency_s``, ``serve_p95_latency_s``,
``serve_requests_per_s`` and ``serve_failed_requests``.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ROOT, emit, record, zind_sample  # noqa: E402

WIDTH = 256
START_TIMEOUT_S = 240.0
REQUEST_TIMEOUT_S = 300.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _model_folder(work: Path) -> Path:
    """A model folder from two freshly initialised stages (a trial folder's layout)."""
    from pipelines.model_registry import save_model_folder
    from u2rle.config import save_config
    from u2rle.merge import MergePolicy
    from u2rle.model import ModelConfig, build_model
    from u2rle.train import TrainConfig, save_checkpoint

    trial = work / "trial"
    trial.mkdir(parents=True)
    stages = {}
    for i, stage in enumerate(("initial", "refine")):
        import torch

        torch.manual_seed(i)
        cfg = TrainConfig(stage=stage, width=WIDTH, model=ModelConfig(backbone="resnet18", compression="cphc",
                                                                      rnn_hidden=64, rnn_layers=1))
        path = trial / f"{stage}.pt"
        save_checkpoint(path, build_model(cfg.model).eval(), cfg)
        save_config(cfg, trial / f"{stage}.yaml")
        stages[stage] = str(path)
    policy = MergePolicy(u_threshold=0.0, distance_threshold=0.0).to_dict()  # every column: both stages run
    (trial / "result.json").write_text(json.dumps({"stages": stages, "policy": policy, "metrics": {}}))
    return save_model_folder(trial, work / "model")


def _post(url: str, image_b64: str) -> tuple[float, dict]:
    body = json.dumps({"dataframe_split": {"columns": ["image", "camera_height_m"],
                                           "data": [[image_b64, 1.6]]}}).encode()
    req = urllib.request.Request(url, data=body, headers={"Content-Type": "application/json"})
    t0 = time.perf_counter()
    with urllib.request.urlopen(req, timeout=REQUEST_TIMEOUT_S) as r:
        out = json.loads(r.read())
    return time.perf_counter() - t0, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--requests", type=int, default=50, help="per client")
    ap.add_argument("--images", type=int, default=8, help="distinct real panoramas cycled through")
    ap.add_argument("--zind", type=Path, default=zind_sample())
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    from u2rle.data.sample import read_panorama
    from u2rle.model_package import load_predictor

    paths = sorted((args.zind / "000" / "panos").glob("*.jpg"))[: args.images]
    if not paths:
        raise SystemExit(f"{args.zind}: no panoramas found (set U2RLE_ZIND_SAMPLE)")
    with tempfile.TemporaryDirectory(prefix="u2rle-serve-bench-") as tmp:
        work = Path(tmp)
        model = _model_folder(work)
        # the server's precision and layout rule (auto: bf16 + channels-last where the CPU runs
        # bf16), so the in-process answers are what a correct server returns bit for bit
        local = load_predictor(model, precision="auto", channels_last=None)
        expected = [np.asarray(local.predict_image(read_panorama(p), 1.6).to_json()["polygon_m"]) for p in paths]
        payloads = [base64.b64encode(p.read_bytes()).decode() for p in paths]
        port = _free_port()
        # the server runs `uvicorn` from this environment's bin folder
        env = dict(os.environ, MLFLOW_DISABLE_TELEMETRY="true", PYTHONPATH=str(ROOT),
                   PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
        cmd = [sys.executable, "-m", "mlflow", "models", "serve", "-m", str(model), "--env-manager", "local",
               "--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
        log = open(work / "serve.log", "w")  # noqa: SIM115 - closed below
        server = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        t_start = time.perf_counter()
        try:
            while True:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=2) as r:
                        if r.status == 200:
                            break
                except OSError:
                    pass
                if server.poll() is not None or time.perf_counter() - t_start > START_TIMEOUT_S:
                    raise SystemExit(f"mlflow models serve did not start:\n{(work / 'serve.log').read_text()[-3000:]}")
                time.sleep(0.5)
            start_s = time.perf_counter() - t_start
            url = f"http://127.0.0.1:{port}/invocations"
            _post(url, payloads[0])  # warm-up (not counted)

            def client(c: int) -> list[tuple[float, bool]]:
                out = []
                for k in range(args.requests):
                    i = (c * args.requests + k) % len(paths)
                    try:
                        dt, ans = _post(url, payloads[i])
                        poly = np.asarray(ans["predictions"][0]["polygon_m"])
                        ok = poly.shape == expected[i].shape and bool(np.abs(poly - expected[i]).max() <= 1e-6)
                    except (OSError, KeyError, ValueError):
                        dt, ok = float("nan"), False
                    out.append((dt, ok))
                return out

            t0 = time.perf_counter()
            with ThreadPoolExecutor(args.clients) as pool:
                results = [r for rs in pool.map(client, range(args.clients)) for r in rs]
            wall = time.perf_counter() - t0
        finally:
            try:
                os.killpg(server.pid, signal.SIGTERM)
                server.wait(30)
            except ProcessLookupError:
                pass  # already gone
            except subprocess.TimeoutExpired:
                os.killpg(server.pid, signal.SIGKILL)
            log.close()
    lat = np.array([dt for dt, ok in results if ok])
    failed = sum(1 for _, ok in results if not ok)
    cfg = {"clients": args.clients, "requests_per_client": args.requests, "images": len(paths),
           "model": f"resnet18+cphc two stages, {WIDTH // 2}x{WIDTH}, random weights, every column merged",
           "server": "mlflow models serve --env-manager local --workers 1", "server_start_s": round(start_s, 1),
           "precision": local.precision, "channels_last": local.channels_last,
           "load_avg_1m": os.getloadavg()[0]}
    total = len(results)
    recs = [
        record("serve_p50_latency_s", float(np.percentile(lat, 50)) if len(lat) else None, "s", cfg),
        record("serve_p95_latency_s", float(np.percentile(lat, 95)) if len(lat) else None, "s", cfg),
        record("serve_requests_per_s", (total - failed) / wall, "requests/s", cfg),
        record("serve_failed_requests", float(failed), "requests", cfg, total=total),
    ]
    emit(recs, args.out)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
