"""The registered model's output signature is declared (no forward pass when logging it):
it must name exactly the fields a real prediction has, in order, with the declared types."""

from __future__ import annotations

import json

import cv2
import pytest

from pipelines.model_registry import OUTPUT_FIELDS, _signature
from u2rle.predict import Predictor

from .conftest import untrained_checkpoints


def _conforms(value, kind: str) -> bool:
    """``value`` (parsed JSON) is of the declared kind; ``None`` inside arrays is allowed
    (non-finite numbers are written as null)."""
    if kind == "any":
        return True
    if kind.endswith("[]"):
        return isinstance(value, list) and all(v is None or _conforms(v, kind[:-2]) for v in value)
    if kind == "long":
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == "double":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == "boolean":
        return isinstance(value, bool)
    if kind == "string":
        return isinstance(value, str)
    raise AssertionError(f"unknown kind {kind!r}")


def test_conforms_rejects_what_it_should():
    assert _conforms([[1.0, 2.0], [3.0, None]], "double[][]")
    assert not _conforms([1.0, 2.0], "double[][]")
    assert not _conforms(True, "long") and not _conforms(3, "boolean") and not _conforms([1], "string[]")


@pytest.fixture(scope="module")
def prediction(tmp_path_factory, zind_root):
    ck = untrained_checkpoints(tmp_path_factory.mktemp("sig"), width=128)
    image = cv2.cvtColor(cv2.imread(str(next((zind_root / "000" / "panos").glob("*.jpg")))), cv2.COLOR_BGR2RGB)
    pred = Predictor(ck["initial"], ck["refine"], precision="fp32", always_refine=True).predict_image(image, 1.5)
    return json.loads(json.dumps(pred.to_json()))  # as served: through JSON


def test_declared_fields_are_a_real_predictions_fields(prediction):
    assert [name for name, _, _ in OUTPUT_FIELDS] == list(prediction)
    for name, kind, required in OUTPUT_FIELDS:
        value = prediction[name]
        if value is None:
            assert not required, f"{name} is null in a real prediction but declared required"
        else:
            assert _conforms(value, kind), f"{name}: {value!r:.80} is not {kind}"


def test_signature_schema_as_mlflow_writes_it():
    outputs = {c["name"]: c for c in _signature().outputs.to_dict()}
    assert list(outputs) == [name for name, _, _ in OUTPUT_FIELDS]
    assert outputs["polygon_m"]["type"] == "array" and outputs["polygon_m"]["items"] == {
        "type": "array", "items": {"type": "double"}}
    assert outputs["merged"]["items"] == {"type": "boolean"} and outputs["width"]["type"] == "long"
    assert outputs["policy"]["type"] == "any"
    # may be null: no ceiling estimate, a model without a corner head
    assert not outputs["ceiling_height_m"]["required"] and not outputs["corner"]["required"]
    assert outputs["area_m2"]["required"]
    inputs = _signature().inputs.to_dict()
    assert [(c["name"], c["type"], c["required"]) for c in inputs] == [("image", "string", True),
                                                                       ("camera_height_m", "double", False)]
