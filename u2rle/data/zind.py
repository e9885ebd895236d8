"""Zillow Indoor Dataset (ZInD) loader.

``root`` is a folder of homes, each ``<home>/zind_data.json`` with its ``panos/`` (the
layout of the public release), or a single home folder. Each usable pano becomes a
:class:`~u2rle.data.sample.LayoutSample` in metres.

ZInD facts used (checked on the public sample tour):
- local coordinates are in camera heights (``camera_height = 1.0``), camera at the
  origin, in the frame of :mod:`u2rle.geometry` (azimuth ``atan2(-x, y)``);
- metres per local unit = ``floor_plan_transformation.scale *
  scale_meters_per_coordinate[floor]``;
- ``layout_visible`` is what the camera sees (U2RLE trains and evaluates on it),
  ``layout_raw`` the annotator's room, ``layout_complete`` the room with ``internal``
  occluding polygons.

Selection follows HorizonNet's ZInD preparation: panos inside the room, primary (by
default), with a flat ceiling (by default). Everything else is skipped with the reason
logged and counted (``dataset.skipped``), never a crash.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from u2rle import geometry
from u2rle.data import SampleList
from u2rle.data.sample import LayoutSample

__all__ = ["open_zind", "ZIND_GEOMETRIES"]

log = logging.getLogger(__name__)

ZIND_GEOMETRIES = {"visible": "layout_visible", "raw": "layout_raw", "complete": "layout_complete"}
SELECTIONS = ("primary", "secondary", "all")


def _load_json(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def _need(obj: dict, key: str, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise ValueError(f"{where}: missing key {key!r}")
    return obj[key]


def _home_dirs(root: Path) -> list[Path]:
    if (root / "zind_data.json").is_file():
        return [root]
    homes = sorted(p for p in root.iterdir() if p.is_dir() and (p / "zind_data.json").is_file())
    if not homes:
        raise FileNotFoundError(f"{root}: no zind_data.json here or in any sub-folder (is this a ZInD folder?)")
    return homes


def _find_partition(root: Path, partition: str | Path | None) -> dict[str, str] | None:
    """Map home id -> split from ZInD's ``zind_partition.json`` (train/val/test lists)."""
    if partition is False:
        return None
    if partition is None:
        for cand in (root / "zind_partition.json", root.parent / "zind_partition.json"):
            if cand.is_file():
                partition = cand
                break
        else:
            return None
    path = Path(partition)
    data = _load_json(path)
    out: dict[str, str] = {}
    for split in ("train", "val", "test"):
        for home in _need(data, split, str(path)):
            out[str(home)] = split
    return out


def _room_split(keys: list[str], fractions: tuple[float, float, float], seed: int) -> dict[str, str]:
    """Deterministic split of complete rooms: a seeded hash order, then split by counts."""
    if len(fractions) != 3 or min(fractions) < 0 or sum(fractions) <= 0:
        raise ValueError(f"val_fraction and test_fraction must be >= 0 and sum to at most 1, got {fractions[1:]}")
    total = float(sum(fractions))
    order = sorted(keys, key=lambda k: hashlib.sha256(f"{seed}:{k}".encode()).hexdigest())
    n = len(order)
    n_val = int(round(n * fractions[1] / total))
    n_test = int(round(n * fractions[2] / total))
    if n >= 3:  # keep every split non-empty when there are enough rooms
        n_val, n_test = max(n_val, 1 if fractions[1] else 0), max(n_test, 1 if fractions[2] else 0)
    out = {}
    for i, key in enumerate(order):
        out[key] = "test" if i < n_test else "val" if i < n_test + n_val else "train"
    return out


