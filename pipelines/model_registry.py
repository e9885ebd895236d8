"""A trial's two stages as one MLflow model: package, log, register, resolve.

    u2rle sweep --space search_spaces/debug.yaml         # registers u2rle-debug, alias champion
    u2rle trial --space search_spaces/debug.yaml --register
    u2rle ablate --space search_spaces/ablation.yaml --register   # one version per variant
    u2rle predict PANO.jpg --model models:/u2rle-debug@champion --out pred/
    MLFLOW_TRACKING_URI=sqlite:///runs/sweeps/mlflow.db \\
        mlflow models serve -m models:/u2rle-debug@champion --env-manager local --host 127.0.0.1 --port 5001

The model (an MLflow pyfunc, "models from code") is laid out as::

    model/MLmodel, python_env.yaml, requirements.txt, input_example.json, serving_input_example.json
    model/u2rle_pyfunc.py          the few lines that build :class:`pipelines.served_model.U2rleModel`
    model/artifacts/u2rle/         a :mod:`u2rle.model_package` folder: u2rle_model.json (u2rle_version,
                                   code_revision, policy, width, both stage configs, weights' SHA-256),
                                   initial.pt, refine.pt

It is logged as the trial's MLflow run's output (a LoggedModel whose source run is the trial,
with the run's params; the package's ``u2rle_model.json`` records the run id too),
registered as ``u2rle-<experiment>`` (or the name given), and after a sweep the alias
``champion`` points at the best trial's version; the sweep's parent run gets the tags
``u2rle.model_uri`` (``models:/NAME/VERSION``), ``u2rle.model_name`` and ``u2rle.model_version``.
Version tags: ``u2rle.code_revision``, ``u2rle.u2rle_version``, ``u2rle.trial_id``,
``u2rle.encoder_init.<stage>`` (e.g. ``efficientnet-lite0:imagenet``, a weights file, ``random``) (plus
``u2rle.sweep``, ``u2rle.variant``, ``u2rle.seed`` where they apply). Registering the
same trial run twice reuses its version.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import json
import logging
import os
import re
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from u2rle import __version__

__all__ = ["ModelRef", "default_model_name", "prewarm", "package_trial", "save_model_folder", "log_trial_model",
           "register_sweep_best", "register_run_model", "register_variants", "resolve_model", "CHAMPION"]

log = logging.getLogger(__name__)

CHAMPION = "champion"
MODEL_NAME_IN_RUN = "model"
CODE_FILE = "u2rle_pyfunc.py"

# the model's code: written at packaging time, executed by MLflow when it loads the model
_MODEL_CODE = '''"""u2rle pyfunc model, packaged by u2rle {version} at code revision {revision}."""
import mlflow.models

try:
    from pipelines.served_model import U2rleModel
except ImportError as exc:
    raise ImportError(
        "this u2rle model was packaged at code revision {revision} (u2rle {version}); "
        "the u2rle installed here cannot serve it (" + str(exc) + "): install u2rle at that revision"
    ) from exc

mlflow.models.set_model(U2rleModel())
'''


@dataclass(frozen=True)
class ModelRef:
    """A registered model version."""

    name: str
    version: str
    run_id: str | None
    model_id: str | None = None
    alias: str | None = None

    @property
    def uri(self) -> str:
        return f"models:/{self.name}/{self.version}"

    @property
    def alias_uri(self) -> str | None:
        return f"models:/{self.name}@{self.alias}" if self.alias else None


def default_model_name(experiment: str) -> str:
    """``u2rle-<experiment>`` with characters outside ``[A-Za-z0-9._-]`` replaced by ``-``."""
    return "u2rle-" + re.sub(r"[^A-Za-z0-9._-]+", "-", experiment).strip("-")


def _alias(text: str) -> str:
    """A valid registry alias from a variant name (letters, digits, ``_`` and ``-``)."""
    alias = re.sub(r"[^A-Za-z0-9_-]+", "-", str(text)).strip("-") or "variant"
    return f"v-{alias}" if re.fullmatch(r"[vV]\d+|latest", alias) else alias


@contextlib.contextmanager
def _mlflow_uris(tracking_uri: str, experiment_id: str | None = None) -> Iterator[None]:
    """Point MLflow's global tracking and registry URIs (and, given, its experiment: where
    ``Model.log`` creates the logged model) at ours; restore them after."""
    import mlflow

    from pipelines.tracking import prepare_sqlite_store

    prepare_sqlite_store(tracking_uri)
    env = {k: os.environ.get(k) for k in ("MLFLOW_TRACKING_URI", "MLFLOW_REGISTRY_URI", "MLFLOW_EXPERIMENT_ID")}
    before = (mlflow.get_tracking_uri(), mlflow.get_registry_uri())
    mlflow.set_tracking_uri(tracking_uri)
    mlflow.set_registry_uri(tracking_uri)
    if experiment_id is not None:
        os.environ["MLFLOW_EXPERIMENT_ID"] = experiment_id
    try:
        yield
    finally:
        mlflow.set_tracking_uri(before[0])
        mlflow.set_registry_uri(before[1])
        for k, v in env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# --------------------------------------------------------------------------------------
# Packaging
# --------------------------------------------------------------------------------------
def package_trial(trial_dir: str | Path, out_dir: str | Path, source: dict[str, Any] | None = None) -> Path:
    """A :mod:`u2rle.model_package` folder from a finished trial folder (``result.json``,
    ``initial.yaml``, ``refine.yaml``); returns ``out_dir``."""
    from u2rle.config import load_yaml
    from u2rle.model_package import write_package

    trial_dir = Path(trial_dir)
    result_path = trial_dir / "result.json"
    if not result_path.is_file():
        raise FileNotFoundError(f"{result_path}: the trial did not finish (no result.json): nothing to package")
    result = json.loads(result_path.read_text())
    configs = {s: load_yaml(trial_dir / f"{s}.yaml") for s in ("initial", "refine")
               if (trial_dir / f"{s}.yaml").is_file()}
    metrics = {k: v for k, v in result.get("metrics", {}).items()
               if k.startswith(("val/", "test/", "objective", "calib/"))}
    src = {"trial_dir": str(trial_dir.resolve()), "trial_id": trial_dir.name, "metrics": metrics,
           "selection": result.get("selection"), **(source or {})}  # the rule that chose the merge and checkpoints
    return write_package(out_dir, result["stages"]["initial"], result["stages"].get("refine"), result["policy"],
                         configs, src, calibration=result.get("calibration"))


@functools.lru_cache(maxsize=4)
def _example_jpeg_b64(width: int) -> str:
    """One synthetic panorama (room 0 of seed 0) as a base64 JPEG (rendered once a process)."""
    import cv2

    from u2rle.data.synthetic import open_synthetic

    img = open_synthetic(n=1, seed=0)[0].load_image(width)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return base64.b64encode(buf.tobytes()).decode("ascii")


def _input_example(width: int = 256):
    """One synthetic panorama as the model's input example (a base64 JPEG, camera height 1.6 m)."""
    import pandas as pd

    return pd.DataFrame({"image": [_example_jpeg_b64(width)], "camera_height_m": [1.6]})


