"""benchmarks/summarize.py: labels from the records, refusal of mixed commits and stale
model configs; benchmarks/common.py: provenance and no absolute paths."""

from __future__ import annotations

import json
import os
import sys

import pytest

from tests.conftest import REPO_ROOT, load_benchmark

ENV = {"commit": "abc123", "cpu": "Test CPU", "cpu_flags": ["avx2"], "cores": 2, "torch": "2.13.0+cpu",
       "threads": 1, "loadavg_1m": 1.5}


def _rec(name, value, config=None, **env):
    return {"name": name, "value": value, "unit": "x", "config": config or {}, "env": {**ENV, **env}}


def _write(tmp_path, recs):
    p = tmp_path / "results.json"
    p.write_text(json.dumps(recs))
    return p


def _serve(failed, commit="abc123"):
    cfg = {"clients": 3, "requests_per_client": 7, "model": "resnet18+cphc two stages, 128x256",
           "load_avg_1m": 2.25}
    return [_rec("serve_p95_latency_s", 1.0, cfg, commit=commit), _rec("serve_requests_per_s", 2.0, cfg, commit=commit),
            {**_rec("serve_failed_requests", float(failed), cfg, commit=commit), "total": 21}]


def test_labels_come_from_the_records(tmp_path):
    summarize = load_benchmark("summarize")
    recs = [_rec("train_peak_rss_gb", 3.0, {"backbone": "resnet50", "compression": "cphc", "input": "512x1024",
                                            "batch": 2, "params_m": 37.11}), *_serve(failed=2)]
    text = summarize.table(_write(tmp_path, recs), params_of=lambda cfg: 37.11)
    assert "ResNet-50 + CPHC, batch 2, 512×1024" in text
    assert "3 clients × 7 real panoramas" in text and "resnet18+cphc two stages, 128x256" in text
    assert "load average 2.2" in text  # the record's load, not a number typed in
    assert "2 of 21 failed" in text and "none failed" not in text
    assert "commit abc123" in text and "Test CPU [avx2]" in text
    text = summarize.table(_write(tmp_path, _serve(failed=0)), params_of=lambda cfg: 0.0)
    assert "none failed" in text


def test_refuses_a_headline_from_another_commit(tmp_path):
    summarize = load_benchmark("summarize")
    recs = [_rec("merge_search_policies_per_s", 1000.0), _rec("sweep_overhead_s_per_trial", 1.5),
            _rec("register_model_http_s", 1.1, commit="old456")]
    with pytest.raises(ValueError, match="register_model_http_s: measured at commit old456, the others at abc123"):
        summarize.table(_write(tmp_path, recs), params_of=lambda cfg: 0.0)
    assert summarize.main(["summarize.py", str(tmp_path / "results.json")]) == 1  # non-zero exit
    # a non-headline record from elsewhere does not matter
    recs[-1] = _rec("some_side_measure", 1.0, commit="old456")
    assert "merge policies" in summarize.table(_write(tmp_path, recs), params_of=lambda cfg: 0.0)


def test_refuses_a_model_config_the_code_no_longer_builds(tmp_path):
    summarize = load_benchmark("summarize")
    cfg = {"backbone": "resnet18", "compression": "cphc", "input": "256x512", "precision": "fp32"}
    from u2rle.model import build_model, count_parameters

    now = round(count_parameters(build_model(stage="initial", backbone="resnet18", compression="cphc")) / 1e6, 2)
    ok = [_rec("forward_b1_s/resnet50-cphc-512x1024", 0.5, {**cfg, "params_m": now})]
    assert "ResNet-18 + CPHC forward, batch 1, 256×512, fp32" in summarize.table(_write(tmp_path, ok))
    stale = [_rec("forward_b1_s/resnet50-cphc-512x1024", 0.5, {**cfg, "params_m": now - 0.2})]
    with pytest.raises(ValueError, match=f"records {now - 0.2:.2f} M parameters for ResNet-18 \\+ CPHC"):
        summarize.table(_write(tmp_path, stale))


def test_records_carry_provenance_and_no_absolute_paths(tmp_path):
    sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
    common = load_benchmark("common")
    rec = common.record("x", 1.0, "s", {"data": f"zind:{REPO_ROOT.parent / 'shared' / 'data'}",
                                        "ckpt": str(REPO_ROOT / "runs" / "a.pt")}, source=str(REPO_ROOT))
    env = rec["env"]
    assert {"commit", "cpu", "cpu_flags", "torch", "torch_cpu_capability", "threads", "loadavg"} <= set(env)
    assert rec["config"] == {"data": "zind:../shared/data", "ckpt": "./runs/a.pt"} and rec["source"] == "."
    text = json.dumps(rec)
    assert str(REPO_ROOT) not in text and os.path.expanduser("~") + os.sep not in text
    bench_predict = (REPO_ROOT / "benchmarks" / "bench_predict.py").read_text()
    assert '"/work/' not in bench_predict


def test_like_for_like_rows_name_both_precisions_and_say_why_one_is_missing(tmp_path):
    summarize = load_benchmark("summarize")
    hn = {"model": "ResNet-50 + LSTM (use_rnn)", "precision": "fp32", "torchvision": "shim (plain torch)"}
    fp32 = {"backbone": "resnet50", "compression": "cphc", "precision": "fp32", "horizonnet": hn,
            "u2rle": {"model": "ResNet-50 + CPHC, both stages", "precision": "fp32"}}
    recs = [_rec("predict_vs_horizonnet_ratio/fp32", 1.25, fp32),
            _rec("predict_vs_horizonnet_ratio/bf16", None, {"precision": "bf16", "reason": "no bf16 in hardware"}),
            {**_rec("predict_fusion_speedup/resnet50", 1.6, {"backbone": "resnet50", "compression": "cphc"}),
             "max_abs_diff": 2e-6}]
    text = summarize.table(_write(tmp_path, recs), params_of=lambda cfg: 0.0)
    assert "both fp32 (ResNet-50 + CPHC, both stages; HorizonNet with shim (plain torch)" in text
    assert "| 1.25× |" in text
    assert "both bf16 (target ≥ 2.0): not measured, no bf16 in hardware | not measured |" in text
    assert "outputs within 2e-06" in text and "| 1.60× |" in text
