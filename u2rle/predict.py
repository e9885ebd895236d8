"""Layout of your own panoramas: floor polygon and area in metres.

    u2rle predict room1.jpg room2.png panos/ --initial runs/initial/best.pt \\
        --refine runs/refine/best.pt --out predictions/ [--camera-height 1.6] [--policy policy.json] \\
        [--calibration TRIAL/calibration.json] \\
        [--batch-size 4] [--precision auto|fp32|bf16] [--no-overlays]

For each image ``NAME`` it writes ``NAME.json`` (per-column boundaries, depth, sigma and
uncertainty, merged columns, floor polygon, area, heights, the merge policy),
``NAME_overlay.png`` (the input panorama at its own resolution, at least 1024 wide, with
the floor and ceiling boundaries, the floor's ± 1 sigma band, the floor plan's corners in
white; uncertain columns marked in red ticks under the horizon, merged columns in orange) and
``NAME_topdown.png`` (the floor polygon from above on a metre grid, walls labelled with
their length ± sigma, the area with its 68 % interval; with the ground truth when ``--gt``
gives a label). Each wall of the floor plan carries its distance and length with a ±
and the room its area interval (:mod:`u2rle.uncertainty`), from the initial stage's sigma
scaled by the model's validation calibration (:mod:`u2rle.calibration`) when it has one.
The JSON's ``"floor_plan"`` is the simplified floor plan of :mod:`u2rle.floorplan` (corners,
walls, area, perimeter, heights; ``--manhattan`` snaps the walls that are near right
angles); ``--export geojson,glb,obj`` also writes ``NAME.geojson``, ``NAME.glb`` and
``NAME.obj`` (+ ``NAME.mtl``, ``NAME_texture.jpeg``), see :mod:`u2rle.export`;
``--export html`` writes ``NAME.html``, a page that opens offline with the 3D room, the
floor plan with its ± and the overlay, and ``index.html`` (:mod:`u2rle.viewer`).
A single panorama has no scale: distances assume the camera height given (default 1.6 m).
Without ``--refine`` the initial stage alone is used. An image that cannot be read or is
not 2:1 is reported and skipped; the exit code is 1 when any image failed.

A folder is read in background threads (decode + resize) while the network runs, in
batches; the refinement stage runs only on the panoramas whose policy merges a column.
fp32 results do not depend on the batch (see :class:`Predictor`).
"""

from __future__ import annotations

import json
import logging
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely
import torch

from u2rle import geometry
from u2rle.bounded_image import read_panorama_bounded
from u2rle.calibration import Calibration
from u2rle.data.horizonnet import corners_to_layout, read_label_cor
from u2rle.data.sample import resize_panorama
from u2rle.export import write_exports
from u2rle.floorplan import FloorPlan, floor_plan
from u2rle.inference import forward_images
from u2rle.merge import MergePolicy, PolicySearchResult, uncertainty_m
from u2rle.metrics import MAX_DEPTH_M, estimate_ceiling_height_m, iou_2d
from u2rle.model.fuse import fold_batchnorm, fuse_pointwise, pointwise_fusion_available
from u2rle.runtime import resolve_device, resolve_precision
from u2rle.train import model_from_checkpoint
from u2rle.uncertainty import edge_lines
from u2rle.viewer import check_formats, file_formats, write_index, write_room_page

__all__ = ["Predictor", "LayoutPrediction", "load_policy", "predict_files", "collect_images", "iter_images",
           "write_outputs"]

log = logging.getLogger(__name__)

DEFAULT_CAMERA_HEIGHT_M = 1.6
SIMPLIFY_TOLERANCE_M = 0.05
TOPDOWN_LABEL_MIN_M = 0.3  # walls shorter than this get no length label on the top-down plot


def load_policy(path: str | Path | None) -> MergePolicy:
    """A merge policy from JSON: a policy dict, or a policy-search result; default the paper's."""
    if path is None:
        return MergePolicy()
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:  # a binary (e.g. pickled) file too
        raise ValueError(f"{path}: cannot read merge policy, expected JSON ({exc})") from exc
    try:
        if "policy" in data and isinstance(data["policy"], dict):
            return PolicySearchResult.from_dict(data).policy if "table" in data else MergePolicy.from_dict(
                data["policy"])
        return MergePolicy.from_dict(data)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: not a merge policy ({exc})") from exc