def prewarm() -> None:
    """Do in advance, in this process, the once-a-process work of logging a model, so that
    a registration that follows costs only its own work: importing MLflow's pyfunc flavour,
    pandas and the served model's modules; rendering the input example; MLflow's map of
    installed distributions (a scan of every installed package's metadata, ~1 s, that
    MLflow builds on its first requirements check). The sweep calls it in a thread while
    its trials run. Never raises: a failure here only means the registration does the work."""
    try:
        import mlflow.models  # noqa: F401
        import mlflow.pyfunc  # noqa: F401
        import pandas  # noqa: F401

        import pipelines.served_model  # noqa: F401
        import u2rle.predict  # noqa: F401

        _example_jpeg_b64(256)
        _requirements()
        # MLflow's own cache of the installed distributions (module globals, private API:
        # skipped quietly if a later MLflow renames them)
        from mlflow.utils import requirements_utils as ru

        getattr(ru, "_init_modules_to_packages_map", lambda: None)()
        getattr(ru, "_init_packages_to_modules_map", lambda: None)()
    except Exception as exc:  # noqa: BLE001 - an optimisation only
        log.debug("model registration prewarm skipped: %s", exc)


# One prediction's fields (``u2rle predict``'s JSON without ``image``; see
# :meth:`u2rle.predict.Prediction.to_json`) as (name, type, required): "double[]" is an array
# of numbers (null where not finite), "double[][]" a list of [x, y] points, "any" a nested
# object. Declared, not derived from one example's output: an example cannot say which
# fields may be null (a panorama without a ceiling estimate, a model without a corner head),
# and logging the model then costs no forward pass (tests compare it with real outputs).
OUTPUT_FIELDS: tuple[tuple[str, str, bool], ...] = (
    ("width", "long", True),
    ("camera_height_m", "double", True),
    ("ceiling_height_m", "double", False),
    ("area_m2", "double", True),
    ("stages", "string[]", True),
    ("policy", "any", True),
    ("floor_lat", "double[]", True),
    ("ceil_lat", "double[]", True),
    ("depth_m", "double[]", True),
    ("depth_head_m", "double[]", True),
    ("sigma", "double[]", True),
    ("uncertainty_m", "double[]", True),
    ("merged", "boolean[]", True),
    ("polygon_m", "double[][]", True),
    ("polygon_simplified_m", "double[][]", True),
    ("corner", "double[]", False),
    ("floor_plan", "any", True),
    ("conventions", "string", True),
)


