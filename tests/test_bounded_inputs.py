"""Bounded inputs: an image's size is read from its header before decoding; beyond the
pixel limit ``u2rle predict`` and the served model refuse it (a JPEG is decoded reduced);
the served model refuses request bodies beyond a limit with HTTP 413 and answers ``/ping``
meanwhile. The big image is a real 30000x15000 RGB PNG of 1.35 MB (1.35 GB decoded),
written here in compressed blocks so that making it never holds its pixels."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import http.client
import json
import os
import struct
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipelines.mlflow_server import free_port
from u2rle.bounded_image import (
    DEFAULT_MAX_PIXELS,
    MAX_PIXELS_ENV,
    ImageTooLarge,
    decode_panorama_bounded,
    image_size,
    max_pixels_setting,
    read_panorama_bounded,
)
from u2rle.cli import main

from .conftest import serving, untrained_checkpoints

ROOT = Path(__file__).resolve().parent.parent
BIG_W, BIG_H = 30000, 15000
RSS_BOUND_KB = 2 * 1024 * 1024  # 2 GiB
SERVE_START_TIMEOUT_S = 180


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def write_constant_png(path: Path, width: int, height: int, value: int = 128, rows_per_block: int = 50) -> Path:
    """A valid 8-bit RGB PNG of one grey level, written without holding its pixels.

    One block of ``rows_per_block`` rows is deflated once, ended with a full flush (so it
    refers to nothing before it), and repeated; the zlib stream's Adler-32 is computed row by row.
    """
    assert height % rows_per_block == 0
    row = b"\x00" + bytes([value]) * (3 * width)  # filter type 0, then RGB
    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = comp.compress(row * rows_per_block) + comp.flush(zlib.Z_FULL_FLUSH)
    adler = 1
    for _ in range(height):
        adler = zlib.adler32(row, adler)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)))
        f.write(_png_chunk(b"IDAT", b"\x78\xda"))  # zlib header
        for _ in range(height // rows_per_block):
            f.write(_png_chunk(b"IDAT", block))
        f.write(_png_chunk(b"IDAT", b"\x03\x00" + struct.pack(">I", adler)) + _png_chunk(b"IEND", b""))
    return path


@pytest.fixture(scope="module")
def big_png(tmp_path_factory) -> Path:
    return write_constant_png(tmp_path_factory.mktemp("big") / "huge.png", BIG_W, BIG_H)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    return untrained_checkpoints(tmp_path_factory.mktemp("ckpt"), width=256)


def test_constant_png_writer_makes_a_valid_png(tmp_path):
    img = cv2.imread(str(write_constant_png(tmp_path / "s.png", 200, 100, 77)), cv2.IMREAD_UNCHANGED)
    assert img.shape == (100, 200, 3) and (img == 77).all()


def test_image_size_reads_the_header_of_each_format(tmp_path):
    img = np.random.default_rng(0).integers(0, 255, (40, 80, 3), dtype=np.uint8)
    for ext in (".png", ".jpg", ".webp", ".tif", ".bmp"):
        path = tmp_path / f"p{ext}"
        assert cv2.imwrite(str(path), img)
        w, h, fmt = image_size(path)
        assert (w, h) == (80, 40), ext
        assert image_size(path.read_bytes(), "row 0")[:2] == (80, 40)
    for params in ([cv2.IMWRITE_WEBP_QUALITY, 101], [cv2.IMWRITE_WEBP_QUALITY, 80]):  # lossless VP8L, lossy VP8
        ok, buf = cv2.imencode(".webp", img, params)
        assert ok and image_size(buf.tobytes())[:2] == (80, 40)
    # a 16-bit grey PNG is read as before (same values as the unbounded reader)
    gray16 = tmp_path / "g16.png"
    cv2.imwrite(str(gray16), (np.arange(80 * 40).reshape(40, 80) * 7 % 65535).astype(np.uint16))
    from u2rle.data.sample import read_panorama

    np.testing.assert_array_equal(read_panorama_bounded(gray16), read_panorama(gray16))


def test_the_big_png_is_refused_from_its_header(big_png):
    assert big_png.stat().st_size < 2_000_000
    assert image_size(big_png) == (BIG_W, BIG_H, "PNG")
    with pytest.raises(ImageTooLarge) as err:
        read_panorama_bounded(big_png)
    msg = str(err.value)
    assert str(big_png) in msg and "30000x15000" in msg and "450.0 MP" in msg
    assert f"limit of {DEFAULT_MAX_PIXELS} pixels" in msg and "--max-pixels" in msg
    with pytest.raises(ImageTooLarge, match="row 3: image of 30000x15000 pixels"):
        decode_panorama_bounded(big_png.read_bytes(), "row 3")


def test_unreadable_headers_and_sizes_name_the_file(tmp_path):
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")  # a PNG signature and nothing after
    with pytest.raises(ValueError, match=f"{junk}: not a readable image .cannot read its size"):
        read_panorama_bounded(junk)
    with pytest.raises(ValueError, match="row 1: not a readable image"):
        decode_panorama_bounded(b"not an image at all", "row 1")
    with pytest.raises(ValueError, match="no such image file"):
        read_panorama_bounded(tmp_path / "missing.jpg")
    # beyond the limit and not 2:1: the 2:1 refusal, still without decoding
    wide = write_constant_png(tmp_path / "wide.png", 300, 100)
    with pytest.raises(ValueError, match="300x100 is not 2:1"):
        read_panorama_bounded(wide, max_pixels=1000)


def test_a_jpeg_beyond_the_limit_is_decoded_reduced(tmp_path):
    rng = np.random.default_rng(1)
    img = cv2.resize(rng.integers(0, 255, (16, 32, 3), dtype=np.uint8), (512, 256), interpolation=cv2.INTER_LINEAR)
    jpg, png = tmp_path / "r.jpg", tmp_path / "r.png"
    cv2.imwrite(str(jpg), img, [cv2.IMWRITE_JPEG_QUALITY, 98])
    cv2.imwrite(str(png), img)
    full = read_panorama_bounded(jpg)
    assert full.shape == (256, 512, 3)
    for limit, shape in ((40_000, (128, 256, 3)), (9_000, (64, 128, 3)), (2_100, (32, 64, 3))):
        reduced = read_panorama_bounded(jpg, max_pixels=limit)  # 1/2, 1/4, 1/8
        assert reduced.shape == shape
        expect = cv2.resize(full, shape[1::-1], interpolation=cv2.INTER_AREA)
        assert np.abs(reduced.astype(int) - expect).mean() < 4
        np.testing.assert_array_equal(decode_panorama_bounded(jpg.read_bytes(), max_pixels=limit), reduced)
    with pytest.raises(ImageTooLarge, match="512x256 pixels .* limit of 1000 pixels"):
        read_panorama_bounded(jpg, max_pixels=1000)  # 1/8 is 64x32 = 2048 pixels: still too many
    with pytest.raises(ImageTooLarge, match="limit of 40000 pixels"):
        read_panorama_bounded(png, max_pixels=40_000)  # PNG cannot be decoded reduced


def test_limit_settings(monkeypatch):
    monkeypatch.delenv(MAX_PIXELS_ENV, raising=False)
    assert max_pixels_setting() == DEFAULT_MAX_PIXELS == 100_000_000
    assert max_pixels_setting("1e6") == max_pixels_setting(1_000_000) == 1_000_000
    monkeypatch.setenv(MAX_PIXELS_ENV, "5_000")
    assert max_pixels_setting() == 5000 and max_pixels_setting(7) == 7
    monkeypatch.setenv(MAX_PIXELS_ENV, "lots")
    with pytest.raises(ValueError, match="U2RLE_MAX_PIXELS: pixel limit must be a number"):
        max_pixels_setting()
    with pytest.raises(ValueError, match="positive whole number"):
        max_pixels_setting("0.5")


def _predict_rss(args: list[str], env: dict[str, str] | None = None) -> tuple[int, str, int]:
    """``u2rle predict ARGS`` in a fresh process: (exit code, stderr, its peak RSS in KiB)."""
    code = ("import resource, sys\nfrom u2rle.cli import main\nrc = main(sys.argv[1:])\n"
            "print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
            "sys.exit(rc)\n")
    proc = subprocess.run([sys.executable, "-c", code, "predict", *args], capture_output=True, text=True,
                          timeout=600, cwd=ROOT, env=dict(os.environ, OMP_NUM_THREADS="1", TQDM_DISABLE="1",
                                                          **(env or {})))
    [line] = [ln for ln in proc.stderr.splitlines() if ln.startswith("PEAK_RSS_KB")]
    return proc.returncode, proc.stderr, int(line.split()[1])


def test_predict_refuses_the_30000x15000_png_with_the_limit_and_bounded_memory(big_png, checkpoints, tmp_path):
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.full((128, 256, 3), 120, np.uint8))
    rc, err, rss_kb = _predict_rss([str(big_png), str(good), "--initial", str(checkpoints["initial"]),
                                    "--out", str(tmp_path / "o"), "--device", "cpu", "--no-overlays"])
    print(f"u2rle predict on {BIG_W}x{BIG_H} PNG + a small one: exit {rc}, peak RSS {rss_kb / 1024:.0f} MiB")
    assert rc == 1, err
    assert f"u2rle predict: {big_png}: image of 30000x15000 pixels (450.0 MP) is beyond the limit of " \
           f"{DEFAULT_MAX_PIXELS} pixels" in err
    assert (tmp_path / "o" / "good.json").is_file() and not (tmp_path / "o" / "huge.json").exists()
    assert rss_kb < RSS_BOUND_KB


def test_predict_max_pixels_flag_and_environment(checkpoints, tmp_path, capsys, monkeypatch):
    img = tmp_path / "p.png"
    cv2.imwrite(str(img), np.full((128, 256, 3), 90, np.uint8))  # 32768 pixels
    args = [str(img), "--initial", str(checkpoints["initial"]), "--device", "cpu", "--no-overlays"]
    assert main(["predict", *args, "--out", str(tmp_path / "a"), "--max-pixels", "30000"]) == 1
    assert "256x128 pixels (0.0 MP) is beyond the limit of 30000 pixels" in capsys.readouterr().err
    monkeypatch.setenv(MAX_PIXELS_ENV, "30000")
    assert main(["predict", *args, "--out", str(tmp_path / "b")]) == 1
    assert "limit of 30000 pixels" in capsys.readouterr().err
    assert main(["predict", *args, "--out", str(tmp_path / "c"), "--max-pixels", "40000"]) == 0  # the flag wins
    assert (tmp_path / "c" / "p.json").is_file()
    assert main(["predict", *args, "--out", str(tmp_path / "d"), "--max-pixels", "many"]) == 2


# --------------------------------------------------------------------------------------
# The served model
# --------------------------------------------------------------------------------------
def test_served_model_predict_refuses_the_big_png(big_png, monkeypatch):
    from mlflow.exceptions import MlflowException

    from pipelines.served_model import U2rleModel, predict_rows, served_max_pixels

    b64 = base64.b64encode(big_png.read_bytes()).decode("ascii")
    with pytest.raises(ValueError) as err:
        predict_rows(None, {"image": [b64]})  # refused before the predictor is used
    msg = str(err.value)
    assert msg.startswith("row 0: image of 30000x15000 pixels (450.0 MP)") and "limit of 100000000 pixels" in msg
    assert "U2RLE_MAX_PIXELS" in msg and "max_pixels" in msg
    model = U2rleModel()
    model.predictor, model.max_pixels = None, 1000
    with pytest.raises(MlflowException) as mlerr:  # served as HTTP 400 with the message
        model.predict(None, __import__("pandas").DataFrame({"image": [b64]}))
    assert mlerr.value.get_http_status_code() == 400 and "limit of 1000 pixels" in mlerr.value.message
    # the limit: $U2RLE_MAX_PIXELS, else the model config's max_pixels, else 100 MP
    monkeypatch.delenv(MAX_PIXELS_ENV, raising=False)
    assert served_max_pixels(None) == served_max_pixels({}) == DEFAULT_MAX_PIXELS
    assert served_max_pixels({"max_pixels": 5e7}) == 50_000_000
    monkeypatch.setenv(MAX_PIXELS_ENV, "1e6")
    assert served_max_pixels({"max_pixels": 5e7}) == 1_000_000


def _asgi_call(app, method: str, body_chunks: list[bytes], headers: list[tuple[bytes, bytes]]):
    """Run one request through an ASGI app; returns (status, body, what the inner app read)."""
    sent: list[dict] = []
    incoming = [{"type": "http.request", "body": c, "more_body": i < len(body_chunks) - 1}
                for i, c in enumerate(body_chunks)] or [{"type": "http.request", "body": b"", "more_body": False}]

    async def receive():
        return incoming.pop(0) if incoming else {"type": "http.disconnect"}

    async def send(message):
        if message["type"] == "http.response.start":
            unread.append(len(incoming))  # body messages the client had still to send when answered
        sent.append(message)

    unread: list[int] = []

    scope = {"type": "http", "method": method, "path": "/invocations", "headers": headers}
    asyncio.run(app(scope, receive, send))
    status = next(m["status"] for m in sent if m["type"] == "http.response.start")
    _asgi_call.unread = unread[0]
    return status, b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")


def test_body_limit_middleware():
    from pipelines.served_model import BodyLimit

    seen: list[bytes] = []

    async def inner(scope, receive, send):
        message = await receive()
        seen.append(message["body"])
        assert not message["more_body"]
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    app = BodyLimit(inner, max_bytes=10)
    # declared too large: refused before reading, the app never runs
    status, body = _asgi_call(app, "POST", [b"x" * 4, b"x" * 4, b"x" * 4], [(b"content-length", b"12")])
    assert status == 413 and seen == []
    assert "12 bytes is beyond the server's limit of 10 bytes" in json.loads(body)["message"]
    # ... after the body was read and thrown away: a client still sending would see a broken pipe
    assert _asgi_call.unread == 0
    # streamed (no Content-Length) beyond the limit: refused when it goes beyond, the rest thrown away
    status, body = _asgi_call(app, "POST", [b"x" * 6, b"x" * 6, b"x" * 6, b"x" * 6], [])
    assert status == 413 and seen == [] and "more than 10 bytes" in json.loads(body)["message"]
    assert _asgi_call.unread == 0
    # within the limit: the app reads the whole body at once
    assert _asgi_call(app, "POST", [b"abc", b"defg"], []) == (200, b"ok") and seen == [b"abcdefg"]
    assert _asgi_call(app, "POST", [b"x"], [(b"content-length", b"lots")])[0] == 400
    assert _asgi_call(app, "GET", [], [])[0] == 200  # no body: passes


def test_serve_settings(monkeypatch):
    from pipelines.served_model import MAX_BODY_ENV, _parser, max_body_bytes_setting

    monkeypatch.delenv(MAX_BODY_ENV, raising=False)
    assert max_body_bytes_setting() == 100 * 2**20 and max_body_bytes_setting(0.5) == 2**19
    monkeypatch.setenv(MAX_BODY_ENV, "8")
    assert max_body_bytes_setting() == 8 * 2**20
    for bad in ("0", "-1", "inf"):
        with pytest.raises(ValueError, match="positive number of MiB"):
            max_body_bytes_setting(float(bad))
    args = _parser().parse_args(["-m", "models:/m@champion"])
    assert args.host == "127.0.0.1" and args.max_concurrent == 2  # loopback unless told otherwise


# --------------------------------------------------------------------------------------
# A real server: python -m pipelines.served_model
# --------------------------------------------------------------------------------------
def peak_rss_kb(pid: int) -> int:
    """A live process's peak resident memory in KiB (Linux ``VmHWM``; else its RSS now)."""
    status = Path(f"/proc/{pid}/status")
    if status.is_file():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    import psutil

    return psutil.Process(pid).memory_info().rss // 1024


