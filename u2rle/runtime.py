"""Device, precision, seeding and provenance helpers shared by training and inference."""

from __future__ import annotations

import contextlib
import functools
import os
import random
import subprocess
from pathlib import Path

import numpy as np
import torch

__all__ = ["resolve_device", "autocast_context", "seed_everything", "code_revision", "PRECISIONS", "bf16_support",
           "resolve_precision"]

PRECISIONS = ("fp32", "bf16", "fp16")


def resolve_device(name: str = "auto") -> torch.device:
    """``"auto"`` picks CUDA when present, else the CPU; ``"cuda:1"``, ``"cpu"`` as given."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available")
    return dev


def cpu_flags() -> set[str]:
    """The CPU feature flags of ``/proc/cpuinfo`` (empty where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def bf16_support(device: torch.device) -> str | None:
    """Why ``device`` runs bf16 natively (a short reason), or ``None`` where it would be emulated.

    CUDA: compute capability 8.0 or newer (Ampere, Hopper...) and torch's own check. CPU:
    the ``amx_bf16`` or ``avx512_bf16`` instruction flags (oneDNN then runs bf16 convolutions
    and matrix products in hardware; without them bf16 is slower than fp32).
    """
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        if major >= 8 and torch.cuda.is_bf16_supported():
            return f"CUDA compute capability {major}.{minor}"
        return None
    if device.type == "cpu":
        flags = cpu_flags() & {"amx_bf16", "avx512_bf16"}
        if flags and torch.backends.mkldnn.is_available():
            return "CPU flags " + ", ".join(sorted(flags))
    return None


def resolve_precision(precision: str, device: torch.device) -> str:
    """``"auto"``: ``bf16`` where :func:`bf16_support` finds hardware bf16, else ``fp32``."""
    if precision == "auto":
        return "bf16" if bf16_support(device) else "fp32"
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be auto or one of {PRECISIONS}, got {precision!r}")
    return precision


def autocast_context(device: torch.device, precision: str):
    """Mixed precision: ``bf16`` autocast on CPU or GPU, ``fp16`` on GPU, ``fp32`` none."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "fp32":
        return contextlib.nullcontext()
    if precision == "fp16":
        if device.type != "cuda":
            raise ValueError("fp16 autocast needs a CUDA device; use bf16 on the CPU")
        return torch.autocast("cuda", dtype=torch.float16)
    return torch.autocast(device.type, dtype=torch.bfloat16)


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@functools.lru_cache(maxsize=1)
def code_revision() -> str:
    """The git commit of the u2rle source (``+dirty`` with local changes), or the version."""
    from u2rle import __version__

    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--",
                                "u2rle", "pipelines"], capture_output=True, text=True, timeout=5).stdout.strip()
        return f"{rev}{'+dirty' if dirty else ''}"
    except (OSError, subprocess.SubprocessError):
        return os.environ.get("U2RLE_CODE_REVISION", f"u2rle-{__version__}")
