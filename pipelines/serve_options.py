"""The options of ``u2rle serve`` (and ``python -m pipelines.served_model``), importable without
MLflow so that building the command line stays fast."""

from __future__ import annotations

import argparse

__all__ = ["DEFAULT_MAX_BODY_MB", "DEFAULT_MAX_CONCURRENT", "MAX_BODY_ENV", "add_serve_arguments"]

MAX_BODY_ENV = "U2RLE_MAX_BODY_MB"
DEFAULT_MAX_BODY_MB = 100.0
DEFAULT_MAX_CONCURRENT = 2  # requests read and predicted at once (others wait, unread)


def add_serve_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The serving options, shared by ``u2rle serve`` and ``python -m pipelines.served_model``."""
    p.add_argument("-m", "--model-uri", required=True,
                   help="models:/NAME@ALIAS, models:/NAME/VERSION, runs:/RUN_ID/model or a local model folder")
    p.add_argument("--tracking-uri", help="MLflow store that resolves models:/ and runs:/ URIs "
                   "(default: $MLFLOW_TRACKING_URI, else sqlite:///runs/sweeps/mlflow.db)")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: loopback only)")
    p.add_argument("-p", "--port", type=int, default=5000)
    p.add_argument("--max-body-mb", type=float,
                   help=f"largest request body in MiB, beyond: HTTP 413 (default: ${MAX_BODY_ENV}, "
                        f"else {DEFAULT_MAX_BODY_MB:g})")
    p.add_argument("--max-pixels", help="largest image in pixels, beyond: HTTP 400 (JPEG: decoded reduced) "
                   "(default: $U2RLE_MAX_PIXELS, else the model config's max_pixels, else 100000000)")
    p.add_argument("--max-concurrent", type=int, default=DEFAULT_MAX_CONCURRENT,
                   help="requests read and predicted at once; others wait (default: %(default)s)")
    return p