@dataclass
class LayoutPrediction:
    """One panorama's layout (all per-column arrays ``(W,)``)."""

    width: int
    camera_height_m: float
    floor_lat: np.ndarray
    ceil_lat: np.ndarray
    depth_m: np.ndarray
    depth_head_m: np.ndarray
    sigma: np.ndarray
    uncertainty_m: np.ndarray
    merged: np.ndarray
    polygon_m: np.ndarray
    polygon_simplified_m: np.ndarray
    area_m2: float
    ceiling_height_m: float
    policy: dict[str, Any]
    stages: list[str]
    corner: np.ndarray | None = None  # (W,) corner head, merged like the ceiling
    floor_plan: FloorPlan | None = None  # set by predict_files; made with the defaults otherwise
    calibration: Calibration | None = None  # scales sigma for the floor plan's ± (None: raw sigma)

    def plan(self, manhattan: bool = False) -> FloorPlan:
        """The simplified floor plan (:func:`u2rle.floorplan.floor_plan`) of this prediction."""
        if self.floor_plan is None or self.floor_plan.manhattan != manhattan:
            self.floor_plan = floor_plan(self.floor_lat, self.camera_height_m, corner=self.corner,
                                         ceil_lat=self.ceil_lat, sigma=self.sigma, manhattan=manhattan,
                                         calibration=self.calibration)
        return self.floor_plan

    def to_json(self) -> dict[str, Any]:
        def arr(a: np.ndarray, digits: int = 6) -> list:
            v = np.round(np.asarray(a, dtype=np.float64), digits)
            out = v.tolist()
            for i in np.flatnonzero(~np.isfinite(v)):  # JSON has no inf / nan
                out[i] = None
            return out

        return {
            "width": self.width,
            "camera_height_m": self.camera_height_m,
            "ceiling_height_m": None if not np.isfinite(self.ceiling_height_m) else round(self.ceiling_height_m, 4),
            "area_m2": round(self.area_m2, 4),
            "stages": self.stages,
            "policy": self.policy,
            "floor_lat": arr(self.floor_lat),
            "ceil_lat": arr(self.ceil_lat),
            "depth_m": arr(self.depth_m, 4),
            "depth_head_m": arr(self.depth_head_m, 4),
            "sigma": arr(self.sigma),
            "uncertainty_m": arr(self.uncertainty_m, 4),
            "merged": [bool(v) for v in self.merged],
            "polygon_m": np.round(np.asarray(self.polygon_m, dtype=np.float64), 4).tolist(),
            "polygon_simplified_m": np.round(np.asarray(self.polygon_simplified_m, dtype=np.float64), 4).tolist(),
            "corner": None if self.corner is None else arr(self.corner, 4),
            "floor_plan": (self.floor_plan or self.plan()).to_json(),
            "conventions": "latitudes in radians, positive up; column c at longitude ((c+0.5)/W-0.5)*2pi; "
                           "floor frame: column longitude theta looks along (x, y) = (-sin theta, cos theta), metres",
        }


