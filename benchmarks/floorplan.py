"""How well the floor plan keeps the per-column layout: IoU, corner counts and areas on the ZInD sample.

    python benchmarks/floorplan.py                                   # exact inputs -> docs/floorplan.md
    python benchmarks/floorplan.py --model "synthetic=runs/initial/best.pt" \\
        --model "fine-tuned=runs/ft/initial/best.pt:test"             # and a model's outputs

Inputs per pano (every usable pano of the sample: inside its room, any selection, flat or
not, ``layout_visible``):

- *exact*: the per-column floor boundary ray-cast from the annotated visible layout and the
  corner target ``0.96 ** distance`` of its visible corners (what a perfect model would
  give), at 1024 and 256 columns; also without the corner head, and with ``--manhattan``;
- *exact + noise*: the same with model-like errors (:func:`noisy_rows`: smooth boundary noise
  of 1 or 2 px std, a weakened, noisy corner target, and the noise's std as ``sigma``);
- *model* (``--model LABEL=CKPT[:SPLIT]``, SPLIT ``all`` or ``test`` of the by-room split of
  ``benchmarks/accuracy.py``): the initial stage's floor boundary, ceiling boundary and
  corner head on the panorama, at the checkpoint's width, with the true camera height.

Scores: 2D IoU with the annotated visible layout of the per-column polygon ("raw") and of
the floor plan ("plan"), their difference in points and the plan's IoU with the raw
polygon; the plan's corner count against the annotation (its vertices, and its vertices at
5 cm detail: Douglas–Peucker with a 5 cm tolerance, which drops the annotators' sub-column
door-frame returns); the area error against the annotation; the ceiling height error.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import ZIND_SPLIT, zind_sample  # noqa: E402

from u2rle import geometry  # noqa: E402
from u2rle.data.zind import open_zind  # noqa: E402
from u2rle.floorplan import METHOD_DP, floor_plan  # noqa: E402
from u2rle.metrics import iou_2d  # noqa: E402

DETAIL_M = 0.05  # annotation detail for the corner count (Douglas-Peucker tolerance)
BINS = ("<=-3", "-2", "-1", "0", "+1", "+2", ">=+3")
NOTES = re.compile(r"<!-- notes:start.*?<!-- notes:end -->", re.S)


def _bin(d: int) -> str:
    return "<=-3" if d <= -3 else ">=+3" if d >= 3 else f"{d:+d}" if d else "0"


def annotated_corners(gt: np.ndarray) -> tuple[int, int]:
    """(vertices of the visible layout, vertices at ``DETAIL_M`` detail)."""
    simple = shapely.Polygon(gt).simplify(DETAIL_M, preserve_topology=True)
    return len(gt), len(simple.exterior.coords) - 1


def score(name: str, floor: np.ndarray, ceil: np.ndarray, corner: np.ndarray | None, cam_h: float,
          gt: np.ndarray, gt_ceil: float, raw: np.ndarray, manhattan: bool = False,
          sigma: np.ndarray | None = None, **options: Any) -> dict[str, Any]:
    t0 = time.perf_counter()
    plan = floor_plan(floor, cam_h, corner=corner, ceil_lat=ceil, sigma=sigma, manhattan=manhattan, **options)
    ms = 1000 * (time.perf_counter() - t0)
    k_raw, k_detail = annotated_corners(gt)
    a_gt = abs(geometry.polygon_area(gt))
    return {
        "pano": name,
        "iou_raw": 100 * iou_2d(raw, gt),
        "iou_plan": 100 * iou_2d(plan.vertices_m, gt),
        "iou_plan_raw": 100 * plan.iou_to_columns,
        "corners": plan.n_corners,
        "corners_annotated": k_raw,
        "corners_annotated_5cm": k_detail,
        "area_gt": a_gt,
        "area_err_plan": abs(plan.area_m2 - a_gt),
        "area_err_raw": abs(abs(geometry.polygon_area(raw)) - a_gt),
        "ceiling_err": abs(plan.ceiling_height_m - gt_ceil),
        "snapped": int(sum(plan.edge_manhattan)),
        "walls": plan.n_corners,
        "fallback": plan.method == METHOD_DP,
        "ms": ms,
    }


def exact_rows(samples, width: int, corners: bool = True, manhattan: bool = False) -> list[dict[str, Any]]:
    rows = []
    for s in samples:
        floor, ceil, _ = s.columns(width)
        corner = geometry.corner_target(s.corner_columns(width), width) if corners else None
        gt = geometry.visibility_polygon(s.polygon_m, s.occluders_m)
        raw = geometry.boundary_to_polygon(floor, s.camera_height_m)
        rows.append(score(s.name, floor, ceil, corner, s.camera_height_m, gt, s.ceiling_height_m, raw, manhattan))
    return rows


def smooth_noise(rng: np.random.Generator, width: int, length: int) -> np.ndarray:
    """``(width,)`` wrap-around Gaussian-smoothed white noise (correlation ``length`` columns), unit std."""
    x = rng.normal(size=width)
    k = np.exp(-0.5 * (np.arange(-3 * length, 3 * length + 1) / length) ** 2)
    y = np.convolve(np.concatenate([x[-3 * length:], x, x[:3 * length]]), k / k.sum(), "valid")
    return y / y.std()


def noisy_rows(samples, width: int, noise_px: float, seed: int = 0) -> list[dict[str, Any]]:
    """Exact inputs with model-like errors: the floor boundary off by smooth noise of ``noise_px``
    pixels (std; correlated over W/128 columns), the corner target scaled down by U(0.6, 1) and
    noised, and ``sigma`` = the noise's std (a calibrated uncertainty)."""
    rng = np.random.default_rng(seed)
    px = np.pi / (width / 2)
    rows = []
    for s in samples:
        floor, ceil, _ = s.columns(width)
        noisy = np.minimum(floor + noise_px * px * smooth_noise(rng, width, max(2, width // 128)), -1e-3)
        corner = geometry.corner_target(s.corner_columns(width), width)
        corner = np.clip(corner * rng.uniform(0.6, 1.0) + 0.08 * smooth_noise(rng, width, 2), 0.0, 1.0)
        gt = geometry.visibility_polygon(s.polygon_m, s.occluders_m)
        raw = geometry.boundary_to_polygon(noisy, s.camera_height_m)
        rows.append(score(s.name, noisy, ceil, corner, s.camera_height_m, gt, s.ceiling_height_m, raw,
                          sigma=np.full(width, noise_px * px)))
    return rows


def model_rows(samples, ckpt: Path, **options: Any) -> tuple[list[dict[str, Any]], int]:
    from u2rle.predict import Predictor

    predictor = Predictor(ckpt)
    rows = []
    for s in samples:
        image = s.load_image(predictor.width)
        pred = predictor.predict_image(image, s.camera_height_m)
        gt = geometry.visibility_polygon(s.polygon_m, s.occluders_m)
        rows.append(score(s.name, pred.floor_lat, pred.ceil_lat, pred.corner, s.camera_height_m, gt,
                          s.ceiling_height_m, pred.polygon_m, sigma=pred.sigma, **options))
    return rows, predictor.width


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    r = {k: np.array([row[k] for row in rows], dtype=np.float64) for k in rows[0] if k != "pano"}
    diff = r["iou_plan"] - r["iou_raw"]
    d5 = (r["corners"] - r["corners_annotated_5cm"]).astype(int)
    d0 = (r["corners"] - r["corners_annotated"]).astype(int)
    return {
        "n": len(rows),
        "iou_raw": float(r["iou_raw"].mean()),
        "iou_plan": float(r["iou_plan"].mean()),
        "iou_diff": float(diff.mean()),
        "iou_diff_worst": float(diff.min()),
        "iou_plan_raw": float(r["iou_plan_raw"].mean()),
        "corners_mean": float(r["corners"].mean()),
        "annotated_mean": float(r["corners_annotated"].mean()),
        "annotated_5cm_mean": float(r["corners_annotated_5cm"].mean()),
        "within1_5cm": float(np.mean(np.abs(d5) <= 1)),
        "within1_raw": float(np.mean(np.abs(d0) <= 1)),
        "dist_5cm": dict(Counter(_bin(int(d)) for d in d5)),
        "dist_raw": dict(Counter(_bin(int(d)) for d in d0)),
        "area_err_plan": float(r["area_err_plan"].mean()),
        "area_err_plan_pct": float(np.mean(100 * r["area_err_plan"] / r["area_gt"])),
        "area_err_raw": float(r["area_err_raw"].mean()),
        "area_err_raw_pct": float(np.mean(100 * r["area_err_raw"] / r["area_gt"])),
        "ceiling_err_cm": float(100 * np.nanmean(r["ceiling_err"])),
        "snapped": int(r["snapped"].sum()),
        "walls": int(r["walls"].sum()),
        "fallbacks": int(r["fallback"].sum()),
        "ms": float(r["ms"].mean()),
    }


def _f(v: float, d: int = 2) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{d}f}"


def summary_table(conditions: dict[str, dict[str, Any]]) -> str:
    lines = ["| Inputs | panos | 2D IoU raw (%) | 2D IoU plan (%) | plan − raw (points) | worst room | "
             "IoU plan vs raw (%) | corners (annotated, at 5 cm) | within ±1 of 5 cm annotation | "
             "area err plan (m², %) | area err raw (m², %) | ceiling err (cm) | ms / plan |",
             "|---|---:|---:|---:|---:|---:|---:|---|---:|---|---|---:|---:|"]
    for name, s in conditions.items():
        lines.append(
            f"| {name} | {s['n']} | {_f(s['iou_raw'])} | {_f(s['iou_plan'])} | {s['iou_diff']:+.2f} | "
            f"{s['iou_diff_worst']:+.2f} | {_f(s['iou_plan_raw'])} | {_f(s['corners_mean'], 1)} "
            f"({_f(s['annotated_mean'], 1)}, {_f(s['annotated_5cm_mean'], 1)}) | {100 * s['within1_5cm']:.0f} % | "
            f"{_f(s['area_err_plan'], 3)}, {_f(s['area_err_plan_pct'], 1)} | "
            f"{_f(s['area_err_raw'], 3)}, {_f(s['area_err_raw_pct'], 1)} | {_f(s['ceiling_err_cm'], 1)} | "
            f"{_f(s['ms'], 0)} |")
    return "\n".join(lines)


def distribution_table(conditions: dict[str, dict[str, Any]]) -> str:
    lines = ["| Inputs | against | " + " | ".join(BINS) + " | within ±1 |", "|---|---|" + "---:|" * (len(BINS) + 1)]
    for name, s in conditions.items():
        for key, label, within in (("dist_5cm", "5 cm detail", "within1_5cm"), ("dist_raw", "all vertices",
                                                                                  "within1_raw")):
            cells = [str(s[key].get(b, 0)) for b in BINS]
            lines.append(f"| {name} | {label} | " + " | ".join(cells) + f" | {100 * s[within]:.0f} % |")
    return "\n".join(lines)


def pano_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| Pano | IoU raw | IoU plan | plan − raw | corners | annotated (5 cm) | area GT (m²) | "
             "area err plan (m²) |", "|---|---:|---:|---:|---:|---|---:|---:|"]
    for r in rows:
        short = r["pano"].replace("000_floor_01_", "").replace("complete_room_", "cr").replace(
            "partial_room_", "pr").replace("pano_", "p")
        lines.append(f"| {short} | {r['iou_raw']:.2f} | {r['iou_plan']:.2f} | {r['iou_plan'] - r['iou_raw']:+.2f} | "
                     f"{r['corners']} | {r['corners_annotated']} ({r['corners_annotated_5cm']}) | "
                     f"{r['area_gt']:.2f} | {r['area_err_plan']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--zind", type=Path, default=zind_sample())
    ap.add_argument("--model", action="append", default=[], metavar="LABEL=CKPT[:SPLIT]",
                    help="an initial-stage checkpoint to score (SPLIT: all (default) or test)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "floorplan.md")
    ap.add_argument("--json", type=Path, help="also write every number here")
    args = ap.parse_args(argv)

    every = open_zind(args.zind, **ZIND_SPLIT)
    conditions: dict[str, dict[str, Any]] = {}
    per_pano: dict[str, list[dict[str, Any]]] = {}
    for width in (1024, 256):
        name = f"exact, {width} columns"
        per_pano[name] = exact_rows(every, width)
        conditions[name] = summary(per_pano[name])
    name = "exact, 1024 columns, no corner head"
    per_pano[name] = exact_rows(every, 1024, corners=False)
    conditions[name] = summary(per_pano[name])
    name = "exact, 1024 columns, --manhattan"
    per_pano[name] = exact_rows(every, 1024, manhattan=True)
    conditions[name] = summary(per_pano[name])
    for width in (1024, 256):
        for noise in (1.0, 2.0):
            name = f"exact + {noise:g} px noise, {width} columns"
            per_pano[name] = noisy_rows(every, width, noise)
            conditions[name] = summary(per_pano[name])
    for spec in args.model:
        label, _, rest = spec.partition("=")
        ckpt, _, split = rest.partition(":")
        split = split or "all"
        samples = every if split == "all" else open_zind(args.zind, split=split, **ZIND_SPLIT)
        rows, width = model_rows(samples, Path(ckpt))
        name = f"model: {label} ({width} columns, {split} panos)"
        per_pano[name] = rows
        conditions[name] = summary(rows)
        print(f"{name}: {conditions[name]['iou_plan']:.2f} % plan IoU", file=sys.stderr)

    man = conditions["exact, 1024 columns, --manhattan"]
    models = [n for n in conditions if n.startswith("model:")]
    body = [
        "# Floor plans: how much of the per-column layout they keep",
        "",
        "Regenerate with `python benchmarks/floorplan.py` (exact inputs, seconds)"
        + (" and the `--model` options below" if models else "") + ". Method: `u2rle/floorplan.py` (corner-head "
        "peaks and depth steps as breaks, a weighted line per wall, split and merge with a tolerance of 1 px and "
        "2 % of depth, widened to 2.5 sigma (at most 4 px) where the initial stage's sigma is given, corners "
        "where neighbouring wall lines meet, radial edges at occlusions; no right-angle "
        "assumption).",
        "",
        f"Data: the ZInD sample, every pano taken inside its room ({len(every)} panos: `selection=all`, non-flat "
        "ceilings kept), scored against the annotated visible layout (`layout_visible`). *Raw* is the "
        "per-column polygon (one vertex per column, as `polygon_m` in `u2rle predict`'s JSON), *plan* the "
        "floor plan (`floor_plan` in the JSON). Corners: the plan's vertices against the annotation's, all of "
        f"them and at {100 * DETAIL_M:.0f} cm detail (Douglas–Peucker, {100 * DETAIL_M:.0f} cm: ZInD's visible "
        "layouts carry door-frame returns of 1–10 cm and pairs of vertices a fraction of a column apart, which no "
        "per-column boundary can show). Area errors against the annotated area; IoU in %.",
        "",
        "<!-- notes:start (hand-written; kept when this page is regenerated) -->",
        "<!-- notes:end -->",
        "",
        "## Summary",
        "",
        summary_table(conditions),
        "",
        f"`--manhattan` snapped {man['snapped']} of {man['walls']} walls on the exact inputs (the others are more "
        "than 7.5° from the room's axes, or occlusion edges). Fallbacks to Douglas–Peucker (the plan was not a "
        f"simple polygon around the camera): {sum(c['fallbacks'] for c in conditions.values())} in all rows.",
        "",
        "## Corner count: plan minus annotation, number of panos",
        "",
        distribution_table(conditions),
        "",
        "## Per pano (exact inputs, 1024 columns)",
        "",
        pano_table(per_pano["exact, 1024 columns"]),
        "",
    ]
    for name in models:
        body += [f"## Per pano ({name})", "", pano_table(per_pano[name]), ""]
    text = "\n".join(body)
    if args.out.is_file():
        old = NOTES.search(args.out.read_text())
        if old:
            text = NOTES.sub(lambda _: old.group(0), text, count=1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    if args.json:
        args.json.write_text(json.dumps({"summary": conditions, "panos": per_pano}, indent=1))
    print(summary_table(conditions))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