@pytest.fixture(scope="module")
def model_folder(checkpoints, tmp_path_factory):
    """The MLflow model of the untrained checkpoints (no tracking store)."""
    from pipelines.model_registry import save_model_folder

    root = tmp_path_factory.mktemp("model")
    trial = root / "trial"
    trial.mkdir()
    from u2rle.merge import MergePolicy

    (trial / "result.json").write_text(json.dumps({"stages": {k: str(v) for k, v in checkpoints.items()},
                                                   "policy": MergePolicy().to_dict(), "metrics": {}}))
    return save_model_folder(trial, root / "model")


@contextlib.contextmanager
def _serving(folder: Path, log_path: Path, *extra: str):
    """``python -m pipelines.served_model`` on 127.0.0.1 in its own process group: yields (url, port, pid)."""
    port = free_port()
    env = dict(os.environ, MLFLOW_DISABLE_TELEMETRY="true", U2RLE_DEVICE="cpu", OMP_NUM_THREADS="1",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "pipelines.served_model", "-m", str(folder), "--host", "127.0.0.1",
           "--port", str(port), *extra]
    with serving(cmd, port, log_path, env, SERVE_START_TIMEOUT_S, cwd=ROOT) as (url, proc, _):
        yield url, port, proc.pid


def _post(url: str, body: bytes, timeout: float = 120) -> tuple[int, dict]:
    req = urllib.request.Request(url + "/invocations", data=body, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def _rows(*images: bytes) -> bytes:
    data = [[base64.b64encode(b).decode("ascii"), 1.6] for b in images]
    return json.dumps({"dataframe_split": {"columns": ["image", "camera_height_m"], "data": data}}).encode()


def _ping(url: str) -> float:
    t0 = time.perf_counter()
    with urllib.request.urlopen(url + "/ping", timeout=5) as r:
        assert r.status == 200
    return time.perf_counter() - t0


def _chunked_post(port: int, chunks, pause_s: float) -> tuple[int, dict]:
    """POST /invocations with Transfer-Encoding: chunked (no Content-Length), ``pause_s`` between chunks."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    conn.putrequest("POST", "/invocations")
    conn.putheader("Content-Type", "application/json")
    conn.putheader("Transfer-Encoding", "chunked")
    conn.endheaders()
    try:
        for chunk in chunks:
            conn.send(b"%x\r\n%s\r\n" % (len(chunk), chunk))
            time.sleep(pause_s)
        conn.send(b"0\r\n\r\n")
    except (BrokenPipeError, ConnectionResetError):
        pass  # the server may answer and stop reading before the last chunk
    resp = conn.getresponse()
    out = resp.status, json.loads(resp.read())
    conn.close()
    return out


@pytest.mark.slow
def test_served_model_bounds_images_and_bodies_and_answers_ping(model_folder, big_png, zind_root, tmp_path):
    real = sorted((zind_root / "000" / "panos").glob("*.jpg"))[0].read_bytes()
    big_body = _rows(big_png.read_bytes())
    assert len(big_body) < 2 * 2**20  # within the body limit below: refused for its pixels
    with _serving(model_folder, tmp_path / "serve.log", "--max-body-mb", "2") as (url, port, pid):
        status, answer = _post(url, _rows(real))
        assert status == 200 and len(answer["predictions"][0]["polygon_m"]) == 256

        # the 30000x15000 PNG: HTTP 400 naming the row, the size and the limit
        status, answer = _post(url, big_body)
        assert status == 400, answer
        assert "row 0: image of 30000x15000 pixels" in answer["message"]
        assert "limit of 100000000 pixels" in answer["message"]

        # a body beyond 2 MiB with a Content-Length: 413 before it is read
        status, answer = _post(url, b"x" * (3 * 2**20))
        assert status == 413 and "beyond the server's limit of 2097152 bytes" in answer["message"]

        # streamed slowly, without a Content-Length: /ping answers while it arrives; 413 when it goes beyond
        result: dict = {}
        sender = threading.Thread(target=lambda: result.update(
            answer=_chunked_post(port, [b" " * 2**18] * 12, pause_s=0.25)))
        sender.start()
        pings = []
        while sender.is_alive():
            pings.append(_ping(url))
            time.sleep(0.1)
        sender.join()
        status, answer = result["answer"]
        assert status == 413 and "more than 2097152 bytes" in answer["message"]
        assert len(pings) >= 5 and max(pings) < 2.0, pings

        # still serving, and its memory stayed bounded throughout
        assert _post(url, _rows(real))[0] == 200
        peak_kb = peak_rss_kb(pid)
        print(f"served model peak RSS {peak_kb / 1024:.0f} MiB; /ping max {max(pings):.3f} s")
        assert peak_kb < RSS_BOUND_KB