def open_zind(
    root: str | Path,
    split: str | None = None,
    geometry: str = "visible",
    selection: str = "primary",
    require_flat_ceiling: bool = True,
    partition: str | Path | None = None,
    val_fraction: float = 0.2,
    test_fraction: float = 0.2,
    split_seed: int = 0,
    check_images: bool = True,
    rooms: str | Sequence[str] | None = None,
    exclude_rooms: str | Sequence[str] | None = None,
) -> SampleList:
    """Open ZInD panos as layout samples.

    Args:
        root: a folder of homes (``<home>/zind_data.json``) or one home folder.
        split: ``None`` (all) or ``"train"``, ``"val"``, ``"test"``. Homes listed in the
            official partition file go by home; homes not listed in it (such as the public
            sample tour) are split deterministically by complete room.
        geometry: ``"visible"`` (default, as U2RLE), ``"raw"`` or ``"complete"``.
        selection: ``"primary"`` panos (default), ``"secondary"`` or ``"all"``.
        require_flat_ceiling: skip panos whose ceiling is not flat (HorizonNet's choice:
            the ceiling boundary target assumes one ceiling height).
        partition: path to ``zind_partition.json``; default: look in ``root`` and its
            parent; ``False`` to ignore it.
        val_fraction, test_fraction: shares of complete rooms in the validation and test
            splits of the by-room split (the rest is training).
        split_seed: seed of the by-room split (a seeded hash order of the room ids).
        check_images: skip panos whose image file is missing.
        rooms, exclude_rooms: keep only these complete rooms, or drop these, after the
            split (a sequence, or a string joined by ``+``, as in a data spec:
            ``rooms=complete_room_01+complete_room_05``). A room is named by its key
            ``home/floor/complete_room`` or by a tail of it (``complete_room_05``,
            ``floor_01/complete_room_05``); a name that matches no room of the data is an
            error, so a typo cannot silently keep everything.
    """
    root = Path(root)
    if geometry not in ZIND_GEOMETRIES:
        raise ValueError(f"geometry must be one of {sorted(ZIND_GEOMETRIES)}, got {geometry!r}")
    if selection not in SELECTIONS:
        raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")
    if split not in (None, "train", "val", "test"):
        raise ValueError(f"split must be None, 'train', 'val' or 'test', got {split!r}")
    layout_key = ZIND_GEOMETRIES[geometry]
    home_split = _find_partition(root, partition)
    keep, drop = _room_names(rooms), _room_names(exclude_rooms)
    matched: set[str] = set()

    samples: list[LayoutSample] = []
    skipped: list[tuple[str, str]] = []
    for home_dir in _home_dirs(root):
        home = home_dir.name
        json_path = home_dir / "zind_data.json"
        data = _load_json(json_path)
        scales = _need(data, "scale_meters_per_coordinate", str(json_path))
        merger = _need(data, "merger", str(json_path))
        by_home = home_split.get(home) if home_split else None

        entries = []  # (room key, pano id, pano dict, floor id)
        for floor_id, floor in merger.items():
            for cr_id, complete_room in floor.items():
                for pr_id, partial_room in complete_room.items():
                    for pano_id, pano in partial_room.items():
                        entries.append((f"{home}/{floor_id}/{cr_id}", f"{floor_id}/{cr_id}/{pr_id}/{pano_id}",
                                        pano, floor_id))
        room_assign = None
        if split is not None and by_home is None:
            fractions = (1.0 - val_fraction - test_fraction, val_fraction, test_fraction)
            room_assign = _room_split(sorted({e[0] for e in entries}), fractions, split_seed)

        for name in keep + drop:
            matched.update(name for key, *_ in entries if _room_is(key, name))
        for room_key, pano_key, pano, floor_id in entries:
            ident = f"{home}/{pano_key}"
            where = f"{json_path} [{pano_key}]"
            if (keep and not any(_room_is(room_key, r) for r in keep)) or any(_room_is(room_key, r) for r in drop):
                continue
            if split is not None:
                this_split = by_home if by_home is not None else room_assign[room_key]
                if this_split != split:
                    continue
            try:
                reason = _skip_reason(pano, layout_key, selection, require_flat_ceiling)
                if reason is None:
                    sample, reason = _make_sample(pano, layout_key, scales, floor_id, home_dir, ident, where,
                                                  check_images)
                    if sample is not None:
                        samples.append(sample)
                        continue
            except ValueError as exc:
                reason = f"bad annotation: {exc}"
            log.debug("ZInD: skip %s: %s", ident, reason)
            skipped.append((ident, reason))
    unknown = [r for r in keep + drop if r not in matched]
    if unknown:
        raise ValueError(f"{root}: no complete room named {', '.join(map(repr, unknown))} "
                         "(rooms / exclude_rooms take keys such as 'complete_room_01' or "
                         "'000/floor_01/complete_room_01')")
    desc = f"zind {root} ({geometry}, {selection}, split={split}" + (
        f", rooms={'+'.join(keep)}" if keep else "") + (f", exclude_rooms={'+'.join(drop)}" if drop else "") + ")"
    out = SampleList(samples, skipped, desc)
    log.info("%r", out)
    return out


