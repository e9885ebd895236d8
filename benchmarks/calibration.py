"""The floor-boundary sigma's calibration on validation rooms: coverage, scale, figure and docs page.

    python benchmarks/calibration.py --initial runs/cal/initial/best.pt \\
        [--refine runs/cal/refine/best.pt --policy TRIAL/result.json] \\
        [--real "zind:ZIND,selection=all,require_flat_ceiling=false,val_fraction=0.15,test_fraction=0.35,\\
split_seed=2"] \\
        [--synthetic "synthetic:n=240,seed=0"] --out runs/cal/calibration.json

For each set of rooms it predicts with the checkpoint(s), then measures with
:func:`u2rle.calibration.calibrate` the share of columns whose true floor boundary lies
within 1 and 2 sigma (nominal 68.3 / 95.4 %), the scale on sigma that makes the 1-sigma
interval cover 68.3 %, the size profiles, and the coverage of the propagated wall-distance
and area intervals. Rooms:

- *real*: the ZInD sample's ``train`` and ``val`` panoramas of the by-room split above (the
  split of ``docs/floorplan.md``'s fine-tuning recipe; its ``test`` rooms stay held out);
  real rooms a synthetic-trained model has never seen;
- *synthetic*: the synthetic set's ``val`` split (the model's own validation rooms).

``--out`` is a calibration file (``{"policy", "calibration", "by_rooms"}``) that
``u2rle predict --calibration`` reads; its ``calibration`` is the real rooms' one (the model
is meant for real rooms). Also writes ``docs/figures/calibration.png`` (observed against
nominal coverage, raw and recalibrated, per set of rooms) and the tables of
``docs/calibration.md`` (its hand-written notes are kept).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import zind_sample  # noqa: E402

from u2rle.calibration import calibrate, coverage_curve, merged_floor  # noqa: E402
from u2rle.evaluate import cached_predictions  # noqa: E402
from u2rle.predict import load_policy  # noqa: E402
from u2rle.predictions import PredictionSet  # noqa: E402

ZIND = str(zind_sample())
REAL = (f"zind:{ZIND},selection=all,require_flat_ceiling=false,val_fraction=0.15,test_fraction=0.35,"
        "split_seed=2")
SYNTHETIC = "synthetic:n=240,seed=0"
MAX_LISTED = 20  # the docs list the panoramas of a set this small by name
KS = np.linspace(0.0, 3.0, 31)  # half-widths of the coverage curve, in sigmas
NOTES = re.compile(r"<!-- notes:start.*?<!-- notes:end -->", re.S)
NOTES_PLACEHOLDER = ("<!-- notes:start (hand-written; kept when this page is regenerated) -->\n"
                     "## Reading the numbers\n\n(to be written after reading the tables)\n<!-- notes:end -->")


def concat(sets: list[PredictionSet]) -> PredictionSet:
    """One prediction set of several (same width)."""
    if len(sets) == 1:
        return sets[0]
    first = sets[0]
    cols = ["camera_height_m", "ceiling_height_m", "gt_floor_lat", "gt_ceil_lat", "gt_depth_m", "valid",
            "init_floor_lat", "init_sigma_lat", "init_ceil_lat", "init_depth_m", "ref_floor_lat", "ref_ceil_lat",
            "ref_depth_m"]
    kw = {c: (None if getattr(first, c) is None else np.concatenate([getattr(s, c) for s in sets])) for c in cols}
    return PredictionSet(names=np.concatenate([s.names for s in sets]), width=first.width,
                         gt_polygons=[p for s in sets for p in s.gt_polygons], meta=dict(first.meta), **kw)


def errors(pset: PredictionSet, policy) -> tuple[np.ndarray, np.ndarray]:
    err = merged_floor(pset, policy) - pset.gt_floor_lat
    ok = pset.valid & np.isfinite(err) & np.isfinite(pset.init_sigma_lat)
    return err[ok], pset.init_sigma_lat[ok]


def pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def table(results: dict[str, dict]) -> list[str]:
    lines = ["| Rooms | panos | columns | within 1σ raw (%) | within 2σ raw (%) | scale on σ | within 1σ "
             "recal. (%) | within 2σ recal. (%) | walls (n) | walls within 1σ / 2σ recal. (%) | "
             "rooms' area within 1σ / 2σ recal. (%) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for label, r in results.items():
        c = r["calibration"]
        wc = c["walls"].get("calibrated", {})
        ac = c["area"].get("calibrated", {})
        lines.append(f"| {label} | {c['n_panos']} | {c['n_columns']} | {pct(c['coverage_raw']['68'])} | "
                     f"{pct(c['coverage_raw']['95'])} | {c['scale']:.2f} | {pct(c['coverage_calibrated']['68'])} | "
                     f"{pct(c['coverage_calibrated']['95'])} | {c['walls'].get('n', 0)} | "
                     f"{pct(wc.get('68'))} / {pct(wc.get('95'))} | {pct(ac.get('68'))} / {pct(ac.get('95'))} |")
    lines += ["", "Size profiles (median predicted floor depth below / above "
              f"{next(iter(results.values()))['calibration']['profile_edge_m']} m):", "",
              "| Rooms | profile | panos | within 1σ raw (%) | within 2σ raw (%) | own scale | used |",
              "|---|---|---:|---:|---:|---:|---|"]
    for label, r in results.items():
        for name, p in r["calibration"]["profiles"].items():
            lines.append(f"| {label} | {name} | {p['n_panos']} | {pct(p['coverage_raw']['68'])} | "
                         f"{pct(p['coverage_raw']['95'])} | {p['scale']:.2f} | {'yes' if p['used'] else 'no'} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--initial", type=Path, required=True)
    ap.add_argument("--refine", type=Path)
    ap.add_argument("--policy", type=Path, help="merge policy JSON (with --refine; default: the paper's)")
    ap.add_argument("--real", default=REAL, help="real rooms (their train and val splits are used)")
    ap.add_argument("--synthetic", default=SYNTHETIC, help="synthetic rooms (their val split); '' to skip")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "cal" / "calibration.json")
    ap.add_argument("--figure", type=Path, default=ROOT / "docs" / "figures" / "calibration.png")
    ap.add_argument("--docs", type=Path, default=ROOT / "docs" / "calibration.md")
    ap.add_argument("--cache", type=Path, default=None, help="prediction cache folder (default: a temporary one)")
    args = ap.parse_args(argv)

    policy = load_policy(args.policy) if args.refine else None
    cache = args.cache or Path(tempfile.mkdtemp(prefix="u2rle-cal-"))
    sets = {"real (ZInD sample, train + val rooms)": (args.real, ("train", "val"))}
    if args.synthetic:
        sets["synthetic (val rooms)"] = (args.synthetic, ("val",))
    results, curves = {}, {}
    for label, (spec, splits) in sets.items():
        pset = concat([cached_predictions(args.initial, args.refine, spec, split, cache) for split in splits])
        rooms = f"{spec}, split={'+'.join(splits)}: {label}"
        cal = calibrate(pset, policy, rooms=rooms)
        results[label] = {"calibration": cal.to_dict(), "names": [str(n) for n in pset.names]}
        e, s = errors(pset, policy)
        curves[f"{label}, raw"] = coverage_curve(e, s, KS)
        curves[f"{label}, x{cal.scale:.2f}"] = coverage_curve(e, cal.scale * s, KS)
        print(f"{label}: {len(pset)} panos, within 1/2 sigma {cal.coverage_raw} raw, scale {cal.scale:.3f} -> "
              f"{cal.coverage_calibrated}; walls {cal.walls}; area {cal.area}")
    from u2rle.plots import plot_calibration

    plot_calibration(curves, args.figure,
                     title=f"floor-boundary sigma on validation rooms ({args.initial.parent.name})")
    real = next(iter(results.values()))["calibration"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"policy": policy.to_dict() if policy else {"mode": "initial"},
                                    "calibration": real, "by_rooms": results}, indent=1))
    cmd = " ".join(["python benchmarks/calibration.py", *(argv if argv is not None else sys.argv[1:])])
    lines = ["# Calibration of the floor boundary's sigma", "",
             f"Regenerate with `{cmd}` (minutes on 2 CPU cores). Method: `u2rle/calibration.py`; "
             "propagation to the walls and the area: `u2rle/uncertainty.py`. The model: "
             f"`{args.initial}`" + (f" + `{args.refine}`" if args.refine else " (initial stage alone)") + ".",
             "", "![calibration](figures/calibration.png)", "",
             NOTES_PLACEHOLDER, "", "## Coverage on validation rooms", ""]
    lines += table(results)
    lines += ["", "Panoramas: " + "; ".join(f"{k}: {', '.join(v['names'])}" if len(v["names"]) <= MAX_LISTED
                                          else f"{k}: {len(v['names'])} panoramas" for k, v in results.items()), ""]
    text = "\n".join(lines)
    if args.docs.is_file():
        old = NOTES.search(args.docs.read_text())
        if old:
            text = text.replace(NOTES_PLACEHOLDER, old.group(0))
    args.docs.write_text(text)
    print(f"wrote {args.out}, {args.figure}, {args.docs}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
