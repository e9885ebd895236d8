"""The sweep's best trial as an MLflow model: registered with alias champion, served by a
real ``mlflow models serve`` process on 127.0.0.1, and answering a real ZInD panorama with
the polygon ``u2rle predict`` gives (through ``--model`` and through the raw checkpoints)."""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import os
import shutil
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch
import yaml

from pipelines.mlflow_server import free_port
from tests.conftest import TINY_TRIAL, serving
from u2rle.cli import main

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
TINY = TINY_TRIAL
SERVE_START_TIMEOUT_S = 180


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """A two-trial sweep (grid over the uncertainty threshold; one pair of stages trained)."""
    from pipelines.sweep import run_sweep

    root = tmp_path_factory.mktemp("served")
    space = root / "served.yaml"
    space.write_text(yaml.safe_dump({"trial": {"shared": TINY, "overlays": 0},
                                     "space": {"merge.u_threshold": {"grid": [0.0, 0.3]}},
                                     "search": {"searcher": "grid", "num_samples": 1, "max_concurrent": 2},
                                     "resources": {"cpu": 1}}))
    uri = f"sqlite:///{root / 'mlflow.db'}"
    res = run_sweep(space, tracking_uri=uri, storage=root / "sweeps", num_cpus=2, evaluate_test=False)
    assert res.best_trial_id is not None
    return {"root": root, "uri": uri, "res": res, "space": space,
            "trial_dir": root / "sweeps" / res.name / "trials" / res.best_trial_id}


def _client(uri: str):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri, registry_uri=uri)


def test_sweep_registers_the_best_trial_as_champion(sweep, tmp_path):
    from pipelines.model_registry import resolve_model
    from u2rle.model_package import read_package
    from u2rle.runtime import code_revision

    res, client = sweep["res"], _client(sweep["uri"])
    version = client.get_model_version_by_alias("u2rle-served", "champion")
    assert res.model_uri == f"models:/u2rle-served/{version.version}"
    parent = client.get_run(res.parent_run_id)
    assert parent.data.tags["u2rle.model_uri"] == res.model_uri
    assert parent.info.status == "FINISHED"
    # the version comes from the best trial's own run, and says which code made it
    source = client.get_run(version.run_id)
    assert source.data.tags["u2rle.trial_id"] == res.best_trial_id
    assert source.data.tags["mlflow.parentRunId"] == res.parent_run_id
    # the run lists the model as its output; the model's source run is the trial's, with its params
    from mlflow.entities import LoggedModelStatus

    [output] = source.outputs.model_outputs
    logged = client.get_logged_model(output.model_id)
    assert logged.source_run_id == version.run_id and logged.status == LoggedModelStatus.READY
    assert logged.params == {k: str(v) for k, v in source.data.params.items()} and logged.params
    assert logged.name == "model" and version.source == f"models:/{output.model_id}"
    assert version.tags["u2rle.code_revision"] == code_revision()
    assert json.loads((sweep["root"] / "sweeps" / res.name / "summary.json").read_text())["model_uri"] == res.model_uri

    folder = resolve_model("models:/u2rle-served@champion", sweep["uri"], tmp_path / "dl")
    pkg = read_package(folder)
    result = json.loads((sweep["trial_dir"] / "result.json").read_text())
    assert pkg.meta["policy"] == result["policy"] == res.best_policy
    assert pkg.meta["code_revision"] == code_revision() and pkg.meta["u2rle_version"] == "0.1.0"
    for stage in ("initial", "refine"):  # the trial's own checkpoints, byte for byte
        assert _sha256(pkg.weights(stage)) == _sha256(result["stages"][stage])
        assert pkg.meta["stages"][stage]["config"]["stage"] == stage
        assert pkg.meta["stages"][stage]["config"]["width"] == 128
    mlmodel = yaml.safe_load((folder / "MLmodel").read_text())
    inputs = json.loads(mlmodel["signature"]["inputs"])
    assert [(c["name"], c["type"], c["required"]) for c in inputs] == [("image", "string", True),
                                                                       ("camera_height_m", "double", False)]
    assert "polygon_m" in {c["name"] for c in json.loads(mlmodel["signature"]["outputs"])}
    assert (folder / "input_example.json").is_file()