class Predictor:
    """Both stages and a merge policy, ready to run on images.

    Args:
        initial: initial-stage checkpoint (``best.pt``).
        refine: refinement-stage checkpoint, or ``None`` for the initial stage alone.
        policy: the merge policy (default: the paper's thresholds 0.2 m / 5 m).
        width: input width (default: the width the initial stage was trained at).
        precision: ``fp32``, ``bf16``, ``fp16`` (CUDA) or ``auto`` (bf16 where the device
            runs it in hardware, see :func:`u2rle.runtime.bf16_support`).
        channels_last: NHWC tensors; ``None`` = on with bf16/fp16, off in fp32.
        always_refine: run the refinement stage even when the policy would merge no
            column of a panorama (by default that forward pass is skipped: same output).
        calibration: the sigma's validation calibration (:mod:`u2rle.calibration`) for the
            floor plan's ±; ``None``: the raw sigma.

    In bf16 / fp16 the BatchNorm layers are folded into their convolutions
    (:func:`u2rle.model.fuse.fold_batchnorm`), and in bf16 channels-last on the CPU each
    convolution then carries its ReLU and residual add as oneDNN post-ops
    (:func:`u2rle.model.fuse.fuse_pointwise`); fp32 runs the checkpoint's layers as trained.

    In fp32 a batch goes through the network one panorama at a time: oneDNN's batched
    kernels change the last bits of a result (~2e-7 rad here) and the JSON writes six
    digits, so this keeps a panorama's output independent of its batch. bf16/fp16 batches
    run as one tensor.
    """

    def __init__(self, initial: str | Path, refine: str | Path | None = None, policy: MergePolicy | None = None,
                 width: int | None = None, device: str = "auto", precision: str = "fp32",
                 channels_last: bool | None = False, always_refine: bool = False,
                 calibration: Calibration | None = None, fuse: bool = True) -> None:
        self.device = resolve_device(device)
        self.initial, ckpt = model_from_checkpoint(initial, self.device)
        if "sigma" not in self.initial.outputs:
            raise ValueError(f"{initial}: not an initial-stage checkpoint (no sigma head)")
        self.refine = None
        if refine is not None:
            self.refine, _ = model_from_checkpoint(refine, self.device)
        self.width = int(width or ckpt["config"].get("width", 1024))
        self.policy = policy or MergePolicy()
        self.precision = resolve_precision(precision, self.device)
        self.channels_last = (self.precision != "fp32") if channels_last is None else bool(channels_last)
        self.always_refine = always_refine
        self.calibration = calibration
        for m in (self.initial, self.refine):
            if m is None:
                continue
            if fuse:  # rounding-level changes only (u2rle.model.fuse); fuse=False: the reference arithmetic
                fold_batchnorm(m.eval())
                dtype = {"bf16": torch.bfloat16, "fp32": torch.float32}.get(self.precision)
                if (dtype is not None and (self.channels_last or dtype == torch.float32)
                        and pointwise_fusion_available(self.device, dtype)):
                    fuse_pointwise(m, dtype)
            if self.channels_last:
                m.to(memory_format=torch.channels_last)

    @property
    def default_batch_size(self) -> int:
        """Panoramas per forward pass when none is given: 16 on CUDA, 4 on the CPU."""
        return 16 if self.device.type == "cuda" else 4

    def prepare(self, image: np.ndarray) -> np.ndarray:
        """A uint8 RGB panorama of any 2:1 size resized to the model width ``(W/2, W, 3)``."""
        return resize_panorama(image, self.width)

    def _forward(self, model: torch.nn.Module, x: torch.Tensor) -> list[dict[str, np.ndarray]]:
        """Per-panorama outputs ``[{key: (W,)}]`` of ``x`` ``(B, 3, H, W)`` uint8."""
        if self.precision == "fp32":
            outs = [forward_images(model, x[i : i + 1], self.device, self.precision, self.channels_last)
                    for i in range(len(x))]
            return [{k: v[0] for k, v in o.items()} for o in outs]
        out = forward_images(model, x, self.device, self.precision, self.channels_last)
        return [{k: v[i] for k, v in out.items()} for i in range(len(x))]

    def predict_image(self, image: np.ndarray, camera_height_m: float = DEFAULT_CAMERA_HEIGHT_M) -> LayoutPrediction:
        """Predict one uint8 RGB panorama ``(H, 2H, 3)`` of any size."""
        return self.predict_batch([image], camera_height_m)[0]

    def predict_batch(self, images: Sequence[np.ndarray],
                      camera_height_m: float | Sequence[float] = DEFAULT_CAMERA_HEIGHT_M) -> list[LayoutPrediction]:
        """Predict uint8 RGB panoramas ``(H, 2H, 3)`` (any sizes) in one batch.

        The refinement stage runs only on the panoramas whose policy merges a column
        (all of them with ``always_refine``); ``camera_height_m`` is one value or one per image.
        """
        n = len(images)
        heights = [float(camera_height_m)] * n if np.isscalar(camera_height_m) else [float(h) for h in camera_height_m]
        if len(heights) != n:
            raise ValueError(f"{len(heights)} camera heights for {n} images")
        for h in heights:
            if not h > 0:
                raise ValueError(f"camera height must be positive, got {h}")
        if n == 0:
            return []
        x = torch.from_numpy(np.stack([np.ascontiguousarray(self.prepare(im).transpose(2, 0, 1)) for im in images]))
        init = self._forward(self.initial, x)  # (B, 3, H, W) uint8 in
        ref: dict[int, dict[str, np.ndarray]] = {}
        merged = [np.zeros(self.width, bool) for _ in range(n)]
        if self.refine is not None:
            # the merge decision depends on the initial stage alone: a panorama none of whose
            # columns would take the refinement skips its forward pass (the result is identical)
            merged = [self.policy.merge_mask(o["floor"], o["sigma"], h) for o, h in zip(init, heights, strict=True)]
            need = [i for i in range(n) if merged[i].any() or self.always_refine]
            if need:
                ref = dict(zip(need, self._forward(self.refine, x[need]), strict=True))
        return [self._assemble(init[i], ref.get(i), heights[i]) for i in range(n)]

    def _assemble(self, init: dict[str, np.ndarray], ref: dict[str, np.ndarray] | None,
                  camera_height_m: float) -> LayoutPrediction:
        """One panorama's layout from its per-column stage outputs ``{key: (W,)}``."""
        stages = ["initial"]
        floor, ceil, depth_head = init["floor"], init["ceil"], init["depth"]
        corner = init.get("corner")
        merged = np.zeros(self.width, bool)
        if self.refine is not None:
            if ref is not None:
                floor, merged = self.policy.apply(init["floor"], ref["floor"], init["sigma"], camera_height_m)
                corner = np.where(merged, ref["corner"], init["corner"])
                if self.policy.heads != "floor":  # the paper merges the floor boundary only
                    ceil = np.where(merged, ref["ceil"], init["ceil"])
                    depth_head = np.where(merged, ref["depth"], init["depth"])
                stages.append("refine")
            else:
                stages.append("refine (skipped: no column qualified)")
        depth = np.minimum(geometry.floor_lat_to_depth(floor, camera_height_m), MAX_DEPTH_M)
        polygon = depth[:, None] * geometry.lon_to_dir(geometry.column_lons(self.width))
        simplified = shapely.Polygon(polygon).simplify(SIMPLIFY_TOLERANCE_M, preserve_topology=True)
        simple = np.asarray(simplified.exterior.coords)[:-1] if not simplified.is_empty else polygon
        return LayoutPrediction(
            width=self.width,
            camera_height_m=float(camera_height_m),
            floor_lat=floor,
            ceil_lat=ceil,
            depth_m=depth,
            depth_head_m=depth_head,
            sigma=init["sigma"],
            uncertainty_m=uncertainty_m(init["floor"], init["sigma"], camera_height_m),
            merged=merged,
            polygon_m=polygon,
            polygon_simplified_m=simple,
            area_m2=abs(geometry.polygon_area(polygon)),
            ceiling_height_m=estimate_ceiling_height_m(floor, ceil, camera_height_m),
            policy=self.policy.to_dict() if self.refine is not None else {"mode": "initial"},
            stages=stages,
            corner=corner,
            calibration=self.calibration,
        )


