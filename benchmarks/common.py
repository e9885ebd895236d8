"""Shared helpers for the benchmark scripts: timing, peak memory, environment, records."""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def zind_sample() -> Path:
    """The ZInD sample the benchmarks read: ``$U2RLE_ZIND_SAMPLE`` if set and not empty, else
    ``shared/data/zind_sample`` beside the repository (the rule of ``tests/conftest.py``)."""
    return Path(os.environ.get("U2RLE_ZIND_SAMPLE") or ROOT.parent / "shared" / "data" / "zind_sample")


# the held-out protocol of docs/results.md on the ZInD sample: every panorama of a room (not only
# the primary one), split by complete room; the test split is room 06 (12 panoramas)
ZIND_SPLIT = {"selection": "all", "require_flat_ceiling": False, "val_fraction": 0.15, "test_fraction": 0.35,
              "split_seed": 2}  # keyword arguments of u2rle.data.zind.open_zind
ZIND_OPTIONS = ",".join(f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in ZIND_SPLIT.items())


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def peak_rss_gb() -> float:
    """Peak resident set size of this process so far (GB; Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


CPU_FLAGS = ("amx_bf16", "amx_tile", "avx512f", "avx512_bf16", "avx512_vnni", "avx2", "fma")


def git_commit() -> str:
    """The measured code's revision (``u2rle.runtime.code_revision``: the commit, ``+dirty``
    when ``u2rle/`` or ``pipelines/`` differ from it)."""
    from u2rle.runtime import code_revision

    return code_revision()


def environment() -> dict[str, Any]:
    """Where and from what a record was measured: commit, CPU and its vector flags, torch
    build, threads, load (others' work on a shared machine)."""
    import torch

    from u2rle.runtime import cpu_flags

    flags = cpu_flags()
    return {
        "commit": git_commit(),
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": torch.get_num_threads(),
        "cpu": cpu_model(),
        "cpu_flags": [f for f in CPU_FLAGS if f in flags],
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "loadavg_1m": round(os.getloadavg()[0], 2),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }


def portable(value: Any) -> Any:
    """``value`` with absolute paths of this checkout, its parent folder, the temporary folder
    and the home folder written relative (``.``, ``..``, ``$TMPDIR``, ``~``): records name no
    machine's layout."""
    import tempfile

    if isinstance(value, dict):
        return {k: portable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [portable(v) for v in value]
    if isinstance(value, Path):
        value = str(value)
    if isinstance(value, str) and os.sep in value:
        for prefix, name in ((str(ROOT), "."), (str(ROOT.parent), ".."), (tempfile.gettempdir(), "$TMPDIR"),
                             (str(Path.home()), "~")):
            value = value.replace(prefix + os.sep, name + os.sep)
            if value == prefix:
                value = name
    return value


def timed(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> list[float]:
    """Wall seconds of ``repeats`` calls after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def record(name: str, value: float, unit: str, config: dict[str, Any], **extra: Any) -> dict[str, Any]:
    rec = {"name": name, "value": value, "unit": unit, "config": portable(config), **portable(extra)}
    rec.setdefault("env", environment())
    return rec


def median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def emit(records: list[dict[str, Any]], out: Path | None) -> None:
    """Print the records as JSON and write them to ``out`` (a list)."""
    text = json.dumps(records, indent=1, default=float)
    print(text)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