@contextlib.contextmanager
def _served(model_uri: str, tracking_uri: str, log_path: Path):
    """``mlflow models serve`` in its own process group; yields (url, start-up seconds)."""
    port = free_port()
    bindir = str(Path(sys.executable).parent)
    env = dict(os.environ, MLFLOW_TRACKING_URI=tracking_uri, MLFLOW_DISABLE_TELEMETRY="true",
               PATH=bindir + os.pathsep + os.environ.get("PATH", ""),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), U2RLE_DEVICE="cpu")
    cmd = [sys.executable, "-m", "mlflow", "models", "serve", "-m", model_uri, "--env-manager", "local",
           "--host", "127.0.0.1", "--port", str(port)]
    with serving(cmd, port, log_path, env, SERVE_START_TIMEOUT_S) as (url, _, startup_s):
        yield url, startup_s


def _port_owner(url: str) -> int:
    """The pid listening on ``url``'s port (``mlflow models serve`` runs its server in a child)."""
    port = int(url.rsplit(":", 1)[1])
    for proc in psutil.Process().children(recursive=True):
        with contextlib.suppress(psutil.Error):
            if any(c.laddr and c.laddr.port == port and c.status == psutil.CONN_LISTEN
                   for c in proc.net_connections("tcp")):
                return proc.pid
    raise AssertionError(f"no process of this test listens on port {port}")


def _post(url: str, rows: list[list]) -> tuple[int, dict, float]:
    body = json.dumps({"dataframe_split": {"columns": ["image", "camera_height_m"], "data": rows}}).encode()
    req = urllib.request.Request(url + "/invocations", data=body, headers={"Content-Type": "application/json"})
    t0 = time.perf_counter()
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, json.loads(r.read()), time.perf_counter() - t0
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read()), time.perf_counter() - t0