def _room_names(value: str | Sequence[str] | None) -> list[str]:
    if value is None:
        return []
    names = value.split("+") if isinstance(value, str) else [str(v) for v in value]
    return [n.strip().strip("/") for n in names if n.strip().strip("/")]


def _room_is(key: str, name: str) -> bool:
    """Whether the complete room ``key`` (``home/floor/room``) is the one ``name`` names: the
    whole key or a tail of it at a ``/``."""
    return key == name or key.endswith("/" + name)


def _skip_reason(pano: dict, layout_key: str, selection: str, require_flat_ceiling: bool) -> str | None:
    if not pano.get("is_inside", True):
        return "outside the room"
    primary = bool(pano.get("is_primary", False))
    if selection == "primary" and not primary:
        return "not primary"
    if selection == "secondary" and primary:
        return "not secondary"
    if require_flat_ceiling and not pano.get("is_ceiling_flat", True):
        return "ceiling not flat"
    if not pano.get(layout_key):
        return f"no {layout_key}"
    return None


def _make_sample(pano: dict, layout_key: str, scales: dict, floor_id: str, home_dir: Path, ident: str,
                 where: str, check_images: bool) -> tuple[LayoutSample | None, str | None]:
    scale_per_floor = scales.get(floor_id)
    if scale_per_floor is None:
        return None, "no metric scale for this floor"
    fpt = _need(pano, "floor_plan_transformation", where)
    m_per_unit = float(_need(fpt, "scale", where + " floor_plan_transformation")) * float(scale_per_floor)
    if not m_per_unit > 0:
        return None, "non-positive metric scale"
    cam_h = float(_need(pano, "camera_height", where))
    ceil_h = float(_need(pano, "ceiling_height", where))
    if not ceil_h > cam_h:
        return None, f"ceiling height {ceil_h} not above camera height {cam_h}"
    layout = pano[layout_key]
    verts = np.asarray(_need(layout, "vertices", f"{where} {layout_key}"), dtype=np.float64)
    occluders = []
    for k, internal in enumerate(layout.get("internal", []) or []):
        occ = np.asarray(internal, dtype=np.float64) * m_per_unit
        if occ.ndim != 2 or occ.shape[0] < 2 or occ.shape[1] != 2:
            return None, f"invalid polygon: internal #{k} has shape {occ.shape}"
        occluders.append(occ)
    try:
        polygon = geometry.validate_polygon(verts * m_per_unit, f"{where} {layout_key}")
    except ValueError as exc:
        return None, f"invalid polygon: {exc}"
    image_path = home_dir / _need(pano, "image_path", where)
    if check_images and not image_path.is_file():
        return None, f"missing image: {image_path}"
    meta = {
        "home": home_dir.name,
        "pano": ident,
        "label": pano.get("label"),
        "is_primary": bool(pano.get("is_primary", False)),
        "m_per_unit": m_per_unit,
        "geometry": layout_key,
    }
    return (
        LayoutSample(
            image_path=image_path,
            camera_height_m=cam_h * m_per_unit,
            ceiling_height_m=ceil_h * m_per_unit,
            polygon_m=polygon,
            occluders_m=tuple(occluders),
            name=ident.replace("/", "_"),
            meta=meta,
        ),
        None,
    )
