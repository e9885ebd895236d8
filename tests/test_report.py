"""``u2rle report``: the comparison page built from a fabricated MLflow store (no Ray)."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

from pipelines.report import build_report, markdown_to_html  # noqa: E402
from u2rle.merge import search_policy  # noqa: E402
from u2rle.metrics import N_DEPTH_BINS, depth_err_key  # noqa: E402
from u2rle.plots import plot_depth_error  # noqa: E402
from u2rle.predictions import synthetic_prediction_set  # noqa: E402
from u2rle.tables import paper_table  # noqa: E402

PAPER_HEADER = "| Model | " + " | ".join(str(k) for k in range(1, N_DEPTH_BINS + 1)) + " | 2D IoU (%) |"


def _store(tmp_path: Path, name: str):
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    eid = client.create_experiment(name, artifact_location=(tmp_path / "artifacts").as_uri())
    return uri, client, eid


def _stage_metrics(prefix: str, base: float, iou: float, drop: tuple[int, ...] = ()) -> dict[str, float]:
    m = {f"{prefix}{depth_err_key(k)}": base + 0.01 * k for k in range(1, N_DEPTH_BINS + 1) if k not in drop}
    m.update({f"{prefix}depth_err_mean": base + 0.05, f"{prefix}far_depth_err": base + 0.08,
              f"{prefix}iou2d": iou, f"{prefix}iou3d": iou - 0.05, f"{prefix}area_err_m2": 1.5})
    return m


def _log(client, run_id: str, metrics: dict[str, float], params: dict[str, str], step: int = 0) -> None:
    from mlflow.entities import Metric, Param

    client.log_batch(run_id, metrics=[Metric(k, v, 0, step) for k, v in metrics.items()],
                     params=[Param(k, str(v)) for k, v in params.items()])


def _artifact(client, run_id: str, path: Path, artifact_path: str | None = None) -> None:
    client.log_artifact(run_id, str(path), artifact_path)


@pytest.fixture(scope="module")
def search_json(tmp_path_factory) -> Path:
    result = search_policy(synthetic_prediction_set(n=8, width=64, seed=0))
    return result.save(tmp_path_factory.mktemp("search") / "policy_search.json")


def _trial(client, eid: str, parent_id: str | None, trial_id: str, objective: float | None,
           sampled: dict[str, str], drop: tuple[int, ...] = (), tags: dict[str, str] | None = None,
           bin3: float | None = None) -> str:
    all_tags = {"u2rle.role": "trial", "u2rle.trial_id": trial_id, **(tags or {})}
    if parent_id:
        all_tags["mlflow.parentRunId"] = parent_id
    run_id = client.create_run(eid, tags=all_tags, run_name=trial_id).info.run_id
    params = {"shared.loss.lam": "0.5", "merge.objective": "depth_err_mean",
              **{f"sampled.{k}": v for k, v in sampled.items()}}
    if objective is None:  # failed before any metric
        _log(client, run_id, {}, params)
        client.set_tag(run_id, "u2rle.status", "failed")
        client.set_tag(run_id, "u2rle.error", "Traceback (most recent call last):\n  ...\nRuntimeError: boom")
        client.set_terminated(run_id, "FAILED")
        return run_id
    for step in (1, 2):  # per-epoch metrics and an intermediate objective, overwritten at the end
        _log(client, run_id, {"initial/val/depth_err_mean": 0.9 / step, "objective": 5.0}, {}, step)
    final = {**_stage_metrics("val/", objective - 0.05, 0.8123, drop),
             **_stage_metrics("val_initial/", objective, 0.70),
             **_stage_metrics("val_refine/", objective + 0.1, 0.6),
             "merge/u_threshold": 0.2, "merge/distance_threshold": 5.0, "objective": objective}
    if bin3 is not None:
        final[f"val/{depth_err_key(3)}"] = bin3
    _log(client, run_id, final, params, step=3)
    client.set_tag(run_id, "u2rle.status", "finished")
    client.set_terminated(run_id, "FINISHED")
    return run_id


def _cells(md: str, name: str) -> list[str]:
    """The cells of the first table row named ``name``."""
    line = next(ln for ln in md.splitlines() if ln.startswith(f"| {name} |"))
    return [c.strip() for c in line.strip().strip("|").split("|")]


def test_sweep_report(tmp_path, search_json, monkeypatch):
    paper = tmp_path / "paper_tables.json"
    paper.write_text(json.dumps({
        "zind_main": {"LGT-Net": {"bins": [0.1 * k for k in range(1, 11)], "iou2d": 85.0}},
        "ablation_two_stage_zind": {"Initial stage": {"bins": [0.2] * 10, "iou2d": 80.0}}}))
    monkeypatch.setenv("U2RLE_PAPER_TABLES", str(paper))
    uri, client, eid = _store(tmp_path, "demo")
    tags = {"u2rle.role": "sweep", "u2rle.sweep": "demo-sweep", "u2rle.best_trial_id": "trial_a"}
    parent = client.create_run(eid, tags=tags, run_name="demo-sweep").info.run_id
    _log(client, parent, {**_stage_metrics("test/", 0.3, 0.77), **_stage_metrics("test_initial/", 0.35, 0.7),
                          **_stage_metrics("test_refine/", 0.4, 0.6)},
         {"best.merge.u_threshold": "0.2", "best.merge.distance_threshold": "5.0", "best.merge.mode": "u2rle",
          "best.refine.loss.nu": "3.5", "search.mode": "min"})
    _artifact(client, parent, search_json, "best_trial")
    def sampled(nu: str, backbone: str, lr: str) -> dict[str, str]:
        return {"refine.loss.nu": nu, "shared.model.backbone": backbone, "optim.lr": lr}

    a = _trial(client, eid, parent, "trial_a", 0.21, sampled("3.5", "resnet18", "0.0001"), bin3=0.123456)
    _trial(client, eid, parent, "trial_b", 0.35, sampled("7.25", "resnet34", "0.01"), drop=(10,))
    _trial(client, eid, parent, "trial_d", 0.30, sampled("5.0", "resnet18", "0.001"))
    failed = _trial(client, eid, parent, "trial_c", None, {"refine.loss.nu": "2.0"})
    _artifact(client, a, search_json)
    local = _trial(client, eid, None, "debug-trial-1", 0.5, {})
    client.set_terminated(parent, "FINISHED")

    out = tmp_path / "report"
    html = build_report("demo", uri, out)

    assert html == out / "report.html" and html.is_file()
    page = html.read_text()
    md = (out / "report.md").read_text()
    assert "trial_a" in page and a in page and failed in page and local in page and parent in page
    assert "<table>" in page and "data:image/png;base64," in page
    assert "<script" not in page and 'src="http' not in page  # self-contained
    for fig in ("curves", "heatmap", "params", "scatter"):
        assert (out / f"{fig}_{parent[:8]}.png").is_file(), fig
    # summary: best trial, its policy, test metrics
    assert re.search(r"Best trial\*\*: `trial_a`", md)
    assert "U = 0.200 m, distance = 5.000 m" in md
    assert "2D IoU 77.00 %" in md
    assert "4 (3 finished, 1 failed)" in md
    # the paper-format table, best first, values as paper_table formats them, missing as "–"
    assert PAPER_HEADER in md
    cells = _cells(md, "trial_a")
    assert cells[3] == "0.123" and cells[-1] == "81.23"
    assert cells[1] == f"{0.21 - 0.05 + 0.01:.3f}"
    assert _cells(md, "trial_b")[10] == "–"
    order = [md.index(f"| {t} |") for t in ("trial_a", "trial_d", "trial_b")]
    assert order == sorted(order)
    assert "| LGT-Net (paper) |" in md and "| Initial stage (paper) |" in md
    assert _cells(md, "initial [trial_a]")[-1] == "70.00"
    assert _cells(md, "merged [test]")[1] == f"{0.3 + 0.01:.3f}"
    # the failed trial, apart, with its error
    fail_row = _cells(md, "trial_c")
    assert fail_row[1] == "failed" and fail_row[3] == "RuntimeError: boom"
    assert "RuntimeError: boom" in page
    # the local debug trial has its own section
    assert "Trial runs outside any sweep" in page
    assert "<h2 id=" in page and '<td class="num">0.123</td>' in page


def test_no_finished_trials_and_ablation(tmp_path, search_json):
    uri, client, eid = _store(tmp_path, "abl")
    parent = client.create_run(eid, tags={"u2rle.role": "ablation", "u2rle.sweep": "abl-1"}).info.run_id
    rows = {"Initial stage": _stage_metrics("", 0.2, 0.8),
            "Two-stage (U2RLE)": _stage_metrics("", 0.15, 0.85)}
    report_md = tmp_path / "report.md"
    report_md.write_text("# Ablations: test\n\nSome text.\n\n## Two-stage vs single-stage\n\n"
                         + paper_table(rows) + "\n")
    png = plot_depth_error(rows, tmp_path / "ablation.png")
    _artifact(client, parent, report_md, "report")
    _artifact(client, parent, png, "report")
    _trial(client, eid, parent, "abl_t0", None, {}, tags={"u2rle.variant": "base", "u2rle.seed": "0"})
    client.set_terminated(parent, "FAILED")

    html = build_report("abl", uri, tmp_path / "out")
    page = html.read_text()
    assert "No finished trials" in page
    assert "abl_t0 (base, seed 0)" in page and "failed" in page
    assert "Two-stage vs single-stage</h5>" in page  # the artifact's headings, demoted under the h3
    assert '<td class="num">0.210</td>' in page  # its table, rendered
    assert page.count("data:image/png;base64,") == 1  # ablation.png
    assert (tmp_path / "out" / "report.md").read_text().count(PAPER_HEADER) == 1


def test_unknown_experiment(tmp_path):
    uri, client, _ = _store(tmp_path, "exists")
    with pytest.raises(ValueError, match=r"'nope'.*'exists'"):
        build_report("nope", uri, tmp_path / "out")
    with pytest.raises(ValueError, match="no MLflow database"):
        build_report("exists", f"sqlite:///{tmp_path}/missing.db", tmp_path / "out")
    assert not (tmp_path / "missing.db").exists()
    page = build_report("exists", uri, tmp_path / "out").read_text()  # no runs: a page with a note
    assert "This experiment has no runs" in page


def test_markdown_to_html():
    md = ("# Title <x>\n\nText with `code|x` and **bold** and [a link](https://example.org).\n\n"
          "| Model | 1 | 2D IoU (%) |\n|---|---:|---:|\n| ours | 0.1 | 80.00 |\n"
          "| LGT (paper) | – | 85.0 |\n\n"
          "- one\n- two\n\n> a note\n\n[bad](javascript:alert(1))\n")
    out = markdown_to_html(md)
    assert '<h1 id="title-x">Title &lt;x&gt;</h1>' in out
    assert "<code>code|x</code>" in out and "<strong>bold</strong>" in out
    assert '<a href="https://example.org">a link</a>' in out
    assert '<th class="num">1</th>' in out and '<td class="num">0.1</td>' in out
    assert '<tr class="paper">' in out and out.count("<tr>") == 2  # header and our row
    assert "<ul>" in out and '<blockquote class="note">\n<p>a note</p>' in out
    assert "javascript" not in out and "bad" in out  # the unsafe link keeps its label only


def test_paper_rows_ship_with_the_package(tmp_path, monkeypatch):
    monkeypatch.delenv("U2RLE_PAPER_TABLES", raising=False)
    uri, client, eid = _store(tmp_path, "a<b")
    _trial(client, eid, None, "solo", 0.4, {})
    page = build_report("a<b", uri, tmp_path / "out").read_text()
    md = (tmp_path / "out" / "report.md").read_text()
    # the published rows, without any environment variable
    assert _cells(md, "U2RLE (paper)")[-1] == "91.39" and _cells(md, "HorizonNet (paper)")[1] == "0.035"
    assert "| Two-stage (U2RLE) (paper) |" in md
    assert '<tr class="paper">' in page and "U2RLE_PAPER_TABLES" not in md
    # the page comes from the Jinja2 template, the experiment name escaped
    assert page.startswith("<!DOCTYPE html>") and '<meta name="generator" content="u2rle report">' in page
    assert "<title>u2rle report: a&lt;b</title>" in page and "<style>" in page and "<script" not in page


def test_markdown_images_are_inlined_or_noted(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1, 1))
    ax.plot([0, 1])
    fig.savefig(tmp_path / "fig.png")
    plt.close(fig)
    out = markdown_to_html("![A caption](fig.png)\n\nSee ![remote](https://example.org/x.png) and "
                           "![gone](missing.png).\n\n<script>alert(1)</script>\n", image_dir=tmp_path)
    assert '<figure><img src="data:image/png;base64,' in out and "<figcaption>A caption</figcaption>" in out
    assert 'src="http' not in out and "[missing figure: remote]" in out and "[missing figure: gone]" in out
    assert "<script>" not in out and "&lt;script&gt;" in out