def test_served_model_answers_a_real_panorama_like_predict(sweep, zind_root, tmp_path):
    from .test_bounded_inputs import peak_rss_kb, write_constant_png

    image = sorted((zind_root / "000" / "panos").glob("*.jpg"))[0]
    b64 = base64.b64encode(image.read_bytes()).decode("ascii")
    huge = base64.b64encode(write_constant_png(tmp_path / "huge.png", 30000, 15000).read_bytes()).decode("ascii")
    with _served("models:/u2rle-served@champion", sweep["uri"], tmp_path / "serve.log") as (url, startup_s):
        status, answer, first_s = _post(url, [[b64, 1.5], [b64, None]])
        assert status == 200, answer
        status, _, second_s = _post(url, [[b64, 1.5]])
        bad_status, bad, _ = _post(url, [[b64, 1.5], ["not base64!", 1.5]])
        # a 1.35 MB PNG of 30000x15000 pixels: refused from its header (plain `mlflow models serve`
        # too: the limit is the model's), /ping answers after, the server's memory stays bounded
        huge_status, huge_answer, huge_s = _post(url, [[b64, 1.5], [huge, 1.5]])
        with urllib.request.urlopen(url + "/ping", timeout=5) as r:
            assert r.status == 200
        peak_kb = peak_rss_kb(_port_owner(url))
    print(f"30000x15000 PNG refused in {huge_s:.2f} s; server peak RSS {peak_kb / 1024:.0f} MiB")
    assert huge_status == 400 and "row 1: image of 30000x15000 pixels" in huge_answer["message"]
    assert "limit of 100000000 pixels" in huge_answer["message"]
    assert peak_kb < 2 * 2**20
    print(f"serve start-up {startup_s:.1f} s; 2-row request {first_s:.2f} s, 1-row request {second_s:.2f} s")
    assert bad_status == 400 and "row 1: image is not base64" in bad["message"]
    served, default_height = answer["predictions"]
    assert served["camera_height_m"] == 1.5 and default_height["camera_height_m"] == 1.6

    # u2rle predict with the registered model, and with the trial's raw checkpoints and policy
    result = json.loads((sweep["trial_dir"] / "result.json").read_text())
    policy = tmp_path / "policy.json"
    policy.write_text(json.dumps(result["policy"]))
    outs = {}
    for how, args in (("model", ["--model", "models:/u2rle-served@champion", "--tracking-uri", sweep["uri"]]),
                      ("checkpoints", ["--initial", result["stages"]["initial"], "--refine",
                                       result["stages"]["refine"], "--policy", str(policy)])):
        assert main(["predict", str(image), "--out", str(tmp_path / how), "--camera-height", "1.5",
                     "--device", "cpu", *args]) == 0
        outs[how] = json.loads((tmp_path / how / f"{image.stem}.json").read_text())
    # fp32: the same numbers; bf16 (auto on AMX / AVX512-BF16 CPUs): the fused oneDNN kernels
    # round differently for a 2-row request than for one image, within bf16 rounding (~4 mm here)
    from u2rle.runtime import resolve_precision

    atol = 1e-6 if resolve_precision("auto", torch.device("cpu")) == "fp32" else 2e-2
    for local in outs.values():
        assert len(served["polygon_m"]) == len(local["polygon_m"]) == 128
        np.testing.assert_allclose(np.array(served["polygon_m"]), np.array(local["polygon_m"]), rtol=0, atol=atol)
        area_tol = 1e-6 if atol == 1e-6 else 1e-2 * local["area_m2"]
        assert served["area_m2"] == pytest.approx(local["area_m2"], abs=area_tol)
        assert served["policy"] == local["policy"] == result["policy"]
        assert set(served) == set(local) - {"image"}  # the same fields as predict's JSON
    # the row without a height used 1.6 m: where both rows took their boundary from the same
    # stage, the boundary is the same, so the distances scale by 1.6 / 1.5 (below the 50 m cap)
    d15, d16 = np.array(served["depth_m"], float), np.array(default_height["depth_m"], float)
    same = (np.array(served["merged"]) == np.array(default_height["merged"])) & (d16 < 49)
    assert same.sum() > 10
    np.testing.assert_allclose(d16[same] / d15[same], 1.6 / 1.5, rtol=2e-3)


def test_trial_register_and_a_local_model_folder(sweep, zind_root, tmp_path):
    """``u2rle trial --register`` logs a version; ``predict --model FOLDER`` reads it without MLflow."""
    from pipelines.model_registry import resolve_model

    storage = sweep["root"] / "sweeps" / sweep["res"].name  # its stage cache: no training here
    rc = main(["trial", "--space", str(sweep["space"]), "--storage", str(storage), "--tracking-uri", sweep["uri"],
               "--register", "--model-name", "u2rle-served-trial", "--name", "t1", "--point", "fixed"])
    assert rc == 0
    record = json.loads((storage / "trials" / "t1" / "model.json").read_text())
    assert record["uri"] == "models:/u2rle-served-trial/1"
    client = _client(sweep["uri"])
    run = client.get_run(record["run_id"])
    assert run.data.tags["u2rle.model_uri"] == record["uri"] and run.info.status == "FINISHED"
    folder = resolve_model(f"runs:/{record['run_id']}/model", sweep["uri"], tmp_path / "dl")
    image = sorted((zind_root / "000" / "panos").glob("*.jpg"))[0]
    assert main(["predict", str(image), "--model", str(folder), "--out", str(tmp_path / "o"), "--device", "cpu"]) == 0
    local = json.loads((tmp_path / "o" / f"{image.stem}.json").read_text())
    assert local["width"] == 128 and local["policy"] == json.loads(
        (storage / "trials" / "t1" / "result.json").read_text())["policy"]
    # --model excludes --initial
    assert main(["predict", str(image), "--model", str(folder), "--initial", str(folder / "x.pt"),
                 "--out", str(tmp_path / "o2")]) == 2