def _output_schema():
    from mlflow.types.schema import AnyType, Array, ColSpec, DataType, Schema

    def spec(kind: str):
        if kind == "any":
            return AnyType()
        if kind.endswith("[]"):
            return Array(spec(kind[:-2]))
        return getattr(DataType, kind)

    return Schema([ColSpec(spec(kind), name, required=required) for name, kind, required in OUTPUT_FIELDS])


def _signature():
    from mlflow.models import ModelSignature
    from mlflow.types.schema import ColSpec, DataType, Schema

    inputs = Schema([ColSpec(DataType.string, "image"), ColSpec(DataType.double, "camera_height_m", required=False)])
    return ModelSignature(inputs=inputs, outputs=_output_schema())


@functools.lru_cache(maxsize=1)
def _requirements_cached() -> tuple[str, ...]:
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for dist in ("torch", "numpy", "opencv-python-headless", "shapely", "mlflow", "pandas", "pyyaml"):
        try:
            out.append(f"{dist}=={version(dist).split('+')[0]}")
        except PackageNotFoundError:
            continue
    return tuple(out)


def _requirements() -> list[str]:
    """What the model needs beside the u2rle package itself, which it does not carry (serve
    it with ``--env-manager local`` where u2rle is installed): the versions that packaged it,
    without local labels (``2.13.0+cpu`` -> ``2.13.0``)."""
    return list(_requirements_cached())


def _pyfunc_kwargs(package_dir: Path, work: Path) -> dict[str, Any]:
    from u2rle.model_package import read_package

    pkg = read_package(package_dir, verify=False)  # written just now (its digests from these bytes)
    code = work / CODE_FILE
    code.write_text(_MODEL_CODE.format(version=__version__, revision=pkg.code_revision))
    example = _input_example()
    return {
        "python_model": str(code),
        "artifacts": {"u2rle": str(package_dir)},
        "signature": _signature(),  # MLflow still runs the input example through the model (served form)
        "input_example": example,
        "pip_requirements": _requirements(),
        "metadata": {"u2rle_version": pkg.u2rle_version, "code_revision": pkg.code_revision,
                     "policy": pkg.meta.get("policy"), "width": pkg.meta.get("width")},
    }


def save_model_folder(trial_dir: str | Path, out_dir: str | Path) -> Path:
    """Write the MLflow model of a trial to a local folder (no tracking store); returns it."""
    import mlflow.pyfunc

    out_dir = Path(out_dir)
    with tempfile.TemporaryDirectory(prefix="u2rle-model-") as tmp:
        pkg = package_trial(trial_dir, Path(tmp) / "u2rle")
        mlflow.pyfunc.save_model(path=str(out_dir), **_pyfunc_kwargs(pkg, Path(tmp)))
    return out_dir


# --------------------------------------------------------------------------------------
# Logging and registering
# --------------------------------------------------------------------------------------
def encoder_init_tags(meta: dict[str, Any]) -> dict[str, str]:
    """``u2rle.encoder_init.<stage>``: the weights each stage's encoder started from (a
    package file, a ``backbone_weights`` file or ``random``), from a package's u2rle_model.json."""
    tags = {}
    for stage, info in meta.get("stages", {}).items():
        cfg = info.get("config") or {}
        model = cfg.get("model") or {}
        start = f"{model.get('backbone')}:{model['pretrained']}" if model.get("pretrained") else \
            cfg.get("backbone_weights") or "random"
        tags[f"u2rle.encoder_init.{stage}"] = str(start)
    return tags


def _client(tracking_uri: str):
    from mlflow.tracking import MlflowClient

    from pipelines.tracking import prepare_sqlite_store

    prepare_sqlite_store(tracking_uri)
    return MlflowClient(tracking_uri=tracking_uri, registry_uri=tracking_uri)


