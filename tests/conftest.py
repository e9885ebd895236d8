"""Shared fixtures. The real ZInD sample is found through ``U2RLE_ZIND_SAMPLE``."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("DO_NOT_TRACK", "1")


def _zind_sample_root() -> Path | None:
    env = os.environ.get("U2RLE_ZIND_SAMPLE")
    if env:
        return Path(env)
    return None


@pytest.fixture(scope="session")
def zind_root() -> Path:
    root = _zind_sample_root()
    if root is None:
        pytest.skip("U2RLE_ZIND_SAMPLE is not set: point it at a ZInD folder (e.g. the public sample tour)")
    if not root.is_dir():
        pytest.skip(f"U2RLE_ZIND_SAMPLE={root} does not exist")
    return root
