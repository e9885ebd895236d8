"""The u2rle MLflow pyfunc model: panoramas in, ``u2rle predict``'s JSON out.

Imports MLflow and the u2rle library, never Ray. The model's artifact ``u2rle`` is a
:mod:`u2rle.model_package` folder (both checkpoints, the merge policy, the configs, the
code revision); :class:`U2rleModel` loads it with :func:`u2rle.model_package.load_predictor`,
the same function ``u2rle predict --model`` uses, so both give the same numbers.

Input: a DataFrame with column ``image`` (a base64 string of PNG/JPEG bytes of a 2:1
panorama) and optional ``camera_height_m`` (metres; missing or null: 1.6). Output: a
list with one dict per row, the fields of ``u2rle predict``'s ``NAME.json`` (without its
``image`` path): ``mlflow models serve`` answers ``{"predictions": [{...}, ...]}``.
"""

from __future__ import annotations

import base64
import binascii
import math
import os
from typing import Any

import mlflow.pyfunc
import pandas as pd
from mlflow.exceptions import MlflowException
from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE

__all__ = ["U2rleModel", "predict_rows", "DEVICE_ENV"]

# where the served model runs: auto (CUDA when present) unless this says cpu / cuda:N
DEVICE_ENV = "U2RLE_DEVICE"


def _camera_height(value: Any, row: int) -> float:
    from u2rle.predict import DEFAULT_CAMERA_HEIGHT_M

    if value is None or (isinstance(value, float) and math.isnan(value)):
        return DEFAULT_CAMERA_HEIGHT_M
    try:
        h = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"row {row}: camera_height_m must be a number, got {value!r}") from exc
    if not h > 0:
        raise ValueError(f"row {row}: camera_height_m must be positive, got {h}")
    return h


def decode_image(value: Any, row: int):
    """A row's ``image`` (base64 string of encoded bytes, or the bytes) -> uint8 RGB ``(H, 2H, 3)``."""
    from u2rle.data.sample import decode_panorama

    if isinstance(value, str):
        try:
            data = base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise ValueError(f"row {row}: image is not base64 ({exc})") from exc
    elif isinstance(value, (bytes, bytearray)):
        data = bytes(value)
    else:
        raise ValueError(f"row {row}: image must be a base64 string, got {type(value).__name__}")
    return decode_panorama(data, f"row {row}")


def predict_rows(predictor, frame) -> list[dict[str, Any]]:
    """Run ``predictor`` on every row of ``frame`` (see the module docstring)."""
    if isinstance(frame, dict):
        frame = pd.DataFrame(frame)
    if not isinstance(frame, pd.DataFrame) or "image" not in frame.columns:
        raise ValueError("input must be a table with a column 'image' (base64 PNG/JPEG) and optional "
                         "'camera_height_m'")
    heights = frame["camera_height_m"] if "camera_height_m" in frame.columns else [None] * len(frame)
    out = []
    for row, (value, height) in enumerate(zip(frame["image"], heights, strict=True)):
        image = decode_image(value, row)
        out.append(predictor.predict_image(image, _camera_height(height, row)).to_json())
    return out


class U2rleModel(mlflow.pyfunc.PythonModel):
    """Both U2RLE stages and their merge policy as one pyfunc model (see the module docstring)."""

    def load_context(self, context) -> None:
        from u2rle.model_package import load_predictor

        # the same precision and layout rule as `u2rle predict` (auto: bf16 + channels-last, and
        # so the fused CPU kernels, where the hardware runs bf16), so a served answer equals the
        # command's for the same image
        self.predictor = load_predictor(context.artifacts["u2rle"], device=os.environ.get(DEVICE_ENV, "auto"),
                                        precision="auto", channels_last=None)

    def predict(self, context, model_input: pd.DataFrame, params=None):  # DataFrame: no type-hint conversion
        """``model_input``: DataFrame (``image``, ``camera_height_m``) -> list of dicts, one per row."""
        try:
            return predict_rows(self.predictor, model_input)
        except ValueError as exc:  # a bad row is the caller's error: HTTP 400 with the message
            raise MlflowException(str(exc), error_code=INVALID_PARAMETER_VALUE) from exc