# --------------------------------------------------------------------------------------
# Pictures
# --------------------------------------------------------------------------------------
def draw_overlay(image: np.ndarray, pred: LayoutPrediction) -> np.ndarray:
    """The input panorama at its own resolution (at least 1024 wide) with the layout, RGB
    (:func:`u2rle.plots.draw_layout_overlay`): boundaries, the floor's ± 1 sigma band,
    uncertain and merged columns, the floor plan's corners."""
    from u2rle.plots import draw_layout_overlay

    plan = pred.floor_plan or pred.plan()
    h = pred.camera_height_m
    dist = np.linalg.norm(plan.vertices_m, axis=1)
    ceil_h = plan.ceiling_height_m
    corners = (plan.vertex_columns, geometry.depth_to_floor_lat(dist, h),
               geometry.depth_to_ceil_lat(dist, h, ceil_h) if np.isfinite(ceil_h) else None)
    scale = plan.uncertainty.scale if plan.uncertainty is not None else 1.0
    band = (pred.floor_lat - scale * pred.sigma, pred.floor_lat + scale * pred.sigma)
    threshold = pred.policy.get("u_threshold")
    uncertain = pred.uncertainty_m > threshold if threshold is not None else None
    return draw_layout_overlay(image, pred.floor_lat, pred.ceil_lat, pred.merged, uncertain, corners, band)


