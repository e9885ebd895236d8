"""The u2rle MLflow pyfunc model: panoramas in, ``u2rle predict``'s JSON out.

Imports MLflow and the u2rle library, never Ray. The model's artifact ``u2rle`` is a
:mod:`u2rle.model_package` folder (both checkpoints, the merge policy, the configs, the
code revision); :class:`U2rleModel` loads it with :func:`u2rle.model_package.load_predictor`,
the same function ``u2rle predict --model`` uses, so both give the same numbers.

Input: a DataFrame with column ``image`` (a base64 string of PNG/JPEG bytes of a 2:1
panorama) and optional ``camera_height_m`` (metres; missing or null: 1.6). Output: a
list with one dict per row, the fields of ``u2rle predict``'s ``NAME.json`` (without its
``image`` path): the server answers ``{"predictions": [{...}, ...]}``. Its ``floor_plan``
gives each wall's distance and length with their sigma and the area's interval, scaled by
the calibration packaged with the model (:mod:`u2rle.calibration`).

Bounded inputs. Each image's size is read from its header before it is decoded
(:mod:`u2rle.bounded_image`): beyond the pixel limit (``$U2RLE_MAX_PIXELS``, else the
model config's ``max_pixels``, else 100 MP) a JPEG is decoded reduced, any other image is
refused, HTTP 400 naming the row, its size and the limit. ``mlflow models serve`` reads
the whole request body into memory whatever its size, so serve with this module, which
builds MLflow's own scoring app and puts :class:`BodyLimit` in front of it (a body beyond
the limit: HTTP 413; at most ``--max-concurrent`` requests read and run at once; ``/ping``
answers throughout)::

    u2rle serve -m models:/u2rle-debug@champion --host 127.0.0.1 --port 5001 \\
        [--tracking-uri URI] [--max-body-mb 100] [--max-pixels 100000000] [--max-concurrent 2]

It runs in the current environment (as ``mlflow models serve --env-manager local``).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import binascii
import json
import math
import os
import sys
import tempfile
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

import mlflow.pyfunc
import pandas as pd
from mlflow.exceptions import MlflowException
from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE

from pipelines.serve_options import DEFAULT_MAX_BODY_MB, DEFAULT_MAX_CONCURRENT, MAX_BODY_ENV, add_serve_arguments

__all__ = ["U2rleModel", "predict_rows", "DEVICE_ENV", "BodyLimit", "build_app", "main"]

# where the served model runs: auto (CUDA when present) unless this says cpu / cuda:N
DEVICE_ENV = "U2RLE_DEVICE"
# the largest request body the server reads (MAX_BODY_ENV, MiB; a 12000x6000 JPEG is ~30 MB, 40 MB in
# base64) and the serving options live in pipelines.serve_options, importable without MLflow

MODEL_CONFIG_MAX_PIXELS = "max_pixels"  # key of the model config (mlflow's model_config)
SERVE_HINT = "the server's --max-pixels, $U2RLE_MAX_PIXELS or the model config's max_pixels raises it"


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


def served_max_pixels(model_config: dict[str, Any] | None = None) -> int:
    """The served model's pixel limit: ``$U2RLE_MAX_PIXELS``, else the model config's
    ``max_pixels`` (given when the model is logged, or at serve time as JSON in
    ``$SERVING_MODEL_CONFIG``, e.g. ``{"max_pixels": 50000000}``, which MLflow's scoring server
    reads), else 100 MP."""
    from u2rle.bounded_image import MAX_PIXELS_ENV, max_pixels_setting

    configured = (model_config or {}).get(MODEL_CONFIG_MAX_PIXELS)
    if os.environ.get(MAX_PIXELS_ENV, "").strip() or configured is None:
        return max_pixels_setting()
    try:
        return max_pixels_setting(configured)
    except ValueError as exc:
        raise ValueError(f"model config {MODEL_CONFIG_MAX_PIXELS}: {exc}") from None


def decode_image(value: Any, row: int, max_pixels: int | None = None):
    """A row's ``image`` (base64 string of encoded bytes, or the bytes) -> uint8 RGB ``(H, 2H, 3)``,
    within ``max_pixels`` (:func:`u2rle.bounded_image.decode_panorama_bounded`)."""
    from u2rle.bounded_image import decode_panorama_bounded

    if isinstance(value, str):
        try:
            data = base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise ValueError(f"row {row}: image is not base64 ({exc})") from exc
    elif isinstance(value, (bytes, bytearray)):
        data = bytes(value)
    else:
        raise ValueError(f"row {row}: image must be a base64 string, got {type(value).__name__}")
    return decode_panorama_bounded(data, f"row {row}", max_pixels, hint=SERVE_HINT)


def predict_rows(predictor, frame, max_pixels: int | None = None) -> list[dict[str, Any]]:
    """Run ``predictor`` on every row of ``frame`` (see the module docstring); images beyond
    ``max_pixels`` (default :func:`u2rle.bounded_image.max_pixels_setting`) are refused."""
    if isinstance(frame, dict):
        frame = pd.DataFrame(frame)
    if not isinstance(frame, pd.DataFrame) or "image" not in frame.columns:
        raise ValueError("input must be a table with a column 'image' (base64 PNG/JPEG) and optional "
                         "'camera_height_m'")
    heights = frame["camera_height_m"] if "camera_height_m" in frame.columns else [None] * len(frame)
    out = []
    for row, (value, height) in enumerate(zip(frame["image"], heights, strict=True)):
        image = decode_image(value, row, max_pixels)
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
        self.max_pixels = served_max_pixels(getattr(context, "model_config", None))

    def predict(self, context, model_input: pd.DataFrame, params=None):  # DataFrame: no type-hint conversion
        """``model_input``: DataFrame (``image``, ``camera_height_m``) -> list of dicts, one per row."""
        try:
            return predict_rows(self.predictor, model_input, getattr(self, "max_pixels", None))
        except ValueError as exc:  # a bad row is the caller's error: HTTP 400 with the message
            raise MlflowException(str(exc), error_code=INVALID_PARAMETER_VALUE) from exc


# --------------------------------------------------------------------------------------
# Serving with a bounded request body
# --------------------------------------------------------------------------------------
Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]


def max_body_bytes_setting(max_body_mb: float | None = None) -> int:
    """The body limit in bytes: ``max_body_mb`` MiB, else ``$U2RLE_MAX_BODY_MB``, else 100 MiB."""
    text = max_body_mb if max_body_mb is not None else os.environ.get(MAX_BODY_ENV, "").strip() or DEFAULT_MAX_BODY_MB
    try:
        mb = float(text)
    except ValueError:
        raise ValueError(f"${MAX_BODY_ENV}: the body limit must be a number of MiB, got {text!r}") from None
    if not (mb > 0 and math.isfinite(mb)):
        raise ValueError(f"the body limit must be a positive number of MiB, got {text!r}")
    return max(1, int(mb * 2**20))


DRAIN_MAX_BYTES = 256 * 2**20  # the most of a refused body read (and thrown away) before answering
DRAIN_S = 10.0  # and for how long


async def _drain(receive: Receive, max_bytes: int = DRAIN_MAX_BYTES, max_s: float = DRAIN_S) -> None:
    """Read and discard the rest of a request body, within a byte and a time budget."""
    loop = asyncio.get_running_loop()
    deadline, size = loop.time() + max_s, 0
    while size <= max_bytes:
        try:
            message = await asyncio.wait_for(receive(), max(0.0, deadline - loop.time()))
        except TimeoutError:
            return
        if message["type"] == "http.disconnect" or not message.get("more_body", False):
            return
        size += len(message.get("body", b""))


class BodyLimit:
    """ASGI middleware in front of MLflow's scoring app: bounded request bodies.

    A request that declares a ``Content-Length`` beyond ``max_bytes`` is refused with HTTP 413
    without keeping any of its body; a body sent without one (chunked) is read up to
    ``max_bytes`` and refused the moment it goes beyond. Before the 413 the rest of the body
    is read and thrown away (up to :data:`DRAIN_MAX_BYTES` and :data:`DRAIN_S` seconds, in
    chunks, holding no slot): a server that answered and closed while the client was still
    sending would reset the connection, and the client would see a broken pipe instead of
    the answer (HTTP servers' "lingering close"). At most ``max_concurrent`` requests
    with a body are read and run at once: the others wait, their bodies unread, so the peak
    memory is ``max_concurrent`` times that of one bounded request. Requests without a body
    (``GET /ping``, ``/health``, ``/version``) pass at once, whatever the others do.
    """

    def __init__(self, app: Callable[[Scope, Receive, Send], Awaitable[None]], max_bytes: int,
                 max_concurrent: int | None = DEFAULT_MAX_CONCURRENT) -> None:
        if max_bytes < 1:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        if max_concurrent is not None and max_concurrent < 1:
            raise ValueError(f"max_concurrent must be positive, got {max_concurrent}")
        self.app, self.max_bytes = app, int(max_bytes)
        self._slots = asyncio.Semaphore(max_concurrent) if max_concurrent else None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        declared = self._content_length(scope)
        if declared == -1:
            await self._refuse(send, 400, "BAD_REQUEST", "the Content-Length header is not a number")
            return
        if declared is not None and declared > self.max_bytes:
            await _drain(receive)
            await self._too_large(send, f"a request body of {declared} bytes")
            return
        if self._slots is None:
            too_large = await self._forward(scope, receive, send)
        else:
            async with self._slots:
                too_large = await self._forward(scope, receive, send)
        if too_large:  # the slot is free again while the rest of the body is thrown away
            await _drain(receive)
            await self._too_large(send, f"a request body of more than {self.max_bytes} bytes")

    async def _forward(self, scope: Scope, receive: Receive, send: Send) -> bool:
        """Read the body (up to the limit), then hand it to the app in one message; ``True``
        (nothing answered yet) when the body went beyond the limit."""
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":  # the client went away: nothing to answer
                return False
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                chunks.clear()
                return True
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = [b"".join(chunks)]
        chunks.clear()

        async def replay() -> Message:
            if body:  # the body once, then whatever the server says next (a disconnect)
                return {"type": "http.request", "body": body.pop(), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)
        return False

    @staticmethod
    def _content_length(scope: Scope) -> int | None:
        for key, value in scope.get("headers", ()):
            if key.lower() == b"content-length":
                try:
                    return int(value)
                except ValueError:
                    return -1
        return None

    async def _too_large(self, send: Send, what: str) -> None:
        await self._refuse(send, 413, "REQUEST_TOO_LARGE",
                           f"{what} is beyond the server's limit of {self.max_bytes} bytes "
                           f"({self.max_bytes / 2**20:g} MiB); --max-body-mb or ${MAX_BODY_ENV} raises it")

    @staticmethod
    async def _refuse(send: Send, status: int, code: str, message: str) -> None:
        content = json.dumps({"error_code": code, "message": message}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(content)).encode())]})
        await send({"type": "http.response.body", "body": content, "more_body": False})


def build_app(model_uri: str, tracking_uri: str | None = None, max_body_bytes: int | None = None,
              max_concurrent: int | None = DEFAULT_MAX_CONCURRENT, download_dir: str | None = None) -> BodyLimit:
    """MLflow's scoring app (:func:`mlflow.pyfunc.scoring_server.init`, the app ``mlflow models
    serve`` runs) for ``model_uri`` behind :class:`BodyLimit`.

    ``model_uri``: a local model folder, ``models:/NAME@ALIAS``, ``models:/NAME/VERSION`` or
    ``runs:/RUN_ID/model`` (fetched from ``tracking_uri`` into ``download_dir``, see
    :func:`pipelines.model_registry.resolve_model`).
    """
    from mlflow.pyfunc import scoring_server

    from pipelines.model_registry import resolve_model

    folder = resolve_model(model_uri, tracking_uri, download_dir)
    model = scoring_server.load_model_with_mlflow_config(str(folder))  # with $SERVING_MODEL_CONFIG, as mlflow serves it
    limit = max_body_bytes if max_body_bytes is not None else max_body_bytes_setting()
    return BodyLimit(scoring_server.init(model), limit, max_concurrent)


def _parser() -> argparse.ArgumentParser:
    return add_serve_arguments(argparse.ArgumentParser(
        prog="python -m pipelines.served_model",
        description="Serve a u2rle MLflow model (MLflow's scoring server: /invocations, /ping, /health, /version) "
                    "with bounded requests."))


def serve(args: argparse.Namespace, prog: str = "u2rle serve") -> int:
    """Serve ``args.model_uri`` until Ctrl-C / SIGTERM (the options of :func:`add_serve_arguments`)."""
    import uvicorn

    from u2rle.bounded_image import MAX_PIXELS_ENV, parse_pixel_count

    try:
        limit = max_body_bytes_setting(args.max_body_mb)
        if args.max_pixels is not None:  # read by U2rleModel.load_context, in this process
            os.environ[MAX_PIXELS_ENV] = str(parse_pixel_count(args.max_pixels))
        if args.max_concurrent < 1:
            raise ValueError(f"--max-concurrent must be positive, got {args.max_concurrent}")
        with tempfile.TemporaryDirectory(prefix="u2rle-served-") as tmp:
            app = build_app(args.model_uri, args.tracking_uri, limit, args.max_concurrent, tmp)
            print(f"serving {args.model_uri} at http://{args.host}:{args.port} (bodies up to "
                  f"{limit / 2**20:g} MiB, {args.max_concurrent} at once); Ctrl-C or SIGTERM stops it", flush=True)
            uvicorn.run(app, host=args.host, port=args.port, log_level="info")
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m pipelines.served_model -m URI ...`` (see the module docstring)."""
    return serve(_parser().parse_args(argv), prog=_parser().prog)


if __name__ == "__main__":
    sys.exit(main())
