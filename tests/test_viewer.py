"""``u2rle predict --export html``: the pages' content, and the pages opened in headless Chromium.

The browser tests need Chromium (Debian's ``chromium``; ``U2RLE_CHROMIUM`` names another
binary) and skip, saying so, without it. Chromium runs with SwiftShader (software WebGL),
``--virtual-time-budget`` lets the page load and render before the DOM is dumped or the
screenshot taken, and ``--enable-logging=stderr`` prints every console message as a
``CONSOLE`` line, which is how the console is checked.
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from u2rle.viewer import PAGE_CSP, PREDICT_FORMATS, THREE_FILES, check_formats, room_page

from .conftest import untrained_checkpoints

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
WINDOW = (1280, 1000)
VIRTUAL_TIME_MS = 15000
CHROMIUM_TIMEOUT_S = 180
# With --disable-gpu the browser composites the WebGL canvas in software and reads it back;
# SwiftShader then notes "GPU stall due to ReadPixels" on the page's console. That note comes
# from the browser's compositor, not from the page (the page itself reads no pixels).
BROWSER_NOTES = (re.compile(r"GL Driver Message \(OpenGL, Performance, .*\): GPU stall due to ReadPixels"),)


def _chromium() -> str | None:
    env = os.environ.get("U2RLE_CHROMIUM")
    if env:
        return env
    return next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)


@pytest.fixture(scope="module")
def chromium() -> str:
    path = _chromium()
    if path is None:
        pytest.skip("Chromium not found (tried U2RLE_CHROMIUM, " + ", ".join(CHROMIUM_NAMES)
                    + "): install Debian's `chromium` to run the browser tests (.ci/run does as root)")
    return path


@pytest.fixture(scope="module")
def predicted(tmp_path_factory) -> Path:
    """Two synthetic panoramas through ``u2rle predict --export html,glb`` (untrained checkpoints)."""
    from u2rle.cli import main
    from u2rle.data.synthetic import export

    root = tmp_path_factory.mktemp("viewer")
    ckpt = untrained_checkpoints(root, width=256)
    export(root / "synth", n=2, seed=0, width=512, image_format="jpg")
    out = root / "pred"
    rc = main(["predict", str(root / "synth" / "img"), "--initial", str(ckpt["initial"]), "--refine",
               str(ckpt["refine"]), "--out", str(out), "--export", "html,glb", "--workers", "0"])
    assert rc == 0
    return out


def _run_chromium(binary: str, url: str, tmp: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [binary, "--headless=new", "--no-sandbox",  # tests run as root in CI: no sandbox there
           "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--enable-logging=stderr", "--v=0", f"--user-data-dir={tmp / 'profile'}", "--no-first-run",
           "--no-default-browser-check", "--disable-extensions", "--hide-scrollbars",
           "--host-resolver-rules=MAP * ~NOTFOUND",  # belt and braces: no name resolves anyway
           f"--window-size={WINDOW[0]},{WINDOW[1]}", f"--virtual-time-budget={VIRTUAL_TIME_MS}", *args, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=CHROMIUM_TIMEOUT_S, check=False)


def _console(stderr: str) -> list[str]:
    """The page's console messages from Chromium's log, less the browser's own notes and the
    messages of its own pages (``source: chrome://...``, e.g. the new-tab page in a netns)."""
    lines = [ln for ln in stderr.splitlines() if ":CONSOLE" in ln and not re.search(r"source: chrome://", ln)]
    return [ln for ln in lines if not any(p.search(ln) for p in BROWSER_NOTES)]


def _body(dom: str) -> dict[str, str]:
    tag = re.search(r"<body([^>]*)>", dom)
    assert tag, dom[:500]
    return dict(re.findall(r'([\w-]+)="([^"]*)"', tag.group(1)))


def _glb_in_page(text: str) -> bytes:
    m = re.search(r'<script type="application/octet-stream" id="u2rle-glb">([^<]*)</script>', text)
    assert m, "no embedded GLB"
    return base64.b64decode(m.group(1).strip())


def test_formats():
    assert check_formats("glb, HTML,html") == ("glb", "html")
    assert set(PREDICT_FORMATS) == {"geojson", "glb", "obj", "html"}
    with pytest.raises(ValueError, match="unknown export format 'stl'.*geojson, glb, obj, html"):
        check_formats("html,stl")


def test_pages_are_self_contained(predicted):
    """Each page holds its room (the exporter's GLB), three.js and its pictures, and fetches nothing."""
    names = sorted(p.stem for p in predicted.glob("*.json"))
    assert len(names) == 2
    for name in names:
        text = (predicted / f"{name}.html").read_text()
        record = json.loads((predicted / f"{name}.json").read_text())
        csp = re.search(r'http-equiv="Content-Security-Policy" content="([^"]*)"', text)
        assert csp and html.unescape(csp.group(1)) == PAGE_CSP and PAGE_CSP.startswith("default-src 'none';")
        # no attribute points anywhere but inline data
        assert not re.search(r'\b(?:src|href)="(?!data:)', text)
        assert _glb_in_page(text) == (predicted / f"{name}.glb").read_bytes()
        imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', text, re.S).group(1))["imports"]
        assert set(imports) == set(THREE_FILES)
        assert all(u.startswith("data:text/javascript;base64,") for u in imports.values())
        for src in map(lambda u: base64.b64decode(u.split(",", 1)[1]).decode(), imports.values()):
            assert not re.search(r"""\b(?:from|import)\s*["']\.{1,2}/""", src)  # relative imports rewritten
        fp = record["floor_plan"]
        assert text.count("<tr><td>") == len(fp["walls"])  # one table row per wall
        assert f"{fp['area_m2']:.2f} m²" in text
        if "area_interval_m2" in fp:  # the uncertainty of the floor plan, when the prediction has it
            lo, hi = fp["area_interval_m2"]
            assert f"68 % interval {lo:.2f}–{hi:.2f} m²" in text
        assert 'src="data:image/jpeg;base64,' in text  # the overlay
    index = (predicted / "index.html").read_text()
    assert all(f'href="{n}.html"' in index for n in names)


def test_page_degrades_without_uncertainty_or_room():
    """A bare floor plan (no ± fields, no ceiling, so no 3D room) still gives a page."""
    record = {"width": 8, "camera_height_m": 1.6, "floor_lat": [-0.5] * 8, "ceil_lat": [None] * 8,
              "floor_plan": {"vertices_m": [[-1, -1], [1, -1], [1, 1], [-1, 1]], "area_m2": 4.0, "n_corners": 4,
                             "walls": [{"length_m": 2.0, "kind": "wall"}] * 4, "ceiling_height_m": None}}
    text = room_page(record, "bare", glb=None, picture_jpeg=b"\xff\xd8\xff", no_room_reason="no ceiling height")
    assert 'data-viewer="no-room"' in text and "No 3D room for this panorama: no ceiling height" in text
    assert "importmap" not in text and "±" not in text
    assert "2.00 m" in text and "4.00 m²" in text and "not estimated" in text
    assert "<polyline" in text  # the floor boundary drawn over the panorama


def test_page_renders_in_chromium(predicted, chromium, tmp_path):
    """The page loads from file:// with a clean console, draws the room, and its 3D view is not blank."""
    from PIL import Image

    page = sorted(predicted.glob("synthetic-*.html"))[0]
    dump = _run_chromium(chromium, page.as_uri(), tmp_path, "--dump-dom")
    assert dump.returncode == 0, dump.stderr[-2000:]
    body = _body(dump.stdout)
    assert body.get("data-viewer") == "rendered", (body, _console(dump.stderr))
    assert int(body["data-viewer-triangles"]) > 1000
    assert _console(dump.stderr) == []
    shot_path = tmp_path / "page.png"
    shot = _run_chromium(chromium, page.as_uri(), tmp_path, f"--screenshot={shot_path}")
    assert shot.returncode == 0 and shot_path.is_file(), shot.stderr[-2000:]
    assert _console(shot.stderr) == []
    x, y, w, h = map(int, body["data-viewer-rect"].split(","))
    img = np.asarray(Image.open(shot_path).convert("RGB"), dtype=np.float64)
    canvas = img[y : y + h, x : x + w]
    assert canvas.shape[0] > 100 and canvas.shape[1] > 100
    background = np.array([0xEE, 0xF0, 0xF2], dtype=np.float64)
    drawn = np.abs(canvas - background).sum(-1) > 24
    assert drawn.mean() > 0.1, f"only {drawn.mean():.1%} of the 3D view differs from the background"
    assert canvas[drawn].std(0).mean() > 10  # a texture, not a flat fill
    keep = os.environ.get("U2RLE_VIEWER_SCREENSHOT")  # to look at it: U2RLE_VIEWER_SCREENSHOT=path.png
    if keep:
        shutil.copy(shot_path, keep)


def test_index_opens_in_chromium(predicted, chromium, tmp_path):
    dump = _run_chromium(chromium, (predicted / "index.html").as_uri(), tmp_path, "--dump-dom")
    assert dump.returncode == 0, dump.stderr[-2000:]
    assert "<h1>2 rooms</h1>" in dump.stdout
    assert len(re.findall(r'<img src="data:image/jpeg', dump.stdout)) == 2
    assert _console(dump.stderr) == []