def _existing_version(client, name: str, run_id: str):
    from mlflow.exceptions import MlflowException

    try:
        versions = client.search_model_versions(f"name = '{name}' and run_id = '{run_id}'")
    except MlflowException:
        return None
    return max(versions, key=lambda v: int(v.version)) if versions else None


def log_trial_model(trial_dir: str | Path, tracking_uri: str, run_id: str, name: str, alias: str | None = None,
                    tags: dict[str, str] | None = None) -> ModelRef:
    """Log a finished trial's model into run ``run_id``, register it as ``name`` and set
    ``alias`` on its version (see the module docstring); returns the version."""
    import mlflow.pyfunc
    from mlflow.entities import LoggedModelOutput
    from mlflow.models import Model

    client = _client(tracking_uri)
    version = _existing_version(client, name, run_id)
    model_id = None
    if version is None:
        run = client.get_run(run_id)
        experiment_id = run.info.experiment_id
        with tempfile.TemporaryDirectory(prefix="u2rle-model-") as tmp, _mlflow_uris(tracking_uri, experiment_id):
            pkg = package_trial(trial_dir, Path(tmp) / "u2rle", {"run_id": run_id, **(tags or {})})
            # The LoggedModel is created here (source run, the run's params, MLflow's context
            # tags) and handed to Model.log without a run: given a run, Model.log asks for the
            # history of every metric key of it, one request per key (169 keys: 0.25 s on
            # sqlite, ~1 s against an HTTP server), to link the ones logged at step 0, and a
            # trial logs none there. The run lists the model as its output below; the version's
            # run is the model's source run.
            model = mlflow.initialize_logged_model(name=MODEL_NAME_IN_RUN, source_run_id=run_id,
                                                   params={k: str(v) for k, v in run.data.params.items()},
                                                   experiment_id=experiment_id)
            info = Model.log(None, mlflow.pyfunc, name=MODEL_NAME_IN_RUN, model_id=model.model_id,
                             registered_model_name=name, await_registration_for=60,
                             **_pyfunc_kwargs(pkg, Path(tmp)))
            meta = json.loads((pkg / "u2rle_model.json").read_text())
            revision = meta["code_revision"]
        model_id = info.model_id
        client.log_outputs(run_id, [LoggedModelOutput(model_id, step=0)])
        logged = client.get_logged_model(model_id)
        if logged.experiment_id != experiment_id:  # MLflow chose another experiment (e.g. a fluent one set)
            raise RuntimeError(f"model {model_id} was logged into experiment {logged.experiment_id}, not the run's "
                               f"{experiment_id}")
        version = client.get_model_version(name, str(info.registered_model_version))
        vtags = {"u2rle.code_revision": revision, "u2rle.u2rle_version": __version__,
                 "u2rle.trial_id": Path(trial_dir).name, **encoder_init_tags(meta), **(tags or {})}
        for k, v in vtags.items():
            client.set_model_version_tag(name, version.version, k, str(v))
    else:
        log.info("run %s already has %s version %s: reusing it", run_id, name, version.version)
        model_id = getattr(version, "model_id", None)
    if alias:
        client.set_registered_model_alias(name, alias, version.version)
    ref = ModelRef(name, str(version.version), run_id, model_id, alias)
    client.set_tag(run_id, "u2rle.model_uri", ref.uri)
    return ref


def register_run_model(tracking_uri: str, trial_dir: str | Path, run_id: str, experiment: str,
                       name: str | None = None, alias: str | None = None,
                       tags: dict[str, str] | None = None) -> ModelRef:
    """:func:`log_trial_model` with the default name ``u2rle-<experiment>``; also writes
    ``<trial_dir>/model.json`` (name, version, URI, alias)."""
    ref = log_trial_model(trial_dir, tracking_uri, run_id, name or default_model_name(experiment), alias, tags)
    (Path(trial_dir) / "model.json").write_text(json.dumps(
        {"name": ref.name, "version": ref.version, "uri": ref.uri, "alias_uri": ref.alias_uri, "run_id": run_id,
         "tracking_uri": tracking_uri}, indent=2))
    return ref


