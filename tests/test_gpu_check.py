"""benchmarks/gpu_check.py: the GPU recipe script runs (tiny, on the CPU) and never
reports a GPU number it did not measure."""

from __future__ import annotations

import importlib
import math
import sys
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"


@pytest.fixture(scope="module")
def gpu_check():
    sys.path.insert(0, str(BENCH))
    try:
        yield importlib.import_module("gpu_check")
    finally:
        sys.path.remove(str(BENCH))


def test_tiny_run_on_the_cpu_measures_every_quantity(gpu_check, tmp_path):
    out = tmp_path / "gpu.json"
    assert gpu_check.main(["--tiny", "--steps", "2", "--warmup", "1", "--workers", "1", "--infer-iters", "1",
                           "--out", str(out)]) == 0
    import json

    recs = {r["name"]: r for r in json.loads(out.read_text())}
    multi = {n: recs.pop(n) for n in list(recs) if n.startswith("gpu_train_replicas_")}
    assert set(recs) == {f"{n}/tiny-cpu" for n in gpu_check.NAMES}
    # the multi-GPU case never runs in a smoke run, and says so rather than estimating
    assert set(multi) == {"gpu_train_replicas_samples_per_s/1", "gpu_train_replicas_samples_per_s/2",
                          "gpu_train_replicas_speedup/2"}
    assert all(r["value"] is None and r["status"] == "not measured" for r in multi.values())
    for name, rec in recs.items():
        assert rec["status"] == "measured" and math.isfinite(rec["value"]), name
    assert recs["gpu_train_samples_per_s/tiny-cpu"]["value"] > 0
    assert recs["gpu_two_stage_infer_panos_per_s/tiny-cpu"]["value"] > 0
    assert 0 <= recs["gpu_loader_wait_frac/tiny-cpu"]["value"] <= 1
    conf = recs["gpu_train_samples_per_s/tiny-cpu"]["config"]
    assert conf["device"].startswith("cpu") and conf["batch"] == 2 and conf["workers"] == 1
    assert conf["precision"] == "bf16" and conf["channels_last"] is True
    assert conf["compile_tried"] == ["eager"] and conf["compile_kept"] is False  # compile is tried on CUDA only


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA: the numbers would be measured")
def test_without_cuda_the_gpu_numbers_stay_not_measured(gpu_check, tmp_path):
    import argparse

    args = argparse.Namespace(tiny=False, device="auto")
    recs = gpu_check.measure(args)
    assert [r["name"] for r in recs] == list(gpu_check.NAMES)
    assert all(r["value"] is None and r["status"] == "not measured" for r in recs)
    assert "no CUDA device" in recs[0]["config"]["status"]
    multi = gpu_check.measure_replicas(argparse.Namespace(tiny=False, replicas=0))
    assert all(r["value"] is None for r in multi) and "0 CUDA devices; needs 2" in multi[0]["config"]["status"]