def draw_topdown(pred: LayoutPrediction, path: Path, gt_polygon: np.ndarray | None = None, title: str = "") -> None:
    """The floor polygon from above on a 1 m grid (matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    p = np.vstack([pred.polygon_m, pred.polygon_m[:1]])
    ax.fill(p[:, 0], p[:, 1], color="tab:green", alpha=0.2)
    ax.plot(p[:, 0], p[:, 1], color="tab:green", lw=1.5, label=f"prediction {pred.area_m2:.1f} m²")
    pts = [p]
    if pred.floor_plan is not None:
        fp = pred.floor_plan
        f = np.vstack([fp.vertices_m, fp.vertices_m[:1]])
        unc = fp.uncertainty
        area = f"{fp.area_m2:.1f} m²" if unc is None else \
            "{:.1f} m² ({:.1f}–{:.1f}, 68 %)".format(fp.area_m2, *unc.area_interval_m2())
        ax.plot(f[:, 0], f[:, 1], color="tab:red", lw=1, marker="o", ms=3,
                label=f"floor plan: {fp.n_corners} corners, {area}" + ("; walls: length ± σ (m)" if unc else ""))
        if unc is not None:  # each wall: length ± sigma (metres), at its middle, outside the room
            _, normals, _, _ = edge_lines(fp.vertices_m)
            for i, length in enumerate(fp.edge_lengths_m):
                if fp.edge_kinds[i] != "wall" or length < TOPDOWN_LABEL_MIN_M:
                    continue
                mid = 0.5 * (f[i] + f[i + 1]) + 0.25 * normals[i]
                ax.annotate(f"{length:.2f}±{unc.length_sigma_m[i]:.2f}", mid, ha="center", va="center",
                            fontsize=6, color="tab:red")
    if gt_polygon is not None:
        q = np.vstack([gt_polygon, gt_polygon[:1]])
        area = abs(geometry.polygon_area(gt_polygon))
        ax.plot(q[:, 0], q[:, 1], color="tab:blue", lw=1.5, ls="--",
                label=f"ground truth {area:.1f} m² (IoU {100 * iou_2d(pred.polygon_m, gt_polygon):.1f}%)")
        pts.append(q)
    ax.plot([0], [0], marker="o", color="k", ms=5, label="camera")
    ax.annotate("", xy=(0, 0.8), xytext=(0, 0), arrowprops={"arrowstyle": "->", "color": "k"})
    allp = np.vstack(pts)
    lo, hi = np.floor(allp.min(0)) - 1, np.ceil(allp.max(0)) + 1
    ax.set_xticks(np.arange(lo[0], hi[0] + 1))
    ax.set_yticks(np.arange(lo[1], hi[1] + 1))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.grid(True, lw=0.5, alpha=0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m), towards the image centre")
    ax.set_title(title or "floor plan (1 m grid)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def read_gt_polygon(path: Path, width: int, camera_height_m: float) -> np.ndarray:
    """A ground-truth floor polygon from a HorizonNet ``label_cor`` .txt or a u2rle label .json."""
    if path.suffix == ".json":
        data = json.loads(path.read_text())
        if "polygon_m" not in data:
            raise ValueError(f"{path}: no 'polygon_m' in the label")
        return np.asarray(data["polygon_m"], dtype=np.float64)
    poly, _ = corners_to_layout(read_label_cor(path, width), width, camera_height_m, str(path))
    return poly


def _gt_for(gt: Path | None, image: Path, n_images: int) -> Path | None:
    if gt is None:
        return None
    if gt.is_dir():
        for ext in (".txt", ".json"):
            cand = gt / f"{image.stem}{ext}"
            if cand.is_file():
                return cand
        return None
    if n_images > 1:
        raise ValueError("--gt is a single label file but several images were given; pass a folder of labels")
    return gt


IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def collect_images(inputs: Sequence[str | Path]) -> list[Path]:
    """Image files from files and folders (a folder gives its images, sorted by name, not recursive).

    A path that does not exist is kept, so that it is reported as a failed image.
    """
    out: list[Path] = []
    for p in map(Path, inputs):
        if p.is_dir():
            out += sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
        else:
            out.append(p)
    return out


@dataclass
class LoadedImage:
    """A panorama decoded and resized in the background: ``image`` ``(W/2, W, 3)`` uint8
    RGB at the model width, ``original_width`` of the file, or ``error`` (then no image)."""

    index: int
    path: Path
    image: np.ndarray | None
    original_width: int = 0
    error: str | None = None
    max_pixels: int | None = None  # the pixel limit it was read with (u2rle.bounded_image)


def load_image(path: Path, index: int, width: int, max_pixels: int | None = None) -> LoadedImage:
    """Read and resize one panorama; a bad file gives ``error`` instead of raising, so does an
    image beyond ``max_pixels`` (its size read before decoding, see :mod:`u2rle.bounded_image`)."""
    try:
        img = read_panorama_bounded(path, max_pixels)
        return LoadedImage(index, path, resize_panorama(img, width), img.shape[1], max_pixels=max_pixels)
    except (ValueError, OSError, cv2.error) as exc:
        return LoadedImage(index, path, None, error=str(exc))


class _ImageFiles(torch.utils.data.Dataset):
    def __init__(self, paths: Sequence[Path], width: int, max_pixels: int | None = None) -> None:
        self.paths, self.width, self.max_pixels = list(paths), width, max_pixels

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> LoadedImage:
        cv2.setNumThreads(1)
        return load_image(self.paths[i], i, self.width, self.max_pixels)


def _first(batch: list[LoadedImage]) -> LoadedImage:
    return batch[0]


def iter_images(paths: Sequence[Path], width: int, workers: int = 2, loader: str = "thread",
                prefetch: int = 8, max_pixels: int | None = None) -> Iterator[LoadedImage]:
    """Decoded, resized panoramas in input order while the caller computes.

    ``loader="thread"``: a pool of ``workers`` threads (OpenCV releases the GIL while it
    decodes and resizes), at most ``prefetch`` images ahead. ``"process"``: a torch
    ``DataLoader`` with ``workers`` spawned processes (not forked: a process forked after
    OpenCV started its thread pool hangs in its first resize). ``workers=0`` reads in the
    calling thread; a script using processes needs the ``if __name__ == "__main__":`` guard.
    Decoding the 23 ZInD sample panoramas with 2 workers took 0.58-0.79 s in threads and
    0.62-0.72 s in (forked) processes here, and spawning the processes costs seconds more
    (they import torch): threads are the default.
    """
    if workers <= 0 or len(paths) <= 1:
        for i, p in enumerate(paths):
            yield load_image(p, i, width, max_pixels)
        return
    if loader == "process":
        yield from torch.utils.data.DataLoader(_ImageFiles(paths, width, max_pixels), batch_size=1, num_workers=workers,
                                               collate_fn=_first, prefetch_factor=max(1, prefetch // workers),
                                               multiprocessing_context="spawn")
        return
    if loader != "thread":
        raise ValueError(f"loader must be 'thread' or 'process', got {loader!r}")
    with ThreadPoolExecutor(workers, thread_name_prefix="u2rle-decode") as pool:
        pending: deque[Future] = deque()
        for i, p in enumerate(paths):
            pending.append(pool.submit(load_image, p, i, width, max_pixels))
            if len(pending) > prefetch:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def _batches(items: Iterator[LoadedImage], size: int) -> Iterator[list[LoadedImage]]:
    batch: list[LoadedImage] = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _input_image(loaded: LoadedImage) -> np.ndarray:
    """The panorama at the file's own resolution, for the overlay (read again: the batch keeps
    only the model-width image); the model-width one if the file cannot be read again."""
    try:
        return read_panorama_bounded(loaded.path, loaded.max_pixels)
    except (ValueError, OSError, cv2.error):
        return loaded.image


def write_outputs(out: Path, loaded: LoadedImage, pred: LayoutPrediction, camera_height_m: float,
                  label: Path | None = None, overlays: bool = True, manhattan: bool = False,
                  export: Sequence[str] = ()) -> None:
    """``NAME.json`` (with its floor plan), the ``export`` files and (with ``overlays``)
    ``NAME_overlay.png`` and ``NAME_topdown.png``."""
    name = loaded.path.stem
    plan = pred.plan(manhattan)
    if export:  # textured with the panorama at the model's width
        write_exports(plan, loaded.image, out, name, file_formats(export))
    # one line: json's C encoder (an indented dump runs its Python encoder, 4x slower on 1024 columns)
    (out / f"{name}.json").write_text(json.dumps({"image": str(loaded.path), **pred.to_json()}))
    if not overlays:
        return
    cv2.imwrite(str(out / f"{name}_overlay.png"),
                cv2.cvtColor(draw_overlay(_input_image(loaded), pred), cv2.COLOR_RGB2BGR))
    # a label's pixel coordinates refer to the original image's width
    gt_poly = read_gt_polygon(label, loaded.original_width, camera_height_m) if label else None
    draw_topdown(pred, out / f"{name}_topdown.png", gt_poly, title=name)


def predict_files(predictor: Predictor, images: Sequence[str | Path], out_dir: str | Path,
                  camera_height_m: float = DEFAULT_CAMERA_HEIGHT_M, gt: str | Path | None = None, *,
                  batch_size: int | None = None, workers: int = 2, loader: str = "thread", overlays: bool = True,
                  progress: bool = True, manhattan: bool = False, export: Sequence[str] = (),
                  max_pixels: int | None = None) -> dict[str, str]:
    """Run on image files and folders; returns ``{image: "ok" | error message}``; never stops on a bad image.

    Images are decoded and resized by :func:`iter_images` while the model runs, grouped in
    batches of ``batch_size`` (default :attr:`Predictor.default_batch_size`). ``progress``
    shows a bar over the images (tqdm; ``TQDM_DISABLE=1`` turns it off). ``manhattan``
    snaps the floor plan's near-right-angle walls; ``export`` names the files to write
    besides the JSON (:data:`u2rle.viewer.PREDICT_FORMATS`). An image beyond ``max_pixels``
    (default ``$U2RLE_MAX_PIXELS``, else 100 MP) is refused from its header, never decoded
    (a JPEG is decoded reduced instead: :mod:`u2rle.bounded_image`).
    """
    export = check_formats(export)
    if not camera_height_m > 0:
        raise ValueError(f"camera height must be positive, got {camera_height_m}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = collect_images(images)
    gt_path = Path(gt) if gt is not None else None
    size = max(1, int(batch_size or predictor.default_batch_size))
    status: dict[str, str] = {}
    from tqdm import tqdm

    bar = tqdm(total=len(paths), unit="pano", desc="u2rle predict", **({} if progress else {"disable": True}))
    try:
        for batch in _batches(iter_images(paths, predictor.width, workers, loader, prefetch=2 * size,
                                            max_pixels=max_pixels), size):
            good = [b for b in batch if b.error is None]
            for b in batch:
                if b.error is not None:
                    status[str(b.path)] = b.error
            try:
                preds = predictor.predict_batch([b.image for b in good], camera_height_m)
            except (ValueError, OSError) as exc:
                for b in good:
                    status[str(b.path)] = str(exc)
                preds = []
            for b, pred in zip(good, preds, strict=False):
                try:
                    write_outputs(out, b, pred, camera_height_m, _gt_for(gt_path, b.path, len(paths)), overlays,
                                  manhattan, export)
                    if "html" in export:  # after the JSON and the overlay, which the page shows
                        write_room_page(out, b.path.stem, pred.plan(manhattan), b.image,
                                        out / f"{b.path.stem}_overlay.png" if overlays else None)
                    status[str(b.path)] = "ok"
                    log.info("%s: area %.2f m², %d/%d columns merged", b.path, pred.area_m2, int(pred.merged.sum()),
                             pred.width)
                except (ValueError, OSError) as exc:
                    status[str(b.path)] = str(exc)
            bar.update(len(batch))
    finally:
        bar.close()
    if "html" in export:
        write_index(out)
    return {str(p): status[str(p)] for p in paths if str(p) in status}