def register_sweep_best(tracking_uri: str, experiment: str, parent_id: str, sweep_dir: str | Path,
                        best_trial_id: str, name: str | None = None) -> str | None:
    """The sweep hook: register the best trial's model, alias ``champion``, tag the parent run.

    Returns ``models:/NAME/VERSION``, or ``None`` when registering failed (the error is
    logged and kept in the parent run's tag ``u2rle.model_error``: the sweep's results stand).
    """
    from pipelines.tracking import Tracker

    tracker = Tracker(tracking_uri, experiment)
    try:
        run_id = tracker.find_run(**{"u2rle.trial_id": best_trial_id, "mlflow.parentRunId": parent_id})
        if run_id is None:
            raise LookupError(f"no MLflow run for trial {best_trial_id} under parent run {parent_id}")
        sweep = Path(sweep_dir).name
        ref = register_run_model(tracking_uri, Path(sweep_dir) / "trials" / best_trial_id, run_id, experiment, name,
                                 CHAMPION, {"u2rle.sweep": sweep})
    except Exception as exc:  # noqa: BLE001 - a registry failure must not lose the sweep
        log.error("could not register the best trial's model: %s: %s", type(exc).__name__, exc)
        tracker.set_tags(parent_id, {"u2rle.model_error": f"{type(exc).__name__}: {exc}"})
        return None
    tracker.set_tags(parent_id, {"u2rle.model_uri": ref.uri, "u2rle.model_name": ref.name,
                                 "u2rle.model_version": ref.version})
    log.info("registered %s (alias %s)", ref.uri, CHAMPION)
    return ref.uri


def register_variants(tracking_uri: str, experiment: str, parent_id: str, sweep_dir: str | Path, mode: str = "min",
                      name: str | None = None) -> dict[str, ModelRef]:
    """The ablation hook: per variant, its best finished seed (validation ``objective``,
    ``mode`` ``min`` or ``max``) as a version of ``name`` with the variant as alias;
    the parent run gets tags ``u2rle.model_uri.<variant>``. Returns ``{variant: version}``."""
    from pipelines.tracking import Tracker

    best: dict[str, tuple[float, Path, dict[str, Any]]] = {}
    sign = 1.0 if mode == "min" else -1.0
    for trial_dir in sorted(Path(sweep_dir, "trials").iterdir()):
        params_path, result_path = trial_dir / "params.json", trial_dir / "result.json"
        if not (params_path.is_file() and result_path.is_file()):
            continue
        params = json.loads(params_path.read_text())
        objective = json.loads(result_path.read_text())["metrics"].get("objective")
        variant = params.get("_variant")
        if variant is None or objective is None:
            continue
        score = sign * float(objective)
        if variant not in best or score < best[variant][0]:
            best[variant] = (score, trial_dir, params)
    tracker = Tracker(tracking_uri, experiment)
    out: dict[str, ModelRef] = {}
    for variant, (_, trial_dir, params) in sorted(best.items()):
        run_id = tracker.find_run(**{"u2rle.trial_id": trial_dir.name, "mlflow.parentRunId": parent_id})
        if run_id is None:
            raise LookupError(f"no MLflow run for trial {trial_dir.name} (variant {variant}) under {parent_id}")
        ref = register_run_model(tracking_uri, trial_dir, run_id, experiment, name, _alias(variant),
                                 {"u2rle.sweep": Path(sweep_dir).name, "u2rle.variant": str(variant),
                                  "u2rle.seed": str(params.get("_seed"))})
        tracker.set_tags(parent_id, {f"u2rle.model_uri.{variant}": ref.uri})
        out[variant] = ref
    return out


# --------------------------------------------------------------------------------------
# Resolving
# --------------------------------------------------------------------------------------
def resolve_model(uri: str, tracking_uri: str | None = None, dst: str | Path | None = None) -> Path:
    """A local model folder for ``uri``: a folder as is; ``models:/NAME@ALIAS``,
    ``models:/NAME/VERSION`` and ``runs:/RUN_ID/model`` downloaded into ``dst`` (default a
    new temporary folder) from ``tracking_uri`` (default ``$MLFLOW_TRACKING_URI``, else
    ``sqlite:///runs/sweeps/mlflow.db``)."""
    from mlflow.exceptions import MlflowException

    if not uri.startswith(("models:/", "runs:/")):
        return Path(uri)
    import mlflow.artifacts

    from pipelines.tracking import default_tracking_uri

    tracking_uri = tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or default_tracking_uri("runs/sweeps")
    dst = Path(dst) if dst is not None else Path(tempfile.mkdtemp(prefix="u2rle-model-"))
    try:
        with _mlflow_uris(tracking_uri):
            return Path(mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=str(dst)))
    except MlflowException as exc:
        raise ValueError(f"{uri}: cannot fetch the model from {tracking_uri} ({exc.message})") from exc