def test_model_folder_from_another_revision(sweep, tmp_path, caplog):
    """Another revision's folder loads when its weights fit (a warning names both revisions),
    and fails naming the revision when they do not; tampered weights are refused."""
    from pipelines.model_registry import resolve_model
    from u2rle.model_package import PACKAGE_JSON, load_predictor, read_package

    folder = resolve_model("models:/u2rle-served@champion", sweep["uri"], tmp_path / "dl")
    pkg = read_package(folder)
    meta = dict(pkg.meta, code_revision="0123abcd")
    (pkg.root / PACKAGE_JSON).write_text(json.dumps(meta))
    with caplog.at_level("WARNING", logger="u2rle.model_package"):
        assert load_predictor(folder, device="cpu").width == 128
    assert "0123abcd" in caplog.text

    # an architecture this code does not build: a weight missing from the checkpoint
    ckpt = torch.load(pkg.weights("refine"), weights_only=True)
    ckpt["state_dict"].pop(sorted(ckpt["state_dict"])[0])
    torch.save(ckpt, pkg.weights("refine"))
    meta["stages"]["refine"]["sha256"] = _sha256(pkg.weights("refine"))
    (pkg.root / PACKAGE_JSON).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="cannot load this model") as err:
        load_predictor(folder, device="cpu")
    assert "0123abcd" in str(err.value) and "weights do not match" in str(err.value)

    # a newer folder format; replaced weights
    (pkg.root / PACKAGE_JSON).write_text(json.dumps(dict(meta, format=99)))
    with pytest.raises(ValueError, match="format 99 is newer.*revision 0123abcd"):
        read_package(folder)
    (pkg.root / PACKAGE_JSON).write_text(json.dumps(meta))
    shutil.copyfile(pkg.weights("initial"), pkg.weights("refine"))
    with pytest.raises(ValueError, match="SHA-256 differs"):
        read_package(folder)


@pytest.mark.long
def test_ablation_registers_each_variants_best_seed(sweep, tmp_path):
    """``u2rle ablate --register``: per variant the seed with the best validation objective,
    aliased by the variant's name, the parent run tagged per variant."""
    from pipelines.model_registry import register_variants
    from pipelines.tracking import Tracker

    tracker = Tracker(sweep["uri"], "served-ablation")
    parent = tracker.start_run("abl", {"u2rle.role": "ablation"})
    runs = {}
    for (variant, seed), objective in {("base", 0): 0.5, ("base", 1): 0.4, ("hcm", 0): 0.3, ("hcm", 1): 0.9}.items():
        trial = tmp_path / "abl" / "trials" / f"{variant}_{seed}"
        shutil.copytree(sweep["trial_dir"], trial)
        result = json.loads((trial / "result.json").read_text())
        result["metrics"]["objective"] = objective
        (trial / "result.json").write_text(json.dumps(result))
        (trial / "params.json").write_text(json.dumps({"_variant": variant, "_seed": seed}))
        runs[trial.name] = tracker.start_run(trial.name, {"u2rle.trial_id": trial.name}, parent_id=parent)
    refs = register_variants(sweep["uri"], "served-ablation", parent, tmp_path / "abl", "min", "u2rle-abl")
    assert {v: r.run_id for v, r in refs.items()} == {"base": runs["base_1"], "hcm": runs["hcm_0"]}
    client = _client(sweep["uri"])
    for variant, ref in refs.items():
        version = client.get_model_version_by_alias("u2rle-abl", variant)
        assert version.run_id == ref.run_id and version.tags["u2rle.variant"] == variant
        assert client.get_run(parent).data.tags[f"u2rle.model_uri.{variant}"] == ref.uri
