"""The picture of an exported room for the README: floor plan from above, textured GLB in 3D.

    python benchmarks/export_room.py                       # synthetic room -> docs/figures/export_room.png
    python benchmarks/export_room.py --image PANO.jpg --initial runs/initial/best.pt [--refine ...]

Default: an angled-wall synthetic room (``u2rle.data.synthetic``, seed 0) whose floor plan is
made from its exact per-column boundary and corner target (the inputs a perfect model would
give), so the picture shows the floor plan and the export, not a model's accuracy. With
``--image`` and checkpoints it shows a prediction instead (``u2rle predict``'s floor plan).

The room is exported with :func:`u2rle.export.write_exports`, the GLB is read back with
trimesh, and its faces are drawn by matplotlib (each face in the texture colour at its
UV centre; the ceiling left out so the walls can be seen). Also written beside the figure
when ``--keep DIR`` is given: the GeoJSON, GLB and OBJ files.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from u2rle import geometry  # noqa: E402
from u2rle.export import gltf_to_plan, write_exports  # noqa: E402
from u2rle.floorplan import FloorPlan, floor_plan  # noqa: E402

WIDTH = 1024
VIEW = (35.0, -60.0)  # matplotlib's elevation and azimuth of the 3D view, degrees
FIGURE_ANGLE_DEG = 1.0  # finer faces than the default export: one colour per face in the picture


def synthetic_room(seed: int) -> tuple[np.ndarray, FloorPlan, np.ndarray, str]:
    """A non-Manhattan synthetic room: (panorama, floor plan from its exact columns, per-column polygon, title)."""
    from u2rle.data.synthetic import open_synthetic

    ds = open_synthetic(n=8, seed=seed, room_types="non_manhattan", furniture=True)
    s = ds[0]
    image = s.load_image(WIDTH)
    floor, ceil, _ = s.columns(WIDTH)
    corner = geometry.corner_target(s.corner_columns(WIDTH), WIDTH)
    plan = floor_plan(floor, s.camera_height_m, corner=corner, ceil_lat=ceil)
    raw = geometry.boundary_to_polygon(floor, s.camera_height_m)
    return image, plan, raw, f"synthetic room {s.name} (exact boundary and corner target)"


def predicted_room(image_path: Path, initial: Path, refine: Path | None, camera_height: float):
    from u2rle.data.sample import read_panorama
    from u2rle.predict import Predictor

    image = read_panorama(image_path)
    pred = Predictor(initial, refine).predict_image(image, camera_height)
    return image, pred.plan(), pred.polygon_m, f"{image_path.name} (prediction)"


def render(plan: FloorPlan, raw: np.ndarray, glb: Path, out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import trimesh
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    scene = trimesh.load(glb)
    fig = plt.figure(figsize=(13, 6), dpi=110)
    ax = fig.add_subplot(1, 2, 1)
    q = np.vstack([raw, raw[:1]])
    ax.plot(q[:, 0], q[:, 1], ".", color="0.6", ms=1.5, label=f"per-column polygon ({len(raw)} points)")
    v = np.vstack([plan.vertices_m, plan.vertices_m[:1]])
    ax.fill(v[:, 0], v[:, 1], color="tab:blue", alpha=0.12)
    ax.plot(v[:, 0], v[:, 1], "-o", color="tab:blue", ms=4, lw=1.6,
            label=f"floor plan: {plan.n_corners} corners, {plan.area_m2:.1f} m², perimeter {plan.perimeter_m:.1f} m")
    for i, length in enumerate(plan.edge_lengths_m):
        a, b = plan.vertices_m[i], plan.vertices_m[(i + 1) % plan.n_corners]
        if length > 0.4:
            mid = 0.5 * (a + b)
            ax.annotate(f"{length:.2f} m", mid, fontsize=7, ha="center", va="center", color="tab:blue",
                        bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8})
    ax.plot([0], [0], "k^", ms=6, label=f"camera ({plan.camera_height_m:.2f} m high)")
    ax.set_aspect("equal")
    ax.grid(True, lw=0.4, alpha=0.5)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"floor plan (ceiling {plan.ceiling_height_m:.2f} m)", fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), fontsize=7, ncol=2, frameon=False)

    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    elev, azim = math.radians(VIEW[0]), math.radians(VIEW[1])
    towards_viewer = np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)])
    for part in ("floor", "walls"):
        mesh = scene.geometry[part]
        # a cut-away: only the faces turned towards the viewer (the far walls' insides, the floor)
        front = gltf_to_plan(mesh.face_normals) @ towards_viewer > 0
        mesh = mesh.submesh([np.flatnonzero(front)], append=True)
        tex = np.asarray(mesh.visual.material.baseColorTexture.convert("RGB"))
        h, w = tex.shape[:2]
        uv = mesh.visual.uv[mesh.faces].mean(1)
        col = np.clip((uv[:, 0] % 1.0) * w, 0, w - 1).astype(int)
        row = np.clip((1.0 - uv[:, 1]) * h, 0, h - 1).astype(int)
        colours = tex[row, col] / 255.0
        tri = gltf_to_plan(mesh.vertices)[mesh.faces]  # (F, 3, 3) in the floor frame, z up
        ax3.add_collection3d(Poly3DCollection(tri, facecolors=colours, edgecolors=colours, linewidths=0.3))
    lo, hi = plan.vertices_m.min(0), plan.vertices_m.max(0)
    span = float(max(hi - lo))
    mid = 0.5 * (lo + hi)
    ax3.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
    ax3.set_ylim(mid[1] - span / 2, mid[1] + span / 2)
    ax3.set_zlim(0, span)
    ax3.view_init(elev=VIEW[0], azim=VIEW[1])
    ax3.set_axis_off()
    ax3.set_title("the exported GLB read back with trimesh (cut away: ceiling and near walls hidden)", fontsize=10)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "export_room.png")
    ap.add_argument("--seed", type=int, default=0, help="synthetic dataset seed")
    ap.add_argument("--image", type=Path, help="a panorama to predict instead of the synthetic room")
    ap.add_argument("--initial", type=Path)
    ap.add_argument("--refine", type=Path)
    ap.add_argument("--camera-height", type=float, default=1.6)
    ap.add_argument("--keep", type=Path, help="also keep the exported files in this folder")
    args = ap.parse_args(argv)
    if args.image is not None:
        if args.initial is None:
            ap.error("--image needs --initial (and optionally --refine)")
        image, plan, raw, title = predicted_room(args.image, args.initial, args.refine, args.camera_height)
    else:
        image, plan, raw, title = synthetic_room(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        files = write_exports(plan, image, folder, "room", ("geojson", "glb", "obj"),
                              camera_height_assumed=args.image is not None, max_angle_deg=FIGURE_ANGLE_DEG)
        render(plan, raw, files["glb"][0], args.out, title)
    print(f"wrote {args.out}" + (f" and the exports in {args.keep}" if args.keep else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
